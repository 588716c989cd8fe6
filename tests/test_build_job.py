"""Queued builds carry typed options (index_builder/build_job.py): a BuildJob survives JSON,
`vloc build --enqueue` stores one, and a worker fails a spec it cannot read - an argv-style spec
older versions queued, or an unknown schema_version - with the reason, and goes on."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import redis

from index_builder.build import BuildOptions
from index_builder.build_job import SCHEMA_VERSION, BuildJob, InvalidBuildJob, parse_build_job
from index_builder.cli import build_parser, main
from index_builder.cli.build import build_options
from services.common.errors import StageUnavailable
from services.common.jobs import JobQueue
from services.descriptor.preprocessing import Preprocess
from services.index.dnc import DnCConfig
from services.rerank.config import get_preset
from tests.test_distributed_topology import start_redis

# what `vloc build --enqueue` queued before jobs were typed: the parsed command line
LEGACY_SPEC = {
    "source": "/data/town",
    "name": "town",
    "image_root": None,
    "model": "effnet-lite0-gem",
    "model_config": None,
    "model_weights": None,
    "resize": "shorter_side:512",
    "pca_dim": None,
    "pca_whiten": False,
    "index": "Flat",
    "rescore": 200,
    "dnc": True,
    "dnc_config": ["epochs=2"],
    "top_cells": 10,
    "cell_lists": "Flat",
    "rerank": None,
    "rerank_config": None,
    "rerank_k": 10,
    "scene": None,
    "scene_geo": None,
    "batch_size": 8,
    "version": None,
    "no_publish": False,
}


def every_option() -> BuildOptions:
    return BuildOptions(
        model_config={"level": "s32"},
        preprocess=Preprocess("hard_resize", 480, width=640),
        pca_dim=64,
        pca_whiten=True,
        factory="IVF16,PQ8",
        rescore=50,
        batch_size=4,
        dnc=DnCConfig(epochs=2, head="ce"),
        dnc_top_n=5,
        cell_lists="PQ8",
        rerank=get_preset("sift", max_keypoints=1024),
        rerank_k=7,
        scene=Path("/scenes/town.glb"),
        scene_geo=(45.0, 7.6, 240.0),
        version="v1",
        make_current=False,
        progress=False,
    )


def test_a_build_job_round_trips_through_json():
    job = BuildJob(source="/data/town", name="town", image_root="/data", options=every_option())
    spec = json.loads(json.dumps(job.model_dump(mode="json")))
    assert spec["schema_version"] == SCHEMA_VERSION
    assert spec["options"]["dnc"]["head"] == "ce" and spec["options"]["scene"] == "/scenes/town.glb"
    back = parse_build_job(spec)
    assert back == job
    assert isinstance(back.options.preprocess, Preprocess) and isinstance(back.options.dnc, DnCConfig)
    assert back.options.rerank == get_preset("sift", max_keypoints=1024)
    assert back.options.scene == Path("/scenes/town.glb") and back.options.scene_geo == (45.0, 7.6, 240.0)
    assert BuildOptions.from_dict(json.loads(json.dumps(every_option().to_dict()))) == every_option()


def test_the_job_of_a_command_line_is_its_parsed_options(tmp_path):
    argv = [
        "build",
        str(tmp_path / "images"),
        "--name",
        "town",
        "--resize",
        "center_crop:384",
        "--dnc",
        "--dnc-config",
        "epochs=2",
        "--rerank",
        "sift",
        "--rerank-config",
        "max_keypoints=1024",
        "--scene",
        "town.glb",
        "--scene-geo",
        "45,7.6,240",
        "--no-publish",
    ]
    args = build_parser().parse_args(argv)
    job = BuildJob.create(args.source, args.name, build_options(args), args.image_root)
    assert job.source == str((tmp_path / "images").resolve()) and job.image_root is None
    options = parse_build_job(job.to_spec()).options
    assert options.preprocess == Preprocess("center_crop", 384) and options.dnc == DnCConfig(epochs=2)
    assert options.rerank.max_keypoints == 1024 and options.scene == Path("town.glb").resolve()
    assert options.scene_geo == (45.0, 7.6, 240.0) and not options.make_current and not options.progress


def test_specs_a_worker_cannot_read_say_why():
    with pytest.raises(InvalidBuildJob, match="older vloc"):
        parse_build_job(LEGACY_SPEC)
    spec = BuildJob(source="/d", name="m", options=BuildOptions()).to_spec()
    with pytest.raises(InvalidBuildJob, match="schema_version 2 is not one this worker reads"):
        parse_build_job({**spec, "schema_version": 2})
    with pytest.raises(InvalidBuildJob, match="options.bogus"):
        parse_build_job({**spec, "options": {**spec["options"], "bogus": 1}})
    with pytest.raises(InvalidBuildJob, match="head must be one of"):
        parse_build_job({**spec, "options": {**spec["options"], "dnc": {"head": "nope"}}})
    with pytest.raises(InvalidBuildJob, match="JSON object"):
        parse_build_job(["build", "/d", "--name", "m"])


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    """A Redis of our own on a spare port, or a spare database of the one scripts/test.sh starts
    (so this module's worker never takes the distributed tests' jobs)."""
    url, pidfile = start_redis(tmp_path_factory.mktemp("redis"))
    if pidfile is None:  # the one scripts/test.sh started: a database of it that no other test uses
        yield url.rsplit("/", 1)[0] + "/7"
        return
    try:
        yield url
    finally:
        deadline = time.monotonic() + 10
        while not pidfile.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        if pidfile.exists():
            subprocess.run(["kill", pidfile.read_text().strip()], check=False)


@pytest.fixture
def queue(redis_url) -> JobQueue:
    queue = JobQueue.from_url(redis_url)
    for _ in range(50):  # the server daemonizes before it accepts connections
        try:
            queue.client.flushdb()
            break
        except redis.ConnectionError:
            time.sleep(0.1)
    return queue


def test_enqueue_stores_a_build_job(queue, redis_url, tmp_path, capsys):
    assert main(["build", str(tmp_path), "--name", "town", "--dnc", "--enqueue", "--redis-url", redis_url]) == 0
    job_id = capsys.readouterr().out.split("queued build job ")[1].split(":")[0]
    job = queue.get(job_id)
    assert job["status"] == "queued" and job["spec"]["schema_version"] == SCHEMA_VERSION
    assert parse_build_job(job["spec"]) == BuildJob.create(tmp_path, "town", BuildOptions(dnc=DnCConfig()))


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--name", "town", "--source-missing"], "does not exist"),
        (["--name", "../town"], "map name '../town' must be"),
        (["--name", "town", "--scene", "/no/such/scene.glb"], "--scene /no/such/scene.glb: no such file"),
        (["--name", "town", "--maps-dir", "/tmp/elsewhere"], "--maps-dir does not apply with --enqueue"),
    ],
)
def test_a_build_that_would_fail_is_refused_before_it_is_queued(extra, says, queue, redis_url, tmp_path, capsys):
    """`vloc build --enqueue` queued anything: a missing folder or a bad name was found by the
    worker, minutes or hours later; --maps-dir was dropped without a word (the worker publishes
    into its own). They are refused here, exit 2, with nothing queued."""
    source = tmp_path / "missing" if "--source-missing" in extra else tmp_path
    extra = [e for e in extra if e != "--source-missing"]
    assert main(["build", str(source), *extra, "--enqueue", "--redis-url", redis_url]) == 2
    assert says in capsys.readouterr().err
    assert queue.client.keys("rq:job:*") == []


@pytest.mark.parametrize("command", [["jobs"], ["jobs", "abc"], ["worker"], ["build", ".", "--name", "x", "--enqueue"]])
def test_an_unreachable_redis_is_one_line_not_a_traceback(command, capsys):
    from tests.servers import free_port

    url = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    assert main([*command, "--redis-url", url]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: cannot reach the job queue's Redis at {url} (") and err.count("\n") == 1, err
    assert "is redis-server running there?" in err


@pytest.mark.parametrize(
    "name, value, says",
    [
        ("VLOC_PORT", "abc", "VLOC_PORT='abc': Input should be a valid integer"),
        ("VLOC_DEFAULT_BUDGET_MS", "0", "VLOC_DEFAULT_BUDGET_MS='0': Input should be greater than or equal to 1"),
        ("VLOC_MAX_UPLOAD_BYTES", "-1", "VLOC_MAX_UPLOAD_BYTES='-1': Input should be greater than or equal to 1"),
        ("VLOC_LOG_LEVEL", "loud", "VLOC_LOG_LEVEL='LOUD': Input should be 'DEBUG', 'INFO', 'WARNING' or 'ERROR'"),
    ],
)
def test_a_bad_environment_variable_is_one_line_naming_it(name, value, says, monkeypatch, capsys):
    """Every command read the settings before it could say anything: a pydantic traceback."""
    monkeypatch.setenv(name, value)
    assert main(["jobs"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {says}") and err.count("\n") == 1, err


def test_a_worker_unsubscribes_in_seconds_even_when_its_thread_took_the_reply_first(queue):
    """The warm-shutdown path of `vloc worker` (RQ's teardown: unsubscribe, stop the command
    thread). On a loaded machine the thread can read the unsubscribe reply and go back to a
    blocking read before the stop; the stop then waits for that read. The sleep here forces
    that order: RQ's own 60 s read made it take a minute (the CI flake in test_jobs_crash)."""
    from services.common.jobs import PUBSUB_POLL_S, build_worker

    worker = build_worker(queue)
    worker.subscribe()
    send_unsubscribe = worker.pubsub.unsubscribe

    def unsubscribe_then_stall(*args):
        send_unsubscribe(*args)
        time.sleep(0.5)  # the thread takes the reply and blocks on its next read

    worker.pubsub.unsubscribe = unsubscribe_then_stall
    started = time.monotonic()
    worker.unsubscribe()
    assert time.monotonic() - started < 0.5 + PUBSUB_POLL_S + 1.0
    assert not worker.pubsub_thread.is_alive()


