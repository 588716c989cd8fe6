"""Queued builds survive a killed worker (services/common/jobs.py on RQ, index_builder/chunks.py):
a real Redis, real `vloc worker` processes, a real 23-image corridor subset in chunks of 3.
SIGKILL the worker while it extracts: the job is re-queued (or, on its last try, failed with
the reason), never left "running", and CURRENT stays on the old version; the next worker
resumes from the saved chunks (reused, not extracted again) and publishes a map that serves."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from index_builder.build import BuildOptions
from index_builder.build_job import BuildJob
from services.common.config import Settings
from services.common.jobs import HEARTBEAT_S, WORKER_DIED, JobQueue
from services.common.mapstore import current_version, list_versions
from tests.test_build_job import queue, redis_url  # noqa: F401  (fixtures: a Redis of our own, flushed)

pytestmark = pytest.mark.slow

CHUNK = 3  # 23 images: 8 chunks


@pytest.fixture(scope="module")
def subset(shared_data, tmp_path_factory) -> Path:
    """Every fifth corridor database image."""
    folder = tmp_path_factory.mktemp("corridor_subset")
    for image in sorted((shared_data / "corridor" / "database").glob("*.jpg"))[::5]:
        shutil.copy(image, folder / image.name)
    return folder


@pytest.fixture(scope="module")
def old_maps(subset, tmp_path_factory) -> Path:
    """A maps directory where `corridor` is published, from a different image list (the version a
    crashed build must leave published)."""
    from index_builder.build import build_map

    folder, maps = tmp_path_factory.mktemp("old_images"), tmp_path_factory.mktemp("old_maps")
    for image in sorted(subset.glob("*.jpg"))[::2]:
        shutil.copy(image, folder / image.name)
    build_map(folder, maps, "corridor", BuildOptions(progress=False))
    return maps


@pytest.fixture
def maps(old_maps, tmp_path) -> Path:
    shutil.copytree(old_maps, tmp_path / "maps")
    return tmp_path / "maps"


def start_worker(maps: Path, redis_url: str, log: Path) -> subprocess.Popen:  # noqa: F811
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "index_builder.cli", "worker", "--maps-dir", str(maps), "--redis-url", redis_url],
            env={**os.environ, "OMP_NUM_THREADS": "1"},
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def stop(worker: subprocess.Popen) -> None:
    """SIGTERM: RQ's warm shutdown (an idle worker exits at once)."""
    worker.terminate()
    try:
        worker.wait(timeout=60)
    except subprocess.TimeoutExpired:
        worker.kill()
        worker.wait()
        pytest.fail("the worker did not stop within 60 s of SIGTERM")


def chunk_files(maps: Path) -> list[Path]:
    return sorted((maps / "corridor").glob(".work-*/chunk-*.npz"))


def kill_while_extracting(worker: subprocess.Popen, maps: Path, log: Path) -> int:
    """SIGKILL the worker once a chunk is saved; the chunks saved when its build died."""
    deadline = time.monotonic() + 240
    while not chunk_files(maps):
        assert worker.poll() is None, log.read_text()[-3000:]
        assert time.monotonic() < deadline, f"no chunk saved:\n{log.read_text()[-3000:]}"
        time.sleep(0.05)
    worker.kill()
    worker.wait()
    time.sleep(1.0)  # the work horse dies with its worker (PR_SET_PDEATHSIG)
    saved = len(chunk_files(maps))
    time.sleep(1.0)
    assert len(chunk_files(maps)) == saved, "the build went on after its worker was killed"
    assert 1 <= saved < 8, f"killed after {saved} of 8 chunks: not mid-extraction"
    return saved


def wait_for(queue: JobQueue, job_id: str, statuses: tuple[str, ...], timeout_s: float = 300) -> dict:  # noqa: F811
    deadline = time.monotonic() + timeout_s
    while (job := queue.get(job_id))["status"] not in statuses:
        assert time.monotonic() < deadline, job
        time.sleep(0.3)
    return job


