"""Redis-backed map-build jobs and map-version notifications (the distributed deployment).

Jobs: ``vloc build --enqueue ...`` stores the build's options as a job and pushes its id on a
list; ``vloc worker`` pops ids (BLPOP: each job goes to exactly one worker), runs the build and
records the outcome. A job is a Redis hash ``vloc:job:<id>`` (status queued -> running -> done
| failed, timestamps, the published version or the error), kept for a week.

Notifications: after publishing a version the worker announces ``{"map", "version"}`` on the
``vloc:maps`` channel; every service pre-loads that version, so the first requests that resolve
the new ``CURRENT`` find it warm. Services do not depend on the message to switch (the registry
re-reads ``CURRENT`` per request); a lost message only costs the first request the loading time.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
import uuid
from collections.abc import Callable

from services.common.errors import NotFound, VlocError
from services.common.registry import MapRegistry

log = logging.getLogger("vloc.jobs")

QUEUE_KEY = "vloc:jobs:queue"
RECENT_KEY = "vloc:jobs:recent"  # sorted set of job ids by enqueue time
MAPS_CHANNEL = "vloc:maps"
JOB_TTL_S = 7 * 24 * 3600


class JobNotFound(NotFound):
    code = "job_not_found"


def redis_client(url: str):
    import redis

    return redis.Redis.from_url(url, decode_responses=True, socket_connect_timeout=2.0)


class JobQueue:
    def __init__(self, client):
        self.client = client

    @classmethod
    def from_url(cls, url: str) -> JobQueue:
        return cls(redis_client(url))

    def enqueue(self, spec: dict, kind: str = "build") -> str:
        job_id = uuid.uuid4().hex[:12]
        key = f"vloc:job:{job_id}"
        now = time.time()
        with self.client.pipeline() as pipe:
            pipe.hset(
                key,
                mapping={"id": job_id, "kind": kind, "spec": json.dumps(spec), "status": "queued", "enqueued_at": now},
            )
            pipe.expire(key, JOB_TTL_S)
            pipe.zadd(RECENT_KEY, {job_id: now})
            pipe.rpush(QUEUE_KEY, job_id)
            pipe.execute()
        return job_id

    def get(self, job_id: str) -> dict:
        job = self.client.hgetall(f"vloc:job:{job_id}")
        if not job:
            raise JobNotFound(f"no job '{job_id}' (jobs are kept for 7 days); `vloc jobs` lists recent ones")
        for field in ("spec", "result"):
            if field in job:
                job[field] = json.loads(job[field])
        for field in ("enqueued_at", "started_at", "finished_at"):
            if field in job:
                job[field] = float(job[field])
        return job

    def recent(self, limit: int = 20) -> list[dict]:
        jobs = []
        for job_id in self.client.zrevrange(RECENT_KEY, 0, limit - 1):
            try:
                jobs.append(self.get(job_id))
            except JobNotFound:  # expired
                self.client.zrem(RECENT_KEY, job_id)
        return jobs

    def next_job(self, timeout_s: float) -> str | None:
        popped = self.client.blpop([QUEUE_KEY], timeout=timeout_s)
        return popped[1] if popped else None

    def update(self, job_id: str, **fields) -> None:
        encoded = {k: json.dumps(v) if isinstance(v, (dict, list)) else v for k, v in fields.items()}
        self.client.hset(f"vloc:job:{job_id}", mapping=encoded)


def run_worker(
    queue: JobQueue,
    execute: Callable[[dict], dict],
    notify: Callable[[str, str], None],
    stop: threading.Event,
    poll_s: float = 2.0,
) -> None:
    """Run jobs until ``stop`` is set. ``execute(spec)`` builds and returns ``{"map", "version",
    ...}``; ``notify(map, version)`` announces the published version. A failed build marks its
    job failed with the reason and the worker goes on."""
    worker = f"{socket.gethostname()}:{threading.get_native_id()}"
    while not stop.is_set():
        job_id = queue.next_job(poll_s)
        if job_id is None:
            continue
        queue.update(job_id, status="running", started_at=time.time(), worker=worker)
        log.info("job %s: running", job_id)
        try:
            result = execute(queue.get(job_id)["spec"])
        except Exception as exc:  # any failed build fails its job, never the worker
            message = getattr(exc, "message", None) or f"{type(exc).__name__}: {exc}"
            queue.update(job_id, status="failed", finished_at=time.time(), error=message)
            log.warning("job %s failed: %s", job_id, message)
            continue
        queue.update(job_id, status="done", finished_at=time.time(), result=result)
        log.info("job %s: published %s/%s", job_id, result["map"], result["version"])
        if result.get("published"):
            notify(result["map"], result["version"])


def publish_map_version(client, name: str, version: str) -> None:
    client.publish(MAPS_CHANNEL, json.dumps({"map": name, "version": version}))


def watch_map_versions(url: str, on_version: Callable[[str, str], None], retry_s: float = 2.0) -> threading.Thread:
    """Call ``on_version(map, version)`` for every announced version, in a daemon thread that
    reconnects when Redis goes away."""
    import redis

    def listen():
        while True:
            try:
                pubsub = redis_client(url).pubsub(ignore_subscribe_messages=True)
                pubsub.subscribe(MAPS_CHANNEL)
                for message in pubsub.listen():
                    event = json.loads(message["data"])
                    log.info("map %s/%s published: pre-loading it", event["map"], event["version"])
                    try:
                        on_version(event["map"], event["version"])
                    except VlocError as exc:
                        log.warning("pre-loading %s/%s failed: %s", event["map"], event["version"], exc.message)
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
