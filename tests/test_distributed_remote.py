"""Remote stage clients against real gRPC servers in this process: same answers as the
in-process stage, typed errors, deadlines, retries and the circuit breaker."""

from __future__ import annotations

import json
import queue
import threading
import time

import grpc
import numpy as np
import pytest
from prometheus_client import REGISTRY

from index_builder.demo import QUERY_POSES_FILE
from services.common.cache import MemoryCache
from services.common.config import Settings
from services.common.datasets import read_vpr_folder
from services.common.errors import InvalidOption, StageUnavailable
from services.common.geometry import Pose
from services.common.grpc_service import GrpcServer, check_health
from services.common.images import read_image_file
from services.common.registry import MapRegistry
from services.contracts.stages import MapRef
from services.gateway.remote import CircuitBreaker, RemoteDescriptor, RemoteIndex, RemotePose, StageClient
from services.index.grpc_service import IndexServicer
from services.index.service import IndexService
from services.pose.grpc_service import PoseServicer
from services.pose.service import PoseService
from services.proto_gen.vloc.v1 import stages_pb2_grpc
from tests.servers import free_port


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_breaker_fails_fast_then_lets_one_probe_through():
    clock = FakeClock()
    breaker = CircuitBreaker(cooldown_s=2.0, clock=clock)
    assert breaker.admit() is None
    breaker.failed("UNAVAILABLE: connection refused")
    assert "failing fast for 2.0 s more after: UNAVAILABLE" in breaker.admit()
    clock.now += 2.5
    assert breaker.admit() is None  # the probe
    assert "probe call" in breaker.admit()  # everyone else waits for its verdict
    breaker.succeeded()
    assert breaker.admit() is None and not breaker.is_open


def test_memory_cache_expires_and_evicts():
    clock = FakeClock()
    cache = MemoryCache(ttl_s=10, max_entries=2, clock=clock)
    cache.set("a", b"1")
    cache.set("b", b"2")
    assert cache.get("a") == b"1"
    cache.set("c", b"3")  # evicts the least recently used: b
    assert cache.get("b") is None and cache.get("c") == b"3"
    clock.now += 11
    assert cache.get("a") is None


@pytest.fixture(scope="module")
def index_server(corridor_map, maps_dir):
    registry = MapRegistry(maps_dir)
    server = GrpcServer(free_port(), ["vloc.v1.Index"], host="127.0.0.1")
    stages_pb2_grpc.add_IndexServicer_to_server(IndexServicer(IndexService(registry)), server.server)
    server.start()
    server.set_serving()
    yield f"127.0.0.1:{server.port}", IndexService(registry), MapRef("corridor", corridor_map.manifest.version)
    server.stop(1)


def test_remote_index_answers_like_the_in_process_one(index_server, corridor_map):
    address, local, ref = index_server
    assert check_health(address) == "SERVING"
    remote = RemoteIndex(StageClient("index", address))
    query = np.load(corridor_map.path / "descriptors.npy")[7]  # database image 7 as the query
    hits, expected = remote.search(ref, query, 5, timeout_s=5), local.search(ref, query, 5)
    np.testing.assert_array_equal(hits.ids, expected.ids)
    np.testing.assert_allclose(hits.similarities, expected.similarities, rtol=1e-6)
    assert hits.ids[0] == 7 and hits.detail == expected.detail == {"scope": "exhaustive", "searched": 111}


def test_stage_verdicts_come_back_as_the_same_typed_error(index_server, corridor_map):
    address, _, ref = index_server
    client = StageClient("index", address)
    with pytest.raises(InvalidOption, match="no Divide&Classify heads"):
        RemoteIndex(client).classify(ref, np.ones(1280, np.float32) / 36, 3, timeout_s=5)
    assert not client.breaker.is_open  # a verdict on the request says nothing about the stage's health


def test_a_stage_without_the_gateways_map_is_a_deployment_fault_not_a_missing_map(index_server):
    """An index service reading another maps directory answered NOT_FOUND, and the client got
    404 map_not_found for a map GET /maps listed: now the stage is unavailable (503, degraded),
    saying why, and its breaker stays closed (its other maps are served)."""
    address, _, ref = index_server
    client = StageClient("index", address)
    with pytest.raises(StageUnavailable, match="does not have the map this gateway serves .* same maps directory"):
        RemoteIndex(client).search(
            MapRef("corridor", "v20990101-000000-000000"), np.ones(1280, np.float32) / 36, 3, timeout_s=5
        )
    assert not client.breaker.is_open


