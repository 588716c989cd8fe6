"""The build queue: ``vloc build --enqueue`` (see :mod:`.build`) queues a
:class:`index_builder.build_job.BuildJob`, ``vloc worker`` runs queued builds, ``vloc jobs``
shows them."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from services.common.config import Settings

if TYPE_CHECKING:  # the build job needs the builder (torch, faiss): `vloc jobs` and --help do not
    from index_builder.build_job import BuildJob

log = logging.getLogger("vloc")


def require_redis(args, settings: Settings) -> str:
    url = getattr(args, "redis_url", None) or settings.redis_url
    if not url:
        raise SystemExit(
            "error: no Redis to hold the job queue: pass --redis-url redis://HOST:6379/0 or set VLOC_REDIS_URL"
        )
    return url


def enqueue_build(job: BuildJob, redis_url: str) -> int:
    """Queue this build for a ``vloc worker``: the job holds the build's typed options, with
    paths made absolute; the worker writes into its own maps directory."""
    from services.common.jobs import JobQueue

    job_id = JobQueue.from_url(redis_url).enqueue(job.to_spec())
    print(f"queued build job {job_id}: follow it with `vloc jobs {job_id}`")
    return 0


def cmd_worker(args, settings: Settings) -> int:
    import signal
    import threading

    from index_builder.build_job import run_build_job
    from services.common.jobs import JobQueue, publish_map_version, run_worker

    if args.maps_dir:
        settings = settings.model_copy(update={"maps_dir": args.maps_dir})
    queue = JobQueue.from_url(require_redis(args, settings))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):  # finish the build in progress, take no new one
        signal.signal(sig, lambda *_: stop.set())
    log.info("worker: building queued maps into %s", settings.maps_dir)
    run_worker(
        queue,
        lambda spec: run_build_job(spec, settings.maps_dir),
        lambda name, version: publish_map_version(queue.client, name, version),
        stop,
    )
    return 0


def cmd_jobs(args, settings: Settings) -> int:
    from services.common.jobs import JobQueue

    queue = JobQueue.from_url(require_redis(args, settings))
    if args.job_id:
        print(json.dumps(queue.get(args.job_id), indent=2))
        return 0
    for job in queue.recent(args.limit):
        outcome = job.get("error") or (f"{job['result']['map']}/{job['result']['version']}" if "result" in job else "")
        spec = job["spec"] if isinstance(job["spec"], dict) else {}
        print(
            f"{job['id']}  {job['status']:<8} {spec.get('name', '?'):<16} {str(spec.get('source', '?'))[-50:]:<50}  "
            f"{outcome}"
        )
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("worker", help="run queued map builds (vloc build --enqueue) and announce published maps")
    p.add_argument("--maps-dir", type=Path, help="where the maps are written (the servers' shared maps directory)")
    p.add_argument("--redis-url")
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("jobs", help="list recent build jobs, or show one")
    p.add_argument("job_id", nargs="?", help="a job id printed by `vloc build --enqueue`")
    p.add_argument("--limit", type=int, default=20)
    p.add_argument("--redis-url")
    p.set_defaults(func=cmd_jobs)