def test_a_killed_build_is_requeued_and_resumes_from_its_finished_chunks(queue, redis_url, maps, subset, tmp_path):  # noqa: F811
    started = time.monotonic()
    before = current_version(maps, "corridor")
    job_id = queue.enqueue(BuildJob.create(subset, "corridor", BuildOptions(chunk_size=CHUNK)).to_spec())
    first = start_worker(maps, redis_url, tmp_path / "worker1.log")
    saved = kill_while_extracting(first, maps, tmp_path / "worker1.log")

    # the dead worker's execution is reaped at once (its process is gone from this host) and
    # RQ's cleanup re-queues the job, counting the try; it is never left "running"
    job = queue.get(job_id)
    assert job["status"] == "queued" and job["rq_status"] == "queued", job
    assert job["retries_left"] == 1 and [i["reason"] for i in job["interruptions"]] == [WORKER_DIED]
    assert current_version(maps, "corridor") == before and list_versions(maps, "corridor") == [before]

    log = tmp_path / "worker2.log"
    second = start_worker(maps, redis_url, log)
    try:
        job = wait_for(queue, job_id, ("done", "failed"))
    finally:
        stop(second)
    assert job["status"] == "done", job
    result = job["result"]
    assert result["images"] == 23 and result["chunks"] == {"total": 8, "reused": saved, "size": CHUNK}
    assert f"8 chunks of {CHUNK} images, {saved} reused from an earlier run, {8 - saved} extracted" in log.read_text()
    assert job["progress"] == {"chunks_done": 8, "chunks_total": 8, "chunks_reused": saved}
    assert current_version(maps, "corridor") == result["version"] != before
    assert not list((maps / "corridor").glob(".work-*")), "the work directory is removed once published"

    # the published map serves (a database image the old version did not have)
    app = TestClient(build_embedded_app_for(maps))
    query = sorted(subset.glob("*.jpg"))[7]
    with open(query, "rb") as image:
        r = app.post("/localize", params={"map": "corridor"}, files={"image": ("q.jpg", image)})
    assert r.status_code == 200, r.text
    body = r.json()  # a weak margin on 23 images may be low_confidence; the top candidate is the image
    assert body["map"]["version"] == result["version"] and body["status"] in ("ok", "low_confidence"), body
    assert query.name in str(body["candidates"][0]), body["candidates"][0]
    print(f"crash + resume: {time.monotonic() - started:.1f} s")


def build_embedded_app_for(maps: Path):
    from services.embedded import build_embedded_app

    return build_embedded_app(Settings(maps_dir=maps, cache_ttl_s=0))


def test_a_killed_build_on_its_last_try_fails_with_the_reason(queue, redis_url, maps, subset, tmp_path):  # noqa: F811
    started = time.monotonic()
    before = current_version(maps, "corridor")
    job_id = queue.enqueue(BuildJob.create(subset, "corridor", BuildOptions(chunk_size=CHUNK)).to_spec(), retries=0)
    worker = start_worker(maps, redis_url, tmp_path / "worker.log")
    kill_while_extracting(worker, maps, tmp_path / "worker.log")
    assert queue.get(job_id, reap=False)["status"] == "running"  # nothing has looked yet
    # RQ's own path (a worker that died on another host): its heartbeat expires HEARTBEAT_S + 60 s
    # after the last one, and the next registry cleanup (any idle worker, every MAINTENANCE_S)
    # fails the job; here the cleanup is asked about a moment past that
    queue.queue.started_job_registry.cleanup(time.time() + HEARTBEAT_S + 61)
    job = queue.get(job_id, reap=False)
    assert job["status"] == "failed" and job["error"] == WORKER_DIED, job
    assert len(job["interruptions"]) == 1 and job["retries_left"] == 0
    assert current_version(maps, "corridor") == before and list_versions(maps, "corridor") == [before]
    print(f"crash, no retry left: {time.monotonic() - started:.1f} s")


HOLD_WORK_DIRECTORY = """
import sys, time
from index_builder.chunks import ExtractionChunks
ExtractionChunks(sys.argv[1], 1).claim()
print("held", flush=True)
time.sleep(600)
"""


def test_the_same_build_running_twice_fails_the_copy_and_a_dead_owner_frees_it(maps, subset):
    """Two identical queued jobs share one work directory (its name is the build's key): the
    second, extracting into it while the first publishes and deletes it, lost chunks under the
    first. While another process owns the directory the copy is refused with the reason and
    nothing of the first's is touched; once that process is SIGKILLed (a worker dies) the kernel
    has released it and the same job builds and publishes."""
    from index_builder.build import work_key
    from index_builder.build_job import run_build_job
    from services.common.datasets import load_dataset
    from services.common.errors import BuildInProgress

    job = BuildJob.create(subset, "corridor", BuildOptions(chunk_size=CHUNK))
    key = work_key(Path(job.source), None, job.name, job.options, load_dataset(subset))
    work = maps / "corridor" / f".work-{key}"
    work.mkdir()
    (work / "chunk-00000.npz").write_bytes(b"the first job's chunk")
    owner = subprocess.Popen([sys.executable, "-c", HOLD_WORK_DIRECTORY, str(work)], stdout=subprocess.PIPE, text=True)
    try:
        assert owner.stdout.readline().strip() == "held"
        before = list_versions(maps, "corridor")
        with pytest.raises(BuildInProgress, match="the same build .* is already running in another job or process"):
            run_build_job(job.to_spec(), maps)
        assert (work / "chunk-00000.npz").read_bytes() == b"the first job's chunk"
        assert list_versions(maps, "corridor") == before
    finally:
        owner.kill()
        owner.wait()
    orphan = maps / "corridor" / ".work-0123456789abcdef"  # a crashed build whose dataset changed since
    orphan.mkdir()
    (orphan / "chunk-00000.npz").write_bytes(b"a chunk no build resumes")
    result = run_build_job(job.to_spec(), maps)  # the unreadable chunk is extracted again
    assert result["images"] == 23 and result["chunks"]["reused"] == 0
    assert current_version(maps, "corridor") == result["version"] not in before
    assert not list((maps / "corridor").glob(".work-*")), "its work directory, its lock and the orphan are removed"


