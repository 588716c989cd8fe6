"""Whether a REST client is still there while its request runs in Starlette's thread pool."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import anyio.from_thread
from fastapi import Request


@contextmanager
def watching_disconnect(request: Request) -> Iterator[threading.Event]:
    """An event set when the REST client goes away (closes its connection) while its request
    runs, so the cascade starts no further stage for nobody (:class:`Budget`), as for a gRPC
    call its client cancelled. For a route Starlette runs in its thread pool: the watch is a task
    on the event loop, reading what the server sends once the body is read, which is only ever
    ``http.disconnect`` (the client's, or the server's own after the response, which comes after
    this watch has ended)."""
    gone = threading.Event()

    async def watch() -> None:
        while (await request.receive())["type"] != "http.disconnect":
            pass
        gone.set()

    async def start() -> asyncio.Task:
        return asyncio.get_running_loop().create_task(watch())

    task = anyio.from_thread.run(start)
    try:
        yield gone
    finally:
        anyio.from_thread.run_sync(task.cancel)
