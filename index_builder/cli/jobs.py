"""The build queue: ``vloc build --enqueue`` (see :mod:`.build`) queues a
:class:`index_builder.build_job.BuildJob`, ``vloc worker`` runs queued builds, ``vloc jobs``
shows them."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from index_builder.cli.args import UsageError, positive_int
from services.common.config import Settings

if TYPE_CHECKING:  # the build job needs the builder (torch, faiss): `vloc jobs` and --help do not
    from index_builder.build_job import BuildJob

log = logging.getLogger("vloc")


def require_redis(args, settings: Settings) -> str:
    url = getattr(args, "redis_url", None) or settings.redis_url
    if not url:
        raise UsageError("no Redis to hold the job queue: pass --redis-url redis://HOST:6379/0 or set VLOC_REDIS_URL")
    import redis

    from services.common.jobs import REQUEST_TIMEOUT_S, queue_unreachable, redis_client

    try:  # once here, so that an unreachable Redis is one line, not a traceback from deep in RQ
        redis_client(url, socket_timeout=REQUEST_TIMEOUT_S).ping()
    except redis.RedisError as exc:
        raise queue_unreachable(url, exc) from None
    return url


def enqueue_build(job: BuildJob, redis_url: str) -> int:
    """Queue this build for a ``vloc worker``: the job holds the build's typed options, with
    paths made absolute; the worker writes into its own maps directory."""
    from services.common.jobs import JobQueue

    job_id = JobQueue.for_requests(redis_url).enqueue(job.to_spec())
    print(f"queued build job {job_id}: follow it with `vloc jobs {job_id}`")
    return 0


def cmd_worker(args, settings: Settings) -> int:
    """An RQ worker on the build queue: one build at a time (a build uses every core), each in a
    forked work horse that dies with the worker. Before taking jobs it re-queues or fails the
    jobs of workers that died (:meth:`services.common.jobs.JobQueue.reap_abandoned`); while idle
    it cleans RQ's registries every MAINTENANCE_S."""
    import socket
    import uuid

    import index_builder.build_job as build_job
    from services.common import jobs

    if args.maps_dir:
        settings = settings.model_copy(update={"maps_dir": args.maps_dir})
    build_job.WORKER_MAPS_DIR = Path(settings.maps_dir)  # inherited by the forked work horses
    queue = jobs.JobQueue.from_url(require_redis(args, settings))
    for job_id in queue.reap_abandoned():
        log.warning("worker: job %s was left by a dead worker: %s", job_id, queue.get(job_id, reap=False)["status"])
    worker = jobs.build_worker(queue, name=f"vloc-{socket.gethostname()}-{uuid.uuid4().hex[:6]}")
    log.info("worker %s: building queued maps into %s (queue %s)", worker.name, settings.maps_dir, jobs.QUEUE_NAME)
    # SIGTERM/SIGINT: RQ's warm shutdown (finish the build in progress, take no new one)
    worker.work(logging_level=(args.log_level or settings.log_level or "INFO").upper(), with_scheduler=False)
    return 0


def cmd_jobs(args, settings: Settings) -> int:
    from services.common.jobs import JobQueue

    queue = JobQueue.for_requests(require_redis(args, settings))
    if args.job_id:
        print(json.dumps(queue.get(args.job_id), indent=2))
        return 0
    for job in queue.recent(args.limit):
        outcome = (
            job.get("error_detail")
            or job.get("error")
            or (f"{job['result']['map']}/{job['result']['version']}" if "result" in job else "")
        )
        if job.get("interruptions"):
            outcome += f" (interrupted {len(job['interruptions'])}x, {job.get('retries_left', 0)} retries left)"
        spec = job["spec"] if isinstance(job["spec"], dict) else {}
        print(
            f"{job['id']}  {job['status']:<8} {spec.get('name', '?'):<16} {str(spec.get('source', '?'))[-50:]:<50}  "
            f"{outcome}"
        )
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("worker", help="run queued map builds (vloc build --enqueue) and announce published maps")
    p.add_argument("--maps-dir", type=Path, help="where the maps are written (the servers' shared maps directory)")
    p.add_argument("--redis-url", help="Redis holding the build queue (default $VLOC_REDIS_URL)")
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("jobs", help="list recent build jobs, or show one")
    p.add_argument("job_id", nargs="?", help="a job id printed by `vloc build --enqueue`")
    p.add_argument("--limit", type=positive_int, default=20, help="most recent jobs listed (default %(default)s)")
    p.add_argument("--redis-url", help="Redis holding the build queue (default $VLOC_REDIS_URL)")
    p.set_defaults(func=cmd_jobs)