def test_a_publish_removes_the_work_directories_no_build_holds_and_keeps_a_held_one(tmp_path, caplog):
    """A `.work-<key>` whose key changed between a crash and the retry (a photo added), or of a
    job that failed for good, stayed in the map's folder for ever."""
    from index_builder.chunks import ExtractionChunks

    own, orphan, lone_lock, held = (tmp_path / f".work-{key}" for key in ("own", "orphan", "lonelock", "held"))
    orphan.mkdir()
    (orphan / "chunk-00000.npz").write_bytes(b"chunk")
    (tmp_path / ".work-orphan.lock").touch()
    (tmp_path / ".work-lonelock.lock").touch()
    held.mkdir()
    (held / "chunk-00000.npz").write_bytes(b"a running build's chunk")
    (tmp_path / "v1").mkdir()  # a version: not a work directory
    owner = subprocess.Popen([sys.executable, "-c", HOLD_WORK_DIRECTORY, str(held)], stdout=subprocess.PIPE, text=True)
    try:
        assert owner.stdout.readline().strip() == "held"
        chunks = ExtractionChunks(own, 1)
        chunks.claim()
        chunks.remove()
        with caplog.at_level("INFO", logger="vloc.build"):
            assert chunks.remove_unowned_siblings() == [lone_lock, orphan]
        left = sorted(p.name for p in tmp_path.iterdir())
        assert left == [".work-held", ".work-held.lock", "v1"], left
        assert (held / "chunk-00000.npz").read_bytes() == b"a running build's chunk"
        said = [r.getMessage() for r in caplog.records]
        assert any(m.startswith("removed .work-orphan: ") for m in said) and any("kept" in m for m in said), said
    finally:
        owner.kill()
        owner.wait()


def test_a_redis_outage_longer_than_a_heartbeat_leaves_the_worker_and_its_build_running(maps, subset, tmp_path):
    """Redis stopped for 15 s while a build extracted killed `vloc worker` (RQ's horse monitor let
    the heartbeat's ConnectionError out), the build with it, and spent a retry; a progress update
    that could not be saved failed the build. A Redis of its own, stopped and started again."""
    import redis

    from tests.servers import free_port

    port, data = free_port(), tmp_path / "redis"
    data.mkdir()
    server = ["redis-server", "--port", str(port), "--bind", "127.0.0.1", "--dir", str(data), "--save", ""]
    url = f"redis://127.0.0.1:{port}/0"

    def start_redis() -> None:
        subprocess.run([*server, "--daemonize", "yes"], check=True)
        deadline = time.monotonic() + 10
        while True:
            try:
                redis.Redis.from_url(url).ping()
                return
            except redis.ConnectionError:
                assert time.monotonic() < deadline, "redis-server did not start"
                time.sleep(0.1)

    start_redis()
    jobs = JobQueue.from_url(url)
    log = tmp_path / "worker.log"
    worker = None
    try:
        job_id = jobs.enqueue(BuildJob.create(subset, "corridor", BuildOptions(chunk_size=CHUNK)).to_spec())
        worker = start_worker(maps, url, log)
        deadline = time.monotonic() + 240
        while len(chunk_files(maps)) < 2:
            assert worker.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.05)
        with contextlib.suppress(redis.ConnectionError):  # the server may close the connection as it goes
            redis.Redis.from_url(url).shutdown(save=True)
        with pytest.raises(redis.ConnectionError):
            redis.Redis.from_url(url).ping()
        time.sleep(15)  # a heartbeat (every HEARTBEAT_S) and progress updates fail meanwhile
        assert worker.poll() is None, f"the worker quit while Redis was down:\n{log.read_text()[-3000:]}"
        start_redis()
        job = wait_for(jobs, job_id, ("done", "failed"))
        assert job["status"] == "done", job
        assert job["interruptions"] == [] and job["retries_left"] == 2, job
        assert worker.poll() is None
        text = log.read_text()
        assert "Redis unreachable" in text and "the build goes on" in text and "quitting" not in text, text[-3000:]
        assert current_version(maps, "corridor") == job["result"]["version"]
    finally:
        if worker is not None:
            stop(worker)
        with contextlib.suppress(redis.ConnectionError):
            redis.Redis.from_url(url).shutdown(nosave=True)