def test_a_worker_fails_a_legacy_spec_with_the_reason_and_goes_on(queue, tmp_path, monkeypatch):
    import index_builder.build_job as build_job
    from services.common.jobs import build_worker

    legacy = queue.enqueue(LEGACY_SPEC)
    future = queue.enqueue({**BuildJob(source="/d", name="m", options=BuildOptions()).to_spec(), "schema_version": 9})
    monkeypatch.setattr(build_job, "WORKER_MAPS_DIR", tmp_path)
    # the RQ worker `vloc worker` runs, in burst mode: every queued job, then return
    build_worker(queue).work(burst=True)
    jobs = {job_id: queue.get(job_id) for job_id in (legacy, future)}
    assert all(j["status"] == "failed" and j["retries_left"] == 0 for j in jobs.values()), (
        "a failed build is not retried"
    )
    assert "queued by an older vloc" in jobs[legacy]["error"]
    assert "schema_version 9" in jobs[future]["error"]
    assert not any(tmp_path.iterdir()), "nothing was built"


def test_a_users_error_is_one_line_in_the_workers_log(queue, redis_url, tmp_path):
    """A dataset removed between `vloc build --enqueue` and the job: a real `vloc worker`
    logs why, once, and not RQ's traceback of vloc's own frames, which buried that line."""
    removed = tmp_path / "photos"
    job_id = queue.enqueue(BuildJob(source=str(removed), name="m", options=BuildOptions()).to_spec())
    log = tmp_path / "worker.log"
    with open(log, "wb") as out:
        worker = subprocess.Popen(
            [sys.executable, "-m", "index_builder.cli", "worker", "--maps-dir", str(tmp_path / "maps")],
            env={**os.environ, "VLOC_REDIS_URL": redis_url},
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 120
        while queue.get(job_id)["status"] != "failed":
            assert time.monotonic() < deadline and worker.poll() is None, log.read_text()
            time.sleep(0.3)
    finally:
        worker.terminate()
        worker.wait(timeout=60)
    logged = log.read_text()
    assert logged.count(f"job {job_id} failed: ") == 1 and str(removed) in logged, logged
    assert "Traceback" not in logged, logged


@pytest.mark.parametrize(
    "flags, says",
    [
        (["--dnc", "--dnc-config", "min_imgs=3"], "--dnc-config: no option 'min_imgs'; the options are cell_size_m,"),
        (["--dnc", "--dnc-config", "min_images=abc"], '--dnc-config: min_images takes int, not "abc"'),
        (["--dnc", "--dnc-config", "epochs=true"], "--dnc-config: epochs takes int, not true"),
        (["--dnc-config", "min_images=3"], "--dnc-config is read only with --dnc, which this build was not given"),
        (["--rerank", "sift", "--rerank-config", "max_keypoint=9"], "--rerank-config: no option 'max_keypoint';"),
        (["--rerank", "sift", "--rerank-config", "ratio_test=high"], "--rerank-config: ratio_test takes float or null"),
        (["--rerank-config", "max_keypoints=10"], "--rerank-config is read only with --rerank"),
    ],
)
def test_build_options_of_the_wrong_name_type_or_part_are_refused_by_name(flags, says):
    """Each was a TypeError traceback, or silently dropped (a config without its part)."""
    args = build_parser().parse_args(["build", "/data/town", "--name", "town", *flags])
    with pytest.raises(ValueError) as refused:
        build_options(args)
    assert str(refused.value).startswith(says), refused.value


@pytest.mark.parametrize("value", ["-3", "0"])
def test_a_pca_dimension_under_one_is_refused_before_the_build(value, tmp_path, capsys):
    """-3 built a map of 108 dimensions (a slice of the 111 kept), 0 none at all, both exit 0."""
    maps = tmp_path / "maps"
    assert main(["build", str(tmp_path), "--name", "x", "--maps-dir", str(maps), "--pca-dim", value]) == 2
    assert capsys.readouterr().err.startswith(f"error: --pca-dim {value}: the number of dimensions PCA keeps")
    assert not maps.exists()


def test_build_options_of_the_right_types_pass():
    args = build_parser().parse_args(
        [
            "build",
            "/data/town",
            "--name",
            "town",
            "--dnc",
            "--dnc-config",
            "cell_size_m=25",
            "max_train_images_per_cell=null",
        ]
        + ["--rerank", "sift", "--rerank-config", "ratio_test=null", "max_keypoints=512"]
    )
    options = build_options(args)
    assert options.dnc.cell_size_m == 25 and options.dnc.max_train_images_per_cell is None
    assert options.rerank.ratio_test is None and options.rerank.max_keypoints == 512


@pytest.mark.parametrize(
    "flags, says",
    [
        (["--name", "bad/name"], "error: map name 'bad/name' must be 1-64 characters"),
        (["--index", "Bogus99"], "error: invalid FAISS index factory string 'Bogus99'"),
        (["--scene", "/nonexistent.obj"], "error: --scene /nonexistent.obj: no such file or folder"),
        (["--colmap-model", "/nonexistent"], "error: --colmap-model /nonexistent: no such file or folder"),
        (["--scene-geo", "45,7,200"], "error: --scene-geo places a scene model on the globe: it needs --scene"),
        # the corridor's frames are 10 m apart: two to a 20 m cell
        (
            ["--dnc"],
            "error: no cell of 20 m has 10 images (the fullest has 2): lower min_images (vloc build --dnc-config "
            "min_images=2 heldout_fraction=0.5)",
        ),
        (
            ["--dnc", "--dnc-config", "min_images=2", "heldout_fraction=0.1"],
            "error: heldout_fraction=0.1 holds out no image (the largest cell has 2 images), so the confidence "
            "cannot be calibrated: raise heldout_fraction to at least 0.5",
        ),
    ],
)
def test_a_build_refuses_what_it_can_check_before_extracting(flags, says, shared_data, tmp_path, capsys, monkeypatch):
    """Each was found only after the descriptors of every image (minutes on a real map), or
    never (--scene-geo without a scene was dropped)."""
    import index_builder.build

    def extraction(*args, **kwargs):
        raise AssertionError("the build went on to extract descriptors")

    monkeypatch.setattr(index_builder.build, "DescriptorExtractor", extraction)
    maps = tmp_path / "maps"
    argv = ["build", str(shared_data / "corridor" / "database"), "--name", "c", "--maps-dir", str(maps), *flags]
    assert main(argv) == 2
    assert capsys.readouterr().err.splitlines()[-1].startswith(says)  # after the log lines, if any


@pytest.mark.parametrize(
    "argv",
    [
        ["eval", "q", "--map", "m", "--threshold", "-5"],  # reported "within -5 m for 0.0 %"
        ["eval", "q", "--map", "m", "--threshold", "nan"],
        ["localize", "p.jpg", "--timeout", "0"],  # said "[Errno 115] Operation now in progress"
    ],
)
def test_numbers_that_must_be_positive_are_refused_by_the_parser(argv, capsys):
    with pytest.raises(SystemExit) as refused:
        build_parser().parse_args(argv)
    assert refused.value.code == 2 and "it must be a number above 0" in capsys.readouterr().err


def test_map_announcements_survive_what_is_not_vloc_and_stay_in_their_database(queue, redis_url):
    """One malformed message on the channel ended the listener thread of every service for
    good; and the channel ignored the database, so db 0 and db 5 of one Redis heard each other."""
    from services.common.jobs import publish_map_version, redis_client, watch_map_versions

    heard = []
    base = redis_url.rsplit("/", 1)[0]
    watch_map_versions(f"{base}/5", lambda name, version: heard.append((name, version)))
    other, mine = redis_client(f"{base}/6"), redis_client(f"{base}/5")
    deadline = time.monotonic() + 10
    while mine.pubsub_numsub("vloc:maps:5")[0][1] == 0:  # the listener has subscribed
        assert time.monotonic() < deadline
        time.sleep(0.05)
    for junk in ("not json", "[1, 2]", '{"map": "town"}', '{"map": 1, "version": 2}'):
        mine.publish("vloc:maps:5", junk)
    publish_map_version(other, "elsewhere", "v1")  # another database's deployment
    publish_map_version(mine, "town", "v2")
    while not heard:
        assert time.monotonic() < deadline, "the listener died"
        time.sleep(0.05)
    assert heard == [("town", "v2")]


def test_a_job_id_rq_could_not_have_made_is_not_found(queue):
    from services.common.errors import NotFound

    for job_id in ("bad id", "x.y", "../../etc"):
        with pytest.raises(NotFound, match=f"no job '{re.escape(job_id)}'"):
            queue.get(job_id)


def test_an_embedded_gateway_given_redis_serves_the_build_queue(queue, redis_url, tmp_path):
    """`vloc serve --redis-url` without stage addresses dropped the URL: GET /jobs/{id} said the
    gateway had no build queue, and the cache stayed in memory."""
    from fastapi.testclient import TestClient

    from services.common.cache import RedisCache
    from services.common.config import Settings
    from services.embedded import build_embedded_app

    job_id = queue.enqueue(BuildJob.create(tmp_path, "town", BuildOptions()).to_spec())
    app = build_embedded_app(Settings(maps_dir=tmp_path, redis_url=redis_url))
    assert isinstance(app.state.cascade.stages.descriptor.cache, RedisCache)
    with TestClient(app) as client:
        r = client.get(f"/jobs/{job_id}")
        assert r.status_code == 200 and r.json()["status"] == "queued", r.text
        assert client.get("/jobs/bad id").status_code == 404


def test_a_key_sees_only_the_jobs_of_its_maps_and_no_server_paths(queue, redis_url, tmp_path):
    """A key limited to map `small` was refused /localize?map=leak but shown the job building
    `leak`, with the server's dataset path."""
    from fastapi.testclient import TestClient

    from services.common.config import Settings
    from services.common.keys import KeyStore
    from services.embedded import build_embedded_app

    store = KeyStore(tmp_path / "keys.json")
    _, small = store.create("app", ["small"], rate=50, burst=50)
    _, every = store.create("ops", ["*"], rate=50, burst=50)
    dataset = tmp_path / "datasets" / "leak_photos"
    leak = queue.enqueue(BuildJob.create(dataset, "leak", BuildOptions()).to_spec())
    own = queue.enqueue(BuildJob.create(dataset, "small", BuildOptions()).to_spec())
    settings = Settings(maps_dir=tmp_path, redis_url=redis_url, auth="required", keys_file=tmp_path / "keys.json")
    with TestClient(build_embedded_app(settings)) as client:
        refused = client.get(f"/jobs/{leak}", headers={"Authorization": f"Bearer {small}"})
        assert refused.status_code == 403 and refused.json()["error"]["code"] == "permission_denied", refused.text
        assert "leak_photos" not in refused.text
        for job_id, token in ((own, small), (leak, every)):
            r = client.get(f"/jobs/{job_id}", headers={"Authorization": f"Bearer {token}"})
            assert r.status_code == 200, r.text
            assert r.json()["spec"]["source"] == "leak_photos" and str(tmp_path) not in r.text
        assert client.get(f"/jobs/{own}").status_code == 401


def test_jobs_while_redis_is_down_are_a_503_naming_the_queues_redis(tmp_path):
    """GET /jobs/{id} answered a plain-text 500 while the queue's Redis was down."""
    from fastapi.testclient import TestClient

    from services.common.config import Settings
    from services.embedded import build_embedded_app
    from tests.servers import free_port

    port = free_port()  # nothing listens there
    says = f"cannot reach the job queue's Redis at redis://127.0.0.1:{port}/0 ("
    queue = JobQueue.from_url(f"redis://:secret@127.0.0.1:{port}/0")
    for read in (lambda: queue.get("abc"), queue.recent):
        with pytest.raises(StageUnavailable, match=re.escape(says)) as refused:
            read()
        assert refused.value.http_status == 503 and "secret" not in refused.value.message
    with TestClient(build_embedded_app(Settings(maps_dir=tmp_path, redis_url=f"redis://127.0.0.1:{port}/0"))) as client:
        r = client.get("/jobs/abc")
    assert r.status_code == 503 and r.json()["error"]["code"] == "stage_unavailable", r.text
    assert r.json()["error"]["message"].startswith(says)


@pytest.mark.parametrize(
    "published, says",
    [
        (True, "job -: published town/v1 (3 images; 1 of 2"),
        (False, "job -: built town/v1 (not published: `vloc publish town v1`) (3 images; 1 of 2"),
    ],
)
def test_the_workers_line_says_whether_the_build_was_published(published, says, monkeypatch, caplog):
    """A --no-publish build's line said "published"."""
    import index_builder.build_job as build_job

    result = {"map": "town", "version": "v1", "images": 3, "published": published, "chunks": {"reused": 1, "total": 2}}
    monkeypatch.setattr(build_job, "run_build_job", lambda spec, maps_dir, on_progress: result)
    with caplog.at_level("INFO", logger="vloc.worker"):
        assert build_job.run_queued_build({"name": "town"}) == result
    assert any(r.getMessage().startswith(says) for r in caplog.records), [r.getMessage() for r in caplog.records]


def test_a_build_outlives_progress_updates_and_an_announcement_lost_to_a_redis_outage(monkeypatch, caplog):
    """A progress update the work horse could not save (Redis down) raised out of the build and
    failed it; so did the announcement of the published version."""
    import rq

    import index_builder.build_job as build_job
    from services.common import jobs

    def unreachable(*args):
        raise redis.ConnectionError("Error 111 connecting to 127.0.0.1:6379. Connection refused.")

    class Job:  # the horse's current job, its Redis gone
        id, meta, connection = "j1", {}, None
        save_meta = staticmethod(unreachable)

    result = {"map": "town", "version": "v1", "images": 3, "published": True, "chunks": {"reused": 0, "total": 2}}

    def build(spec, maps_dir, on_progress):
        on_progress({"chunks_done": 1, "chunks_total": 2, "chunks_reused": 0})
        return result

    monkeypatch.setattr(rq, "get_current_job", lambda: Job())
    monkeypatch.setattr(build_job, "_die_with_parent", lambda: None)  # not this test process
    monkeypatch.setattr(build_job, "run_build_job", build)
    monkeypatch.setattr(jobs, "publish_map_version", unreachable)
    with caplog.at_level("WARNING", logger="vloc.worker"):
        assert build_job.run_queued_build({"name": "town"}) == result
    said = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("job j1: progress not saved (Error 111") for m in said), said
    assert any(m.startswith("job j1: town/v1 not announced (Error 111") for m in said), said


