"""A queued map build (``vloc build --enqueue``, run by ``vloc worker``): the build's typed
options, not the command line that queued it, so renaming a flag cannot break a job already
in the queue.

The spec stored with a job is ``BuildJob.model_dump(mode="json")``. ``schema_version`` says
which shape it has; a worker refuses (fails the job, saying why) a version it does not know and
the command-line specs older versions queued, rather than guessing what they meant.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, ValidationError

from index_builder.build import BuildOptions
from services.common.errors import InvalidInput, VlocError

SCHEMA_VERSION = 1


class InvalidBuildJob(InvalidInput):
    code = "invalid_build_job"


class BuildJob(BaseModel):
    """What a worker builds: the dataset at ``source`` (with ``image_root`` for a CSV's relative
    paths) into the map ``name`` of the worker's own maps directory, with ``options``. Paths are
    absolute, as the machine that queued the job saw them: the worker must see the same ones."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: Literal[1] = SCHEMA_VERSION
    source: str
    name: str
    image_root: str | None = None
    options: BuildOptions

    @classmethod
    def create(cls, source: Path, name: str, options: BuildOptions, image_root: Path | None = None) -> BuildJob:
        """The job of one ``vloc build``: paths made absolute here, no progress bar (a worker
        has no terminal)."""
        scene = Path(options.scene).resolve() if options.scene else None
        return cls(
            source=str(Path(source).resolve()),
            name=name,
            image_root=str(Path(image_root).resolve()) if image_root else None,
            options=replace(options, scene=scene, progress=False),
        )

    def to_spec(self) -> dict:
        """The JSON-ready dict stored as the job's spec."""
        return self.model_dump(mode="json")


def parse_build_job(spec) -> BuildJob:
    """The queued spec as a :class:`BuildJob`, or :class:`InvalidBuildJob` saying what is wrong
    with it."""
    if not isinstance(spec, dict):
        raise InvalidBuildJob(f"a build job's spec is a JSON object, got {type(spec).__name__}")
    if "schema_version" not in spec:
        raise InvalidBuildJob(
            "this job was queued by an older vloc, as command-line options without a "
            "schema_version: queue the build again with `vloc build ... --enqueue`"
        )
    version = spec["schema_version"]
    if version != SCHEMA_VERSION:
        raise InvalidBuildJob(
            f"build job schema_version {version!r} is not one this worker reads (it reads "
            f"{SCHEMA_VERSION}): run a worker of the vloc version that queued it, or queue it again"
        )
    try:
        return BuildJob.model_validate(spec)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'spec'}: {e['msg']}" for e in exc.errors())
        raise InvalidBuildJob(f"invalid build job (schema_version {SCHEMA_VERSION}): {problems}") from None
    except VlocError as exc:  # a D&C or re-ranking option its own checks refuse
        raise InvalidBuildJob(f"invalid build job: {exc.message}") from None


def run_build_job(spec: dict, maps_dir: Path, on_progress=None) -> dict:
    """What a worker does with one job: check the spec, build the map into ``maps_dir``,
    resuming from the chunks a crashed run of the same job finished; the job's result.
    ``on_progress(dict)`` sees the extraction's progress (chunks done, reused)."""
    from index_builder.build import build_map

    job = parse_build_job(spec)
    options = replace(job.options, progress=False)
    result = build_map(
        Path(job.source),
        Path(maps_dir),
        job.name,
        options,
        Path(job.image_root) if job.image_root else None,
        resume=True,
        on_progress=on_progress,
    )
    m = result.manifest
    return {
        "map": m.name,
        "version": m.version,
        "images": m.counts["images"],
        "published": options.make_current,
        "skipped": len(result.problems),
        "seconds": round(result.seconds["total"], 1),
        "chunks": result.chunks,
    }


# the maps directory of this worker process (``vloc worker --maps-dir``), set before RQ forks
# the work horse that calls run_queued_build; None: the settings' (VLOC_MAPS_DIR)
WORKER_MAPS_DIR: Path | None = None


def _die_with_parent() -> None:
    """RQ runs a job in a forked work horse of its own process group: if the worker is killed,
    the build must die with it (not publish behind the back of the job RQ has since re-queued
    or failed). Linux only; elsewhere a no-op."""
    import ctypes
    import os
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the worker died before the call
        os._exit(1)


def run_queued_build(spec: dict) -> dict:
    """The function RQ calls for a job queued by ``vloc build --enqueue``
    (:data:`services.common.jobs.BUILD_FUNCTION`): builds into the worker's maps directory,
    keeps its progress in the job's meta, announces the published version."""
    import logging

    import redis
    from rq import get_current_job

    from services.common.config import Settings
    from services.common.jobs import publish_map_version

    log = logging.getLogger("vloc.worker")
    current = get_current_job()
    if current is not None:
        _die_with_parent()
    maps_dir = WORKER_MAPS_DIR or Settings().maps_dir
    name = spec.get("name", "?") if isinstance(spec, dict) else "?"
    job_id = current.id if current else "-"
    attempt = 1 + len(current.meta.get("interruptions", [])) if current else 1
    log.info("job %s: building map %s into %s (attempt %d)", job_id, name, maps_dir, attempt)

    def on_progress(progress: dict) -> None:
        if current is None:
            return
        current.meta["progress"] = progress
        try:
            current.save_meta()
        except redis.RedisError as exc:  # Redis down: the next chunk's update says it, the build goes on
            log.warning("job %s: progress not saved (%s): %s", job_id, exc, progress)

    try:
        result = run_build_job(spec, maps_dir, on_progress)
    except VlocError as exc:
        log.warning("job %s failed: %s", job_id, exc.message)
        raise
    chunks = result["chunks"]
    # a --no-publish build is not live: the line says so, and how to make it live
    note = "" if result["published"] else f" (not published: `vloc publish {result['map']} {result['version']}`)"
    log.info(
        "job %s: %s %s/%s%s (%d images; %d of %d extraction chunks reused from an earlier run)",
        job_id,
        "published" if result["published"] else "built",
        result["map"],
        result["version"],
        note,
        result["images"],
        chunks["reused"],
        chunks["total"],
    )
    if result["published"] and current is not None:
        try:
            publish_map_version(current.connection, result["map"], result["version"])
        except redis.RedisError as exc:  # the services find it by CURRENT on the next request anyway
            log.warning("job %s: %s/%s not announced (%s)", job_id, result["map"], result["version"], exc)
    return result
