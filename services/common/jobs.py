"""Map-build jobs on RQ (a maintained Redis-backed job library) and map-version notifications
(the distributed deployment).

Jobs: ``vloc build --enqueue ...`` queues the build's spec (a JSON ``BuildJob``) as an RQ job
calling :data:`BUILD_FUNCTION` on the queue :data:`QUEUE_NAME` (JSON serializer: nothing is
pickled); ``vloc worker`` runs an RQ worker (one build at a time, each in a forked work horse)
and ``vloc jobs`` / ``GET /jobs/{id}`` read the job through RQ's Job API (:meth:`JobQueue.get`).
Jobs and their outcomes are kept for a week.

A worker that dies mid-build (SIGKILL, OOM, a lost machine) leaves its job in RQ's
StartedJobRegistry. Two things take it out, both through RQ's own
``StartedJobRegistry.cleanup``, which re-queues a job that has retries left
(``Retry(max=DEFAULT_RETRIES)``) and fails the others (``AbandonedJobError``):

* :meth:`JobQueue.reap_abandoned`, run when a worker starts and on every ``get``/``recent``,
  expires at once the executions whose worker is gone: its RQ worker key has expired, or it
  ran on this host and its process no longer exists;
* the heartbeat: a live worker renews its job's entry every ``HEARTBEAT_S``; an entry not
  renewed for ``HEARTBEAT_S + 60`` s expires, and every idle worker cleans the registries every
  ``MAINTENANCE_S`` (a dead worker on another host).

The failure callback (:func:`on_build_failure`) records why: a build that raised fails with its
message and is not retried (it would fail the same way); an abandoned one is counted in
``interruptions``. Builds resume from their finished chunks (``index_builder/build.py``), so a
re-queued build does not start over.

Notifications: after publishing a version the worker announces ``{"map", "version"}`` on the
``vloc:maps`` channel; every service pre-loads that version, so the first requests that resolve
the new ``CURRENT`` find it warm. Services do not depend on the message to switch (the registry
re-reads ``CURRENT`` per request); a lost message only costs the first request the loading time.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from services.common.errors import NotFound, StageUnavailable, VlocError, quoted, without_paths
from services.common.registry import MapRegistry

log = logging.getLogger("vloc.jobs")

QUEUE_NAME = "vloc-builds"
BUILD_FUNCTION = "index_builder.build_job.run_queued_build"  # called by name: enqueueing imports no torch
RECENT_KEY = "vloc:jobs:recent"  # sorted set of job ids by enqueue time (`vloc jobs`)
MAPS_CHANNEL = "vloc:maps"
JOB_TTL_S = 7 * 24 * 3600
BUILD_TIMEOUT_S = 24 * 3600  # RQ's default (180 s) would kill any real build
DEFAULT_RETRIES = 2  # re-queues of a build whose worker died; a build that raised is not retried
REDIS_RETRY_S = 2.0  # a work horse whose build ended during an outage pings Redis this often
HEARTBEAT_S = 10  # worker -> job heartbeat; RQ expires an execution HEARTBEAT_S + 60 s after the last
MAINTENANCE_S = 60  # an idle worker cleans RQ's registries (abandoned jobs) this often
WORKER_DIED = "the worker running this build died (killed or lost) before it finished"

# RQ's statuses in vloc's words (kept from the hand-written queue); `rq_status` has RQ's own
STATUS = {
    "queued": "queued",
    "scheduled": "queued",
    "deferred": "queued",
    "started": "running",
    "finished": "done",
    "failed": "failed",
    "stopped": "failed",
    "canceled": "failed",
}


class JobNotFound(NotFound):
    code = "job_not_found"


def queue_unreachable(where: str, exc: Exception) -> StageUnavailable:
    """The 503 of a job queue whose Redis does not answer, for the CLI and the gateway alike."""
    return StageUnavailable(f"cannot reach the job queue's Redis at {where} ({exc}); is redis-server running there?")


REQUEST_TIMEOUT_S = 5.0
"""How long one Redis command of a request (``GET /jobs``, ``vloc jobs``, an enqueue) may wait for
its reply. Without it a Redis that accepts the connection but never answers (a stopped process,
a full network buffer, a proxy whose backend is gone) held the request forever; with it the
request is the queue's 503 after this long. Not for the worker's connection (RQ blocks on its
dequeue for minutes and gives that connection a timeout longer than the dequeue's) nor for a
subscription (it waits for messages as long as none comes)."""


def redis_client(url: str, socket_timeout: float | None = None):
    """``socket_timeout``: None for a subscription, REQUEST_TIMEOUT_S for a command's reply."""
    import redis

    return redis.Redis.from_url(url, decode_responses=True, socket_connect_timeout=2.0, socket_timeout=socket_timeout)


def rq_connection(url: str, socket_timeout: float | None = None):
    """RQ needs a connection that returns bytes (no ``decode_responses``). ``socket_timeout``:
    None for a worker, whose RQ sets it to its blocking dequeue's timeout + 10 s (RQ's
    ``Worker._set_connection`` raises any shorter one to that, so a worker is never cut off
    mid-BLPOP); :data:`REQUEST_TIMEOUT_S` for what answers a request."""
    import redis

    return redis.Redis.from_url(url, socket_connect_timeout=2.0, socket_timeout=socket_timeout)


def _timestamp(value: dt.datetime | None) -> float | None:
    if value is None:
        return None
    return (value if value.tzinfo else value.replace(tzinfo=dt.UTC)).timestamp()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def on_build_failure(job, connection, exc_type, exc_value, traceback) -> None:
    """RQ's failure callback of a build job, in the work horse (the build raised) or in whoever
    cleans the registry (the worker died). Records the reason in ``job.meta``; a build that
    raised is not retried (``retries_left = 0`` on the job RQ is about to re-queue or fail)."""
    from rq.exceptions import AbandonedJobError

    if exc_type is not None and issubclass(exc_type, AbandonedJobError):
        job.meta.setdefault("interruptions", []).append(
            {"at": time.time(), "worker": job.worker_name or "", "reason": WORKER_DIED}
        )
        job.meta["error"] = WORKER_DIED
    else:
        # two readers: a client of GET /jobs (the client-safe ``error``: a build's messages name
        # its dataset's paths, an OSError its file's) and the operator (``vloc jobs``, every word)
        said = getattr(exc_value, "operator_message", None) or f"{exc_type.__name__}: {exc_value}"
        job.meta["error"] = without_paths(getattr(exc_value, "message", None) or said)
        if said != job.meta["error"]:
            job.meta["error_detail"] = said
        job.retries_left = 0
    job.save_meta()


class JobQueue:
    """The build queue: RQ's queue :data:`QUEUE_NAME` on ``client`` (a bytes connection,
    :func:`rq_connection`)."""

    def __init__(self, client):
        from rq import Queue
        from rq.serializers import JSONSerializer

        self.client = client
        self.serializer = JSONSerializer
        self.queue = Queue(QUEUE_NAME, connection=client, serializer=JSONSerializer)

    @classmethod
    def from_url(cls, url: str) -> JobQueue:
        """The queue as a worker takes it (no command timeout of its own: RQ's)."""
        return cls(rq_connection(url))

    @classmethod
    def for_requests(cls, url: str) -> JobQueue:
        """The queue as the gateway and the CLI read and fill it: a Redis that does not answer
        is the queue's 503 after :data:`REQUEST_TIMEOUT_S`, not a request held forever."""
        return cls(rq_connection(url, socket_timeout=REQUEST_TIMEOUT_S))

    @contextmanager
    def _reachable(self) -> Iterator[None]:
        """A Redis that does not answer is the queue's 503 (``GET /jobs/{id}`` answered a plain
        500 while it was down), named by host, port and database (the URL may hold a password)."""
        import redis

        try:
            yield
        except redis.RedisError as exc:
            kwargs = self.client.connection_pool.connection_kwargs
            where = kwargs.get("path") or f"{kwargs.get('host')}:{kwargs.get('port')}"
            raise queue_unreachable(f"redis://{where}/{kwargs.get('db', 0)}", exc) from None

    def enqueue(self, spec: dict, kind: str = "build", retries: int = DEFAULT_RETRIES) -> str:
        from rq import Callback, Retry

        job_id = uuid.uuid4().hex[:12]
        with self._reachable():
            self.queue.enqueue(
                BUILD_FUNCTION,
                spec,
                job_id=job_id,
                description=f"{kind} {spec.get('name', '?') if isinstance(spec, dict) else '?'}",
                job_timeout=BUILD_TIMEOUT_S,
                result_ttl=JOB_TTL_S,
                failure_ttl=JOB_TTL_S,
                retry=Retry(max=retries) if retries > 0 else None,
                on_failure=Callback(on_build_failure),
                meta={"kind": kind, "retries": retries},
            )
            self.client.zadd(RECENT_KEY, {job_id: time.time()})
        return job_id

    def reap_abandoned(self) -> list[str]:
        """Jobs whose worker is gone (its RQ key expired, or it ran on this host and its process
        is dead): expire their executions now and let RQ's cleanup re-queue (retries left) or fail
        them; then RQ's usual cleanup of expired heartbeats. The ids of the jobs reaped."""
        from rq import Worker
        from rq.executions import Execution
        from rq.utils import parse_composite_key

        registry = self.queue.started_job_registry
        host, reaped = socket.gethostname(), []
        for entry in self.client.zrange(registry.key, 0, -1):
            composite = entry.decode()
            job_id, execution_id = parse_composite_key(composite)
            try:
                worker_name = Execution.fetch(execution_id, job_id, self.client).worker_name
            except Exception:  # the execution expired with its worker: RQ's cleanup handles it
                continue
            worker = Worker.find_by_key(
                Worker.redis_worker_namespace_prefix + worker_name, connection=self.client, serializer=self.serializer
            )
            dead = worker is None or (
                worker.hostname == host and worker.pid and (worker.pid == os.getpid() or not _pid_alive(worker.pid))
            )
            if dead:
                log.warning("job %s: its worker %s is gone; re-queueing or failing it", job_id, worker_name)
                self.client.zadd(registry.key, {composite: 0}, xx=True)
                reaped.append(job_id)
        registry.cleanup()
        return reaped

    def get(self, job_id: str, reap: bool = True) -> dict:
        with self._reachable():
            return self._get(job_id, reap)

    def _get(self, job_id: str, reap: bool) -> dict:
        from rq.exceptions import NoSuchJobError
        from rq.job import Job

        if reap:
            self.reap_abandoned()
        try:
            job = Job.fetch(job_id, connection=self.client, serializer=self.serializer)
        except (NoSuchJobError, ValueError):  # ValueError: not an id RQ could have made (`bad id`)
            raise JobNotFound(f"no job '{job_id}' (jobs are kept for 7 days); `vloc jobs` lists recent ones") from None
        rq_status = job.get_status().value
        out = {
            "id": job.id,
            "kind": job.meta.get("kind", "build"),
            "spec": job.args[0] if job.args else None,
            "status": STATUS.get(rq_status, rq_status),
            "rq_status": rq_status,
            "enqueued_at": _timestamp(job.enqueued_at),
            "started_at": _timestamp(job.started_at),
            "finished_at": _timestamp(job.ended_at),
            "worker": job.worker_name or None,
            "retries_left": job.retries_left or 0,
            "interruptions": job.meta.get("interruptions", []),
        }
        if "progress" in job.meta:
            out["progress"] = job.meta["progress"]
        if rq_status == "finished":
            out["result"] = job.return_value()
        elif out["status"] == "failed":
            result = job.latest_result()
            last_line = (result.exc_string or "").strip().splitlines()[-1:] if result else []
            out["error"] = job.meta.get("error") or (last_line[0] if last_line else rq_status)
            out["error_detail"] = job.meta.get("error_detail")  # the operator's: GET /jobs leaves it out
        return {k: v for k, v in out.items() if v is not None}

    def recent(self, limit: int = 20) -> list[dict]:
        with self._reachable():
            self.reap_abandoned()
            jobs = []
            for job_id in self.client.zrevrange(RECENT_KEY, 0, limit - 1):
                try:
                    jobs.append(self._get(job_id.decode(), reap=False))
                except JobNotFound:  # expired
                    self.client.zrem(RECENT_KEY, job_id)
            return jobs


PUBSUB_POLL_S = 1.0
"""How long the worker's RQ command thread blocks per read. RQ 3.1 reads for 60 s and, on a warm
shutdown, stops that thread after unsubscribing; since redis 8.2 the stop waits for the read, so
a worker whose thread had already taken the unsubscribe reply (a loaded machine) took up to a
minute to exit after SIGTERM, past a container's stop grace period."""


def build_worker(queue: JobQueue, name: str | None = None):
    """The RQ worker ``vloc worker`` runs on the build queue: one build at a time in a forked
    work horse, heartbeats every HEARTBEAT_S (retried through a Redis outage: the build goes
    on), registry cleaning every MAINTENANCE_S, and a warm shutdown within about PUBSUB_POLL_S
    of SIGTERM once no build runs."""
    import redis
    from rq import Worker

    class BuildWorker(Worker):
        redis_lost_at: float | None = None  # when a heartbeat first failed, in this outage

        def maintain_heartbeats(self, job, execution):
            # RQ lets a heartbeat's RedisError out of its horse monitor: the worker quit ("found
            # an unhandled exception"), its build died with it (PR_SET_PDEATHSIG) and a retry was
            # spent on a Redis blip. The build needs no Redis until it ends: keep watching it and
            # send the next heartbeat in HEARTBEAT_S. (An outage past HEARTBEAT_S + 60 s can
            # still let RQ's cleanup re-queue the job: a copy run meanwhile fails with
            # build_in_progress, the work directory's lock being held by this build.)
            try:
                super().maintain_heartbeats(job, execution)
            except redis.RedisError as exc:
                if self.redis_lost_at is None:
                    self.redis_lost_at = time.monotonic()
                    log.warning(
                        "job %s: Redis unreachable (%s); the build goes on, heartbeats retried every %d s",
                        job.id,
                        exc,
                        HEARTBEAT_S,
                    )
                return
            if self.redis_lost_at is not None:
                log.info("job %s: Redis is back after %.0f s", job.id, time.monotonic() - self.redis_lost_at)
                self.redis_lost_at = None

        # the work horse: a build that ends while Redis is down could not record its outcome
        # (the horse exited 1, RQ's post-mortem read the job's status, and that ConnectionError
        # made the worker quit, its finished build's job left "started" to be re-run). A build
        # needs Redis only at its end, so its end waits for Redis, within the job's timeout.
        def _finalize_success(self, job, queue, execution, return_value):
            self._wait_for_redis(job)
            super()._finalize_success(job, queue, execution, return_value)

        def _finalize_failure(self, job, queue, execution, exc_info):
            self._wait_for_redis(job)
            super()._finalize_failure(job, queue, execution, exc_info)

        def _wait_for_redis(self, job) -> None:
            lost_at = None
            while True:
                try:
                    self.connection.ping()
                except redis.RedisError as exc:
                    if lost_at is None:
                        lost_at = time.monotonic()
                        log.warning(
                            "job %s: the build ended while Redis is unreachable (%s); its outcome is recorded "
                            "once Redis is back (retried every %g s)",
                            job.id,
                            exc,
                            REDIS_RETRY_S,
                        )
                    time.sleep(REDIS_RETRY_S)
                    continue
                if lost_at is not None:
                    log.info(
                        "job %s: Redis is back after %.0f s; recording the build's outcome",
                        job.id,
                        time.monotonic() - lost_at,
                    )
                return

        def subscribe(self):  # RQ's own, but for the read's length
            self.log.info("Worker %s: subscribing to channel %s", self.name, self.pubsub_channel_name)
            self.pubsub = self.connection.pubsub()
            self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
            self.pubsub_thread = self.pubsub.run_in_thread(
                sleep_time=PUBSUB_POLL_S, daemon=True, exception_handler=self._pubsub_exception_handler
            )

        def handle_exception(self, job, *exc_info):
            # a user's error (a dataset removed before its job ran, a spec this worker cannot
            # read: a 4xx VlocError) is one line in the job's log (run_queued_build) and the job
            # fails with its message; RQ's traceback of vloc's own frames beside it buried that
            # line. A fault of vloc's (any other exception, a VlocError of 5xx) keeps the
            # traceback. This worker has no exception handlers of its own to run.
            error = exc_info[1]
            if isinstance(error, VlocError) and error.http_status < 500 and not self._exc_handlers:
                return
            super().handle_exception(job, *exc_info)

    return BuildWorker(
        [queue.queue],
        connection=queue.client,
        serializer=queue.serializer,
        name=name,
        job_monitoring_interval=HEARTBEAT_S,
        maintenance_interval=MAINTENANCE_S,
    )


def maps_channel(client) -> str:
    """The channel of map announcements for the client's database: Redis delivers a channel's
    messages to every subscriber of the server whatever database it selected, so two
    deployments on db 0 and db 5 of one Redis would pre-load each other's maps."""
    return f"{MAPS_CHANNEL}:{client.connection_pool.connection_kwargs.get('db', 0)}"


def publish_map_version(client, name: str, version: str) -> None:
    client.publish(maps_channel(client), json.dumps({"map": name, "version": version}))


def parse_map_announcement(data) -> tuple[str, str] | None:
    """(map, version) of an announcement, or None (logged) for one that is not vloc's: anything
    may publish on a Redis channel, and the listener must outlive it."""
    try:
        event = json.loads(data)
        name, version = event["map"], event["version"]
        if isinstance(name, str) and isinstance(version, str):
            return name, version
    except (ValueError, TypeError, KeyError):
        pass
    log.warning("ignoring a map announcement that is not vloc's: %s", quoted(data))
    return None


def watch_map_versions(url: str, on_version: Callable[[str, str], None], retry_s: float = 2.0) -> threading.Thread:
    """Call ``on_version(map, version)`` for every announced version, in a daemon thread that
    reconnects when Redis goes away."""
    import redis

    def listen():
        while True:
            try:
                client = redis_client(url)
                pubsub = client.pubsub(ignore_subscribe_messages=True)
                pubsub.subscribe(maps_channel(client))
                for message in pubsub.listen():
                    announced = parse_map_announcement(message["data"])
                    if announced is None:
                        continue
                    log.info("map %s/%s published: pre-loading it", *announced)
                    try:
                        on_version(*announced)
                    except VlocError as exc:
                        log.warning("pre-loading %s/%s failed: %s", *announced, exc.message)
            except redis.RedisError as exc:
                log.warning("map notifications interrupted (%s); reconnecting in %.0f s", exc, retry_s)
                time.sleep(retry_s)

    thread = threading.Thread(target=listen, name="map-notifications", daemon=True)
    thread.start()
    return thread


def preload_and_watch(registry: MapRegistry, preload: Callable[[str, str], None], redis_url: str | None) -> None:
    """Load the published version of every map now, and every newly published one when Redis
    announces it."""
    for name in registry.names():
        version = registry.resolve(name)
        try:
            preload(name, version)
            log.info("pre-loaded %s/%s", name, version)
        except VlocError as exc:  # one broken map must not keep the others from being served
            log.warning("cannot pre-load %s/%s: %s", name, version, exc.message)
    if redis_url:
        watch_map_versions(redis_url, preload)
