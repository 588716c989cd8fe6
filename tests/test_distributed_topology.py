"""The distributed deployment as processes on loopback: Redis, the descriptor and index
services, a worker and the gateway (REST + public gRPC), on a private copy of the test maps.
One topology for the whole module; tests that disturb it (killing a stage, publishing maps)
restore what they change."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest
from fastapi.testclient import TestClient

from services.common.config import Settings
from services.common.grpc_service import check_health
from services.embedded import build_embedded_app
from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import localization_pb2_grpc
from tests.servers import free_port

pytestmark = pytest.mark.slow


def start_redis(workdir: Path):
    """A Redis of our own on a spare port (scripts/test.sh starts one and exports its URL)."""
    if os.environ.get("VLOC_TEST_REDIS_URL"):
        return os.environ["VLOC_TEST_REDIS_URL"], None
    if not shutil.which("redis-server"):
        pytest.fail("redis-server not found: apt-get install -y redis-server (scripts/setup.sh installs it)")
    port, pidfile = free_port(), workdir / "redis.pid"
    subprocess.run(
        [
            "redis-server",
            "--daemonize",
            "yes",
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--pidfile",
            str(pidfile),
        ],
        check=True,
    )
    return f"redis://127.0.0.1:{port}/0", pidfile


class Process:
    """``python -m index_builder.cli ARGS`` in the background, logging to a file."""

    def __init__(self, name: str, args: list[str], env: dict, logdir: Path):
        self.name, self.args, self.env, self.log = name, args, env, logdir / f"{name}.log"
        self.proc = None

    def start(self) -> Process:
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "index_builder.cli", *self.args],
                env={**os.environ, **self.env},
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        return self

    def wait_ready(self, check, timeout_s: float = 180) -> None:
        deadline = time.monotonic() + timeout_s
        while not check():
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.name} not ready after {timeout_s} s:\n{self.log.read_text()[-3000:]}")
            time.sleep(0.3)

    def stop(self, sig_kill: bool = False) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill() if sig_kill else self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def http_ready(url: str):
    def check():
        try:
            return httpx.get(url, timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    return check


@pytest.fixture(scope="module")
def topology(corridor_map, landmarks_map, maps_dir, tmp_path_factory):
    work = tmp_path_factory.mktemp("distributed")
    private_maps = work / "maps"
    shutil.copytree(maps_dir, private_maps)  # this module publishes versions: keep other modules' maps intact
    redis_url, redis_pid = start_redis(work)
    env = {
        "VLOC_MAPS_DIR": str(private_maps),
        "VLOC_REDIS_URL": redis_url,
        "OMP_NUM_THREADS": "1",
        "VLOC_STAGE_COOLDOWN_S": "1",
    }
    ports = {"descriptor": free_port(), "index": free_port()}
    stages = {
        role: Process(role, ["serve", role, "--port", str(port), "--metrics-port", str(free_port())], env, work)
        for role, port in ports.items()
    }
    rest, public = free_port(), free_port()
    gateway = Process(
        "gateway",
        [
            "serve",
            "--port",
            str(rest),
            "--grpc-port",
            str(public),
            "--descriptor",
            f"127.0.0.1:{ports['descriptor']}",
            "--index",
            f"127.0.0.1:{ports['index']}",
        ],
        env,
        work,
    )
    worker = Process("worker", ["worker"], env, work)
    everything = [*stages.values(), gateway, worker]
    try:
        for p in everything:
            p.start()
        for role, p in stages.items():
            p.wait_ready(lambda port=ports[role]: check_health(f"127.0.0.1:{port}") == "SERVING")
        gateway.wait_ready(http_ready(f"http://127.0.0.1:{rest}/readyz"))
        yield {
            "url": f"http://127.0.0.1:{rest}",
            "grpc": f"127.0.0.1:{public}",
            "stages": stages,
            "ports": ports,
            "maps": private_maps,
            "redis_url": redis_url,
            "env": env,
            "work": work,
        }
    finally:
        for p in everything:
            p.stop()
        if redis_pid:
            subprocess.run(["kill", redis_pid.read_text().strip()], check=False)


def localize(url: str, image: Path, **params):
    with open(image, "rb") as handle:
        return httpx.post(f"{url}/localize", params=params, files={"image": (image.name, handle)}, timeout=60)


def queries(shared_data, dataset: str) -> list[Path]:
    return sorted((shared_data / dataset / "queries").glob("*.jpg"))


def assert_same_answer(a: dict, b: dict) -> None:
    """Two answers to the same request agree, up to float noise: the descriptor is computed
    in another process (other thread counts sum in another order)."""
    assert (a["status"], a["map"]) == (b["status"], b["map"])
    assert {k: v for k, v in a["location"].items() if k != "confidence"} == {
        k: v for k, v in b["location"].items() if k != "confidence"
    }
    assert a["location"]["confidence"] == pytest.approx(b["location"]["confidence"], abs=1e-4)
    assert [c["image_id"] for c in a["candidates"]] == [c["image_id"] for c in b["candidates"]]
    assert [c["score"] for c in a["candidates"]] == pytest.approx([c["score"] for c in b["candidates"]], abs=1e-5)
    assert [(s["stage"], s["status"], s["reason"]) for s in a["stages"]] == [
        (s["stage"], s["status"], s["reason"]) for s in b["stages"]
    ]
    assert [s["confidence"] for s in a["stages"]] == pytest.approx([s["confidence"] for s in b["stages"]], abs=1e-4)


def test_answers_match_the_embedded_deployment(topology, shared_data):
    embedded = TestClient(build_embedded_app(Settings(maps_dir=topology["maps"], cache_ttl_s=0)))
    images = queries(shared_data, "landmarks") + queries(shared_data, "corridor")[::37]
    for image in images:
        params = {"map": "landmarks" if "landmarks" in str(image) else "corridor", "top_k": 5}
        distributed = localize(topology["url"], image, **params)
        with open(image, "rb") as handle:
            local = embedded.post("/localize", params=params, files={"image": (image.name, handle)})
        assert distributed.status_code == local.status_code == 200, distributed.text
        assert_same_answer(distributed.json(), local.json())


def test_public_grpc_api_mirrors_rest_and_streams_sequences(topology, shared_data):
    image = queries(shared_data, "corridor")[50]
    rest = localize(topology["url"], image, map="corridor", top_k=3).json()
    with grpc.insecure_channel(topology["grpc"]) as channel:
        stub = localization_pb2_grpc.LocalizationStub(channel)
        reply = stub.Localize(
            pb.LocalizeRequest(image=image.read_bytes(), options=pb.LocalizeOptions(map="corridor", top_k=3)),
            timeout=60,
        )
        assert reply.status == rest["status"] and reply.location.stage == rest["location"]["stage"]
        assert [c.image_id for c in reply.candidates] == [c["image_id"] for c in rest["candidates"]]
        assert abs(reply.location.lat - rest["location"]["lat"]) < 1e-9
        frames = [
            pb.Frame(image=q.read_bytes(), index=i, options=pb.LocalizeOptions(map="corridor"))
            for i, q in enumerate(queries(shared_data, "corridor")[60:63])
        ]
        updates = list(stub.LocalizeSequence(iter(frames), timeout=120))
        assert [u.index for u in updates] == [0, 1, 2] and all(u.frame.status == "ok" for u in updates)
        assert not updates[0].HasField("fused")  # one frame is not a sequence
        fused = [u for u in updates if u.HasField("fused")]
        assert all(u.fused.stage == "sequence" and u.agreeing_frames >= 2 for u in fused)
        with pytest.raises(grpc.RpcError) as err:
            stub.Localize(
                pb.LocalizeRequest(image=b"not an image", options=pb.LocalizeOptions(map="corridor")), timeout=30
            )
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_a_killed_stage_degrades_answers_and_they_recover(topology, shared_data):
    url, descriptor = topology["url"], topology["stages"]["descriptor"]
    images = iter(queries(shared_data, "corridor"))  # a new photo each time: no cached answer hides the outage
    assert localize(url, next(images), map="corridor").json()["status"] == "ok"
    descriptor.stop(sig_kill=True)
    try:
        for _ in range(3):
            start = time.perf_counter()
            r = localize(url, next(images), map="corridor")
            assert r.status_code == 503, r.text  # an honest failed answer, never a 500
            body = r.json()
            retrieve = next(s for s in body["stages"] if s["stage"] == "retrieve")
            assert body["status"] == "failed" and retrieve["status"] == "failed"
            assert "descriptor stage unavailable" in retrieve["reason"]
            assert time.perf_counter() - start < 2, "a down stage must fail fast, not eat the budget"
        # the public gRPC API says the same: UNAVAILABLE, not an OK carrying status "failed"
        with grpc.insecure_channel(topology["grpc"]) as channel, pytest.raises(grpc.RpcError) as err:
            localization_pb2_grpc.LocalizationStub(channel).Localize(
                pb.LocalizeRequest(image=next(images).read_bytes(), options=pb.LocalizeOptions(map="corridor")),
                timeout=30,
            )
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE, err.value
        assert "descriptor stage unavailable" in err.value.details() and "retry later" in err.value.details()
        # and the gateway stops saying it is ready (it said ready throughout the outage)
        deadline = time.monotonic() + 30
        while (ready := httpx.get(f"{url}/readyz", timeout=10)).status_code == 200:
            assert time.monotonic() < deadline, "/readyz stayed ready with the descriptor service down"
            time.sleep(0.5)
        assert ready.status_code == 503 and "the descriptor service at" in ready.json()["reason"], ready.text
    finally:
        descriptor.start()
    deadline, body = time.monotonic() + 120, None
    while time.monotonic() < deadline:
        body = localize(url, next(images), map="corridor").json()
        if body["status"] == "ok":
            break
        time.sleep(0.5)
    assert body["status"] == "ok", body
    deadline = time.monotonic() + 60
    while httpx.get(f"{url}/readyz", timeout=10).status_code != 200:
        assert time.monotonic() < deadline, "/readyz did not come back with the descriptor service"
        time.sleep(0.5)
    descriptor.wait_ready(lambda: check_health(f"127.0.0.1:{topology['ports']['descriptor']}") == "SERVING")


def enqueue_build(topology, source: Path, name: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "index_builder.cli", "build", str(source), "--name", name, "--enqueue"],
        env={**os.environ, **topology["env"]},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.split("queued build job ")[1].split(":")[0]


def wait_for_job(topology, job_id: str, timeout_s: float = 300) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = httpx.get(f"{topology['url']}/jobs/{job_id}", timeout=10).json()
        if job["status"] in ("done", "failed"):
            return job
        time.sleep(0.5)
    raise TimeoutError(f"job {job_id} still {job['status']}")


@pytest.fixture(scope="module")
def corridor_subset(shared_data, tmp_path_factory) -> Path:
    """Every fifth corridor database image: a small, quick, different map."""
    folder = tmp_path_factory.mktemp("corridor_subset")
    for image in sorted((shared_data / "corridor" / "database").glob("*.jpg"))[::5]:
        shutil.copy(image, folder / image.name)
    return folder


def test_an_enqueued_build_runs_on_the_worker_and_is_served(topology, shared_data, corridor_subset):
    job_id = enqueue_build(topology, corridor_subset, "corridor-mini")
    job = wait_for_job(topology, job_id)
    assert job["status"] == "done", job.get("error")
    assert job["result"]["map"] == "corridor-mini" and job["result"]["images"] == 23
    cli = subprocess.run(
        [sys.executable, "-m", "index_builder.cli", "jobs", job_id],
        env={**os.environ, **topology["env"]},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert cli.returncode == 0 and '"status": "done"' in cli.stdout
    r = localize(topology["url"], queries(shared_data, "corridor")[50], map="corridor-mini")
    assert r.status_code == 200 and r.json()["map"]["version"] == job["result"]["version"]
    missing = httpx.get(f"{topology['url']}/jobs/nosuchjob").json()
    assert missing["error"]["code"] == "job_not_found"


def test_publishing_a_version_switches_answers_without_failed_requests(topology, shared_data, corridor_subset):
    url, images = topology["url"], queries(shared_data, "corridor")
    before = localize(url, images[30], map="corridor").json()["map"]["version"]
    answers, stop = [], threading.Event()

    def keep_asking():
        for i in range(10_000):
            if stop.is_set():
                return
            r = localize(url, images[i % len(images)], map="corridor")  # new photos: the stages do the work
            answers.append((r.status_code, r.json()["status"], r.json()["map"]["version"]))

    loop = threading.Thread(target=keep_asking)
    loop.start()
    try:
        job = wait_for_job(topology, enqueue_build(topology, corridor_subset, "corridor"))
        assert job["status"] == "done", job.get("error")
        new = job["result"]["version"]
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (answers and answers[-1][2] == new):
            time.sleep(0.2)
    finally:
        stop.set()
        loop.join(timeout=60)
    versions = [v for _, _, v in answers]
    # a weak match on the small new map may be low_confidence; none may fail or degrade
    unanswered = [a for a in answers if a[0] != 200 or a[1] not in ("ok", "low_confidence")]
    assert len(answers) > 10 and not unanswered, unanswered
    assert versions[0] == before and versions[-1] == new, "the answers switched to the new version"
    assert versions == sorted(versions, key=lambda v: v == new), "never back to the old version once switched"
    after = localize(url, queries(shared_data, "corridor")[31], map="corridor").json()
    assert {c["image_id"] for c in after["candidates"]} <= set(range(23)), "answers come from the 23-image map"
