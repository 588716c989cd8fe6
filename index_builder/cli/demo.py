"""``vloc demo``: the subcommand; what the demo does is :mod:`index_builder.demo`."""

from __future__ import annotations

import socket
from pathlib import Path

from index_builder.cli.args import port_number
from services.common.config import Settings


def cmd_demo(args, settings: Settings) -> int:
    from index_builder.demo import run_demo

    if not args.no_serve:
        check_port_free(args.host, args.port)  # before the minutes the map takes to build, not after
    return run_demo(Path(args.workdir), args.host, args.port, serve=not args.no_serve)


def check_port_free(host: str, port: int) -> None:
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise ValueError(
                f"cannot serve on {host}:{port} ({exc.strerror}): pick another port with --port, "
                "or build only with --no-serve"
            ) from None


def add_parsers(sub) -> None:
    p = sub.add_parser("demo", help="generate a demo map from data vloc makes itself, serve it, print an example")
    p.add_argument("--workdir", default="demo", help="where the demo's images and maps go (default ./demo)")
    p.add_argument("--host", default="127.0.0.1", help="interface to serve on (default %(default)s)")
    p.add_argument("--port", type=port_number, default=8000, help="REST port (default %(default)s)")
    p.add_argument("--no-serve", action="store_true", help="build and check the demo map, then exit")
    p.set_defaults(func=cmd_demo, publishes=True)