@pytest.fixture
def mute_redis():
    """A real TCP server that accepts connections and never answers a byte: a Redis that hangs
    (stopped with SIGSTOP, a proxy whose backend is gone). Its URL."""
    import socket
    import threading

    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(0.2)
    accepted, stop = [], threading.Event()

    def accept():
        while not stop.is_set():
            try:
                accepted.append(listener.accept()[0])  # held open, never read nor written
            except TimeoutError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield f"redis://127.0.0.1:{listener.getsockname()[1]}/0"
    stop.set()
    thread.join(5)
    for conn in accepted:
        conn.close()
    listener.close()


def test_a_redis_that_accepts_but_never_answers_is_a_503_not_a_hung_request(mute_redis, tmp_path, capsys):
    """The gateway's Redis clients had only a connect timeout: GET /jobs/{id} against a Redis
    that took the connection and never replied waited forever."""
    from concurrent.futures import ThreadPoolExecutor

    from fastapi.testclient import TestClient

    from services.common.config import Settings
    from services.embedded import build_embedded_app

    app = build_embedded_app(Settings(maps_dir=tmp_path, redis_url=mute_redis, cache_ttl_s=0))
    with TestClient(app) as client, ThreadPoolExecutor(1) as pool:
        # a hang fails the test at 15 s (the bound), not at the test runner's own timeout
        r = pool.submit(client.get, "/jobs/abc").result(timeout=15)
    assert r.status_code == 503 and r.json()["error"]["code"] == "stage_unavailable", r.text
    assert r.json()["error"]["message"].startswith("cannot reach the job queue's Redis at redis://127.0.0.1:"), r.text
    assert "Timeout reading" in r.json()["error"]["message"], r.text

    with ThreadPoolExecutor(1) as pool:  # `vloc jobs` and `vloc build --enqueue` say so too
        status = pool.submit(main, ["jobs", "--redis-url", mute_redis]).result(timeout=15)
    assert status == 2 and "cannot reach the job queue's Redis" in capsys.readouterr().err
    with pytest.raises(StageUnavailable, match="Timeout"):
        JobQueue.for_requests(mute_redis).enqueue(BuildJob.create(tmp_path, "town", BuildOptions()).to_spec())


def test_the_workers_connection_waits_longer_than_its_blocking_dequeue(redis_url):
    """The request timeout is not the worker's: RQ blocks in BLPOP for dequeue_timeout seconds
    and a read timeout shorter than that would cut every idle wait (RQ gives its connection
    dequeue_timeout + 10 s)."""
    from services.common.jobs import REQUEST_TIMEOUT_S, build_worker

    worker = build_worker(JobQueue.from_url(redis_url))
    timeout = worker.connection.connection_pool.connection_kwargs["socket_timeout"]
    assert timeout > worker.dequeue_timeout > REQUEST_TIMEOUT_S, (timeout, worker.dequeue_timeout)