def test_a_down_stage_fails_fast_as_stage_unavailable():
    client = StageClient("descriptor", f"127.0.0.1:{free_port()}", cooldown_s=30)
    stage = RemoteDescriptor(client)
    rgb = np.zeros((8, 8, 3), np.uint8)
    start = time.perf_counter()
    with pytest.raises(StageUnavailable, match="UNAVAILABLE"):
        stage.extract(MapRef("m", "v"), rgb, timeout_s=5)
    assert time.perf_counter() - start < 2, "a few short retries, not the whole budget"
    start = time.perf_counter()
    with pytest.raises(StageUnavailable, match="failing fast"):
        stage.extract(MapRef("m", "v"), rgb, timeout_s=5)
    assert time.perf_counter() - start < 0.05


class SlowDescriptor(stages_pb2_grpc.DescriptorServicer):
    def Extract(self, request, context):
        time.sleep(1.0)
        context.abort(grpc.StatusCode.INTERNAL, "never reached in time")


def test_a_slow_stage_times_out_within_the_budget_without_opening_the_breaker():
    server = GrpcServer(free_port(), ["vloc.v1.Descriptor"], host="127.0.0.1")
    stages_pb2_grpc.add_DescriptorServicer_to_server(SlowDescriptor(), server.server)
    server.start()
    try:
        client = StageClient("descriptor", f"127.0.0.1:{server.port}")
        start = time.perf_counter()
        with pytest.raises(StageUnavailable, match="did not answer within 200 ms"):
            RemoteDescriptor(client).extract(MapRef("m", "v"), np.zeros((8, 8, 3), np.uint8), timeout_s=0.2)
        assert time.perf_counter() - start < 0.6
        assert not client.breaker.is_open
    finally:
        server.stop(0)


class RecordingPose:
    """The in-process pose stage, saying when a refinement starts and what it returned."""

    def __init__(self, stage: PoseService):
        self.stage, self.started, self.returned = stage, threading.Event(), queue.Queue()

    def refine(self, *args, **kwargs):
        self.started.set()
        out = self.stage.refine(*args, **kwargs)
        self.returned.put(out)
        return out


def test_a_refinement_whose_caller_went_away_stops_in_the_pose_service(town):
    """The gateway cancels its Refine call once the request's caller has gone, and the pose
    service, told by gRPC, stops MCLoc at its next step: it had refined to the end of its
    budget for nobody, holding its slot."""
    artifact, queries_dir = town
    registry = MapRegistry(artifact.dir.parent.parent)
    recording = RecordingPose(PoseService(registry))
    server = GrpcServer(free_port(), ["vloc.v1.Pose"], host="127.0.0.1")
    stages_pb2_grpc.add_PoseServicer_to_server(PoseServicer(recording, registry, Settings()), server.server)
    server.start()
    try:
        queries = read_vpr_folder(queries_dir)
        record = next(r for r in queries.records if r.note == "query0")
        truth = json.loads((queries_dir.parent / QUERY_POSES_FILE).read_text())[record.path]
        near = Pose(tuple(truth["qvec"]), tuple(truth["tvec"])).offset(np.random.default_rng(1), 1.0, 5.0)
        gone = threading.Event()
        # the caller goes once the stage has started refining (an MCLoc schedule takes seconds)
        leave = threading.Thread(target=lambda: recording.started.wait(60) and gone.set())
        leave.start()
        client = StageClient("pose", f"127.0.0.1:{server.port}")
        cancelled_calls = {"stage": "pose", "method": "Refine", "outcome": "cancelled"}
        before = REGISTRY.get_sample_value("vloc_stage_call_seconds_count", cancelled_calls) or 0.0
        with pytest.raises(StageUnavailable, match="call cancelled, the caller went away"):
            RemotePose(client).refine(
                MapRef(artifact.name, artifact.version),
                read_image_file(queries.root / record.path),
                0,  # a database image of the query's camera (its intrinsics)
                (*near.qvec, *near.tvec),
                None,
                budget_s=120.0,
                timeout_s=120.0,
                cancelled=gone,
            )
        leave.join()
        assert not client.breaker.is_open  # the caller left: nothing wrong with the stage
        assert REGISTRY.get_sample_value("vloc_stage_call_seconds_count", cancelled_calls) == before + 1
        out = recording.returned.get(timeout=60)  # the service's refinement ended, early
        assert out.status == "timeout" and out.detail["message"].startswith("the caller went away"), out.detail
        assert out.steps < 10, out.steps  # of the cpu schedule's 42
    finally:
        server.stop(0)
