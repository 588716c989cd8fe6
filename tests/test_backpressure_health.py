"""Back-pressure and honest health on real servers: in-flight limits (429 / RESOURCE_EXHAUSTED at
once), deadlines refused before any work, readiness that waits for a warm map and follows the
maps on disk, Redis going away, message size limits."""

from __future__ import annotations

import re
import shutil
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from services.common.grpc_service import check_health
from services.contracts.wire import image_to_proto, vector_to_proto
from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import localization_pb2_grpc, stages_pb2, stages_pb2_grpc
from tests.servers import free_port
from tests.test_distributed_topology import Process, http_ready, localize, queries, start_redis

pytestmark = pytest.mark.slow


def metric(url: str, name: str, **labels) -> float:
    """The value of one Prometheus sample (0 when absent)."""
    text = httpx.get(url, timeout=10).text
    want = [f'{k}="{v}"' for k, v in labels.items()]
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name) and (line[len(name)] in " {") and all(w in line for w in want):
            total += float(line.rsplit(" ", 1)[1])
    return total


def poll(check, timeout_s: float = 30, every_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(every_s)
    raise TimeoutError(f"not true after {timeout_s} s")


# ------------------------------------------------------------------ embedded gateway


def test_embedded_gateway_warms_up_then_sheds_load_with_429(corridor_map, maps_dir, shared_data, tmp_path):
    # a maps directory of its own with the corridor map alone: the session's holds whatever maps
    # the tests before this one built (after test_gateway_e2e, landmarks too), and the warm-up
    # reports the maps it serves
    private = tmp_path / "maps"
    private.mkdir()
    shutil.copytree(maps_dir / "corridor", private / "corridor")
    rest, public = free_port(), free_port()
    env = {
        "VLOC_MAPS_DIR": str(private),
        "VLOC_MAX_IN_FLIGHT": "2",
        "VLOC_CACHE_TTL_S": "0",  # every request does the work
        "OMP_NUM_THREADS": "1",
    }
    server = Process(
        "embedded", ["serve", "--port", str(rest), "--grpc-port", str(public), "--map", "corridor"], env, tmp_path
    )
    url = f"http://127.0.0.1:{rest}"
    seen, grpc_seen = [], []
    server.start()
    try:
        # readiness polled from time zero: refused (not listening yet), then 503 (warming), then 200
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            try:
                r = httpx.get(f"{url}/readyz", timeout=2)
                seen.append(r.status_code)
                grpc_seen.append(check_health(f"127.0.0.1:{public}", timeout_s=1))
                if r.status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert server.proc.poll() is None, server.log.read_text()[-3000:]
            time.sleep(0.05)
        assert seen and seen[-1] == 200, seen
        assert 503 in seen, f"readyz must be 503 while the warm-up runs: {seen}"
        assert "NOT_SERVING" in grpc_seen and grpc_seen[-1] == "SERVING", grpc_seen
        assert r.json()["maps"] == ["corridor"]

        images = queries(shared_data, "corridor")
        first = localize(url, images[0], top_k=3)
        assert first.status_code == 200, first.text

        n = 8
        barrier = threading.Barrier(n)

        def post(i: int):
            with open(images[10 + i], "rb") as handle:
                data = handle.read()
            barrier.wait()
            t = time.perf_counter()
            resp = httpx.post(f"{url}/localize", files={"image": ("q.jpg", data)}, timeout=120)
            return resp, time.perf_counter() - t

        with ThreadPoolExecutor(n) as pool:
            results = list(pool.map(post, range(n)))
        ok = [(r, s) for r, s in results if r.status_code == 200]
        shed = [(r, s) for r, s in results if r.status_code == 429]
        assert len(ok) + len(shed) == n, [r.text for r, _ in results]
        assert len(ok) >= 2 and len(shed) >= 3, (len(ok), len(shed))
        for r, _ in shed:
            assert r.json()["error"]["code"] == "overloaded" and r.headers["retry-after"] == "1"
        # refused at once, not after queueing: every refusal is back before the admitted work is
        # done (an ordering, not a timing threshold: two shared cores make durations noisy)
        slowest_shed, slowest_ok = max(s for _, s in shed), max(s for _, s in ok)
        assert slowest_shed < slowest_ok, (slowest_shed, slowest_ok)
        assert all(r.json()["status"] in ("ok", "low_confidence") for r, _ in ok)
        assert metric(f"{url}/metrics", "vloc_rejected_total", where="rest", reason="overloaded") == len(shed)

        # the public gRPC API shares the limit and the answer
        with grpc.insecure_channel(f"127.0.0.1:{public}") as channel:
            stub = localization_pb2_grpc.LocalizationStub(channel)
            barrier = threading.Barrier(n)

            def call(i: int):
                request = pb.LocalizeRequest(image=images[30 + i].read_bytes(), options=pb.LocalizeOptions(top_k=3))
                barrier.wait()
                try:
                    stub.Localize(request, timeout=120)
                    return "OK", ()
                except grpc.RpcError as err:
                    return err.code().name, dict(err.trailing_metadata() or ())

            with ThreadPoolExecutor(n) as pool:
                codes = list(pool.map(call, range(n)))
        exhausted = [t for c, t in codes if c == "RESOURCE_EXHAUSTED"]
        assert exhausted and all(t["retry-after"] == "1" and t["vloc-error-code"] == "overloaded" for t in exhausted)
        assert {c for c, _ in codes} <= {"OK", "RESOURCE_EXHAUSTED"}, codes

        after = localize(url, images[60], top_k=3)  # and then it answers normally
        assert after.status_code == 200 and after.json()["status"] == "ok", after.text
    finally:
        server.stop()


# ------------------------------------------------------------------ distributed


@pytest.fixture(scope="module")
def stages_topology(corridor_map, maps_dir, tmp_path_factory):
    """Redis of its own, a descriptor service admitting 1 call (+1 queued), an index service and
    a distributed gateway, on a private copy of the corridor map alone (tests remove it)."""
    work = tmp_path_factory.mktemp("backpressure")
    private = work / "maps"
    private.mkdir()
    shutil.copytree(maps_dir / "corridor", private / "corridor")
    redis_url, redis_pid = start_redis_own(work)
    env = {
        "VLOC_MAPS_DIR": str(private),
        "VLOC_REDIS_URL": redis_url,
        "OMP_NUM_THREADS": "1",
        "VLOC_STAGE_COOLDOWN_S": "30",  # an opened breaker would show: answers stay degraded
        "VLOC_MAP_CHECK_S": "0.3",
    }
    ports = {"descriptor": free_port(), "index": free_port()}
    metrics_ports = {role: free_port() for role in ports}
    stage_env = {"descriptor": {"VLOC_MAX_IN_FLIGHT": "1", "VLOC_MAX_QUEUED": "1"}, "index": {}}
    stages = {
        role: Process(
            role,
            ["serve", role, "--port", str(port), "--metrics-port", str(metrics_ports[role])],
            {**env, **stage_env[role]},
            work,
        )
        for role, port in ports.items()
    }
    rest = free_port()
    gateway = Process(
        "gateway",
        [
            "serve",
            "--port",
            str(rest),
            "--descriptor",
            f"127.0.0.1:{ports['descriptor']}",
            "--index",
            f"127.0.0.1:{ports['index']}",
        ],
        env,
        work,
    )
    everything = [*stages.values(), gateway]
    try:
        for p in everything:
            p.start()
        for role, p in stages.items():
            p.wait_ready(lambda port=ports[role]: check_health(f"127.0.0.1:{port}") == "SERVING")
        gateway.wait_ready(http_ready(f"http://127.0.0.1:{rest}/readyz"))
        yield {
            "url": f"http://127.0.0.1:{rest}",
            "addr": {role: f"127.0.0.1:{port}" for role, port in ports.items()},
            "metrics": {role: f"http://127.0.0.1:{port}/metrics" for role, port in metrics_ports.items()},
            "maps": private,
            "gateway": gateway,
            "redis_pid": redis_pid,
        }
    finally:
        for p in everything:
            p.stop()
        if redis_pid.exists():
            subprocess.run(["kill", redis_pid.read_text().strip()], check=False)


def start_redis_own(work: Path):
    """Always a Redis of this module's own: a test kills it."""
    import os

    shared = os.environ.pop("VLOC_TEST_REDIS_URL", None)
    try:
        url, pidfile = start_redis(work)
    finally:
        if shared is not None:
            os.environ["VLOC_TEST_REDIS_URL"] = shared
    poll(lambda: pidfile.exists(), 10)
    return url, pidfile


def extract_request(h: int = 480, w: int = 640) -> stages_pb2.ExtractRequest:
    rgb = np.random.default_rng(h).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return stages_pb2.ExtractRequest(map=stages_pb2.MapRef(name="corridor"), image=image_to_proto(rgb))


def test_a_stage_over_its_limit_refuses_at_once_and_the_gateway_degrades(stages_topology, shared_data):
    topo = stages_topology
    images = iter(queries(shared_data, "corridor")[::3])
    with grpc.insecure_channel(topo["addr"]["descriptor"]) as channel:
        stub = stages_pb2_grpc.DescriptorStub(channel)
        request = extract_request()
        stub.Extract(request, timeout=60)
        n = 6
        barrier = threading.Barrier(n)

        def call(_):
            barrier.wait()
            t = time.perf_counter()
            try:
                stub.Extract(request, timeout=60)
                return "OK", time.perf_counter() - t, {}
            except grpc.RpcError as err:
                return err.code().name, time.perf_counter() - t, dict(err.trailing_metadata() or ())

        with ThreadPoolExecutor(n) as pool:
            results = list(pool.map(call, range(n)))
        codes = [c for c, _, _ in results]
        assert set(codes) <= {"OK", "RESOURCE_EXHAUSTED"} and codes.count("OK") >= 1, codes
        refused = [(s, t) for c, s, t in results if c == "RESOURCE_EXHAUSTED"]
        assert len(refused) >= 2, codes  # 1 running + 1 queued at most
        assert all(t["vloc-error-code"] == "overloaded" and t["retry-after"] == "1" for _, t in refused)
        assert max(s for s, _ in refused) < min(s for c, s, _ in results if c == "OK"), results
        assert check_health(topo["addr"]["descriptor"]) == "SERVING"  # probes answer under load

        # the gateway's requests meet the same refusal: degraded with the reason, breaker closed
        def through_gateway(image):
            barrier.wait()
            return localize(topo["url"], image)

        reason = None
        for _ in range(10):
            barrier = threading.Barrier(4)  # 3 direct calls and one request through the gateway, at once
            with ThreadPoolExecutor(4) as pool:
                direct = [pool.submit(call, i) for i in range(3)]
                answer = pool.submit(through_gateway, next(images)).result()
                [f.result() for f in direct]
            stage = next(s for s in answer.json()["stages"] if s["stage"] == "retrieve")
            if "overloaded" in stage["reason"]:
                reason = stage["reason"]
                assert answer.status_code == 503 and answer.json()["status"] == "failed"
                break
        assert reason and "descriptor stage unavailable" in reason, reason
    # cool-down is 30 s: an answer now proves the overload did not open the breaker
    after = localize(topo["url"], next(images))
    assert after.status_code == 200 and after.json()["status"] == "ok", after.text


def test_an_expired_deadline_is_refused_without_work(stages_topology):
    topo = stages_topology
    handled = lambda: metric(topo["metrics"]["descriptor"], "vloc_rpc_seconds_count", service="descriptor")  # noqa: E731
    refused = lambda: metric(  # noqa: E731
        topo["metrics"]["descriptor"], "vloc_rejected_total", where="descriptor", reason="deadline_exceeded"
    )
    # Each attempt: the queued call's deadline passes and it costs no work. Whether the server
    # counts the refusal depends on a handler thread taking the call within its 50 ms: under a
    # loaded CI machine gRPC can cancel it before any handler runs (no work either, nothing to
    # count). So every attempt must do no work, and one of three must be counted.
    counted = []
    for _ in range(3):
        before_handled, before_refused = handled(), refused()
        with grpc.insecure_channel(topo["addr"]["descriptor"]) as channel:
            stub = stages_pb2_grpc.DescriptorStub(channel)
            slow = stub.Extract.future(extract_request(3000, 4000), timeout=60)  # holds the only slot
            poll(lambda: metric(topo["metrics"]["descriptor"], "vloc_in_flight", where="descriptor") >= 1, 20, 0.005)
            with pytest.raises(grpc.RpcError) as err:
                stub.Extract(extract_request(), timeout=0.05)  # queued behind it until its deadline passes
            assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            slow.result()
        try:
            counted.append(poll(lambda before=before_refused: refused() == before + 1, 5))
        except TimeoutError:
            counted.append(False)
        assert handled() == before_handled + 1, "only the slow call ran the extractor"
        assert refused() <= before_refused + 1
        if counted[-1]:
            break
    assert any(counted), counted


def test_oversized_messages_are_refused_and_the_server_goes_on(stages_topology, shared_data):
    topo = stages_topology
    big = vector_to_proto(np.ones(2_000_000, np.float32))  # 8 MB: over the index's 4 MiB limit
    with grpc.insecure_channel(topo["addr"]["index"]) as channel:
        stub = stages_pb2_grpc.IndexStub(channel)
        with pytest.raises(grpc.RpcError) as err:
            request = stages_pb2.SearchRequest(map=stages_pb2.MapRef(name="corridor"), descriptor=big, k=1)
            stub.Search(request, timeout=30)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert check_health(topo["addr"]["index"]) == "SERVING"
    assert localize(topo["url"], queries(shared_data, "corridor")[5]).json()["status"] == "ok"


def test_redis_going_away_leaves_answers_and_counts_failures(stages_topology, shared_data):
    topo = stages_topology
    url, images = topo["url"], queries(shared_data, "corridor")[1::4]
    assert localize(url, images[0]).json()["status"] == "ok"
    failures_before = metric(f"{url}/metrics", "vloc_cache_failures_total")
    subprocess.run(["kill", topo["redis_pid"].read_text().strip()], check=True)
    poll(lambda: not topo["redis_pid"].exists(), 10)
    for image in images[1:6]:
        t = time.perf_counter()
        r = localize(url, image)
        assert r.status_code == 200 and r.json()["status"] == "ok", r.text
        assert time.perf_counter() - t < 5
    assert metric(f"{url}/metrics", "vloc_cache_failures_total") > failures_before
    log = topo["gateway"].log.read_text()
    assert len(re.findall("cache unavailable", log)) == 1, "logged once per outage, not per request"


def test_a_stage_whose_map_goes_away_is_not_serving_until_it_is_back(stages_topology):
    topo = stages_topology
    corridor = topo["maps"] / "corridor"
    version = (corridor / "CURRENT").read_text().strip()
    index, url = topo["addr"]["index"], topo["url"]
    per_map = "vloc.v1.Index/corridor"
    assert check_health(index) == "SERVING" and check_health(index, service=per_map) == "SERVING"

    aside = topo["maps"].parent / f"aside-{version}"
    (corridor / version).rename(aside)  # the published version deleted
    try:
        poll(lambda: check_health(index) == "NOT_SERVING", 20)
        assert check_health(index, service=per_map) == "NOT_SERVING"
        # each stage re-checks its maps on its own clock (VLOC_MAP_CHECK_S)
        poll(lambda: check_health(topo["addr"]["descriptor"]) == "NOT_SERVING", 20)
        r = poll(lambda: (lambda r: r if r.status_code == 503 else None)(httpx.get(f"{url}/readyz")), 20)
        assert "missing" in r.json()["unavailable"]["corridor"]
    finally:
        aside.rename(corridor / version)
    poll(lambda: check_health(index) == "SERVING", 30)
    poll(lambda: httpx.get(f"{url}/readyz").status_code == 200, 30)

    # corrupt: a file of the version truncated
    victim = next(p for p in sorted((corridor / version).iterdir()) if p.suffix == ".npy")
    original = victim.read_bytes()
    victim.write_bytes(original[: len(original) // 2])
    try:
        poll(lambda: check_health(index) == "NOT_SERVING", 20)
        poll(lambda: "corrupt" in topo["gateway"].log.read_text(), 20)  # the gateway checks on its own clock
    finally:
        victim.write_bytes(original)
    poll(lambda: check_health(index) == "SERVING", 30)
    poll(lambda: httpx.get(f"{url}/readyz").status_code == 200, 30)


def test_a_second_grpc_server_on_a_taken_port_fails_to_start():
    """grpcio binds with SO_REUSEPORT unless told not to: a second gateway on the same
    --grpc-port started and took half the clients. It must fail, as a taken REST port does."""
    from services.common.grpc_service import GrpcServer

    first = GrpcServer(0, ["vloc.v1.Test"], host="127.0.0.1").start()
    try:
        with pytest.raises(OSError, match=rf"gRPC cannot listen on 127.0.0.1:{first.port}: the port is in use"):
            GrpcServer(first.port, ["vloc.v1.Test"], host="127.0.0.1")
    finally:
        first.stop(0)
