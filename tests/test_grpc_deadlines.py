"""The public gRPC API against a real server: a call's deadline bounds its work and a call the
client abandoned (deadline passed, cancelled) stops and gives its admission slot back, and so
does a REST request whose client closed its connection; a photo
over the upload limit gets vloc's own error up to UPLOAD_HEADROOM times the limit, gRPC's
RESOURCE_EXHAUSTED beyond. The cascade's cancellation on its own: a cancelled request starts
no stage."""

from __future__ import annotations

import json
import threading
import time

import grpc
import httpx
import pytest

from services.common.errors import DeadlineExceeded
from services.common.grpc_service import MESSAGE_OVERHEAD_BYTES, UPLOAD_HEADROOM, upload_message_bytes
from services.common.images import read_image_file
from services.common.registry import MapRegistry
from services.contracts.options import LocalizeOptions
from services.contracts.stages import StageStatus
from services.embedded import in_process_stages
from services.gateway.cascade import Cascade
from services.gateway.grpc_api import within_deadline
from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import localization_pb2_grpc
from tests.servers import free_port, running
from tests.test_backpressure_health import metric, poll

UPLOAD_LIMIT = 1024 * 1024  # VLOC_MAX_UPLOAD_BYTES of this server: the size tests stay small
# three forwards of the descriptor network: far longer than the client waits before giving up
SLOW = {"map": "corridor", "until": "retrieve", "budget_ms": 600_000, "query_processing": "multi_scale"}


@pytest.fixture(scope="module")
def server(corridor_map, maps_dir, tmp_path_factory):
    port, grpc_port = free_port(), free_port()
    log = tmp_path_factory.mktemp("logs") / "deadlines.log"
    with running(
        ["serve", "--port", str(port), "--grpc-port", str(grpc_port), "--maps-dir", str(maps_dir), "--map", "corridor"],
        env={
            "VLOC_MAX_IN_FLIGHT": "1",  # one abandoned call holding its slot would refuse every other
            "VLOC_MAX_UPLOAD_BYTES": str(UPLOAD_LIMIT),
            "VLOC_CACHE_TTL_S": "0",
            "OMP_NUM_THREADS": "1",
        },
        ready_url=f"http://127.0.0.1:{port}/readyz",
        log_path=log,
    ):
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            grpc.channel_ready_future(channel).result(timeout=60)
            yield {"url": f"http://127.0.0.1:{port}", "stub": localization_pb2_grpc.LocalizationStub(channel)}


@pytest.fixture(scope="module")
def photo(shared_data) -> bytes:
    return sorted((shared_data / "corridor" / "queries").glob("*.jpg"))[0].read_bytes()


def localized(url: str, api: str) -> dict[str, float]:
    """The server's count of localizations by ``api`` (grpc, rest) finished, by status."""
    return {
        status: metric(f"{url}/metrics", "vloc_localize_seconds_count", api=api, status=status)
        for status in ("ok", "low_confidence", "no_match", "degraded", "failed")
    }


def handled(url: str) -> dict[str, float]:
    """The server's count of gRPC localizations finished, by status, and of calls refused as expired."""
    counts = localized(url, "grpc")
    counts["refused"] = metric(f"{url}/metrics", "vloc_rejected_total", where="grpc", reason="deadline_exceeded")
    return counts


def abandoned_call_ends(server, give_up) -> dict[str, float]:
    """Run ``give_up(stub, request)`` (a call the client abandons), wait until the server is done
    with it (it counted the call and holds no slot; or, holding none, it never ran the handler of
    a call already over), and return what the server counted for it."""
    before = handled(server["url"])
    given_up = time.monotonic()
    give_up(server["stub"], pb.LocalizeRequest(image=server["photo"], options=pb.LocalizeOptions(**SLOW)))

    def finished():
        now = handled(server["url"])
        counted = {k: now[k] - before[k] for k in now}
        idle = metric(f"{server['url']}/metrics", "vloc_in_flight", where="gateway") == 0
        return counted if idle and (sum(counted.values()) or time.monotonic() - given_up > 10) else None

    # generous: the server does at most one (multi-scale) extraction after the client is gone
    return poll(finished, timeout_s=120)


def assert_stopped_early_and_slot_free(server, counted: dict[str, float]):
    # the abandoned call did not run to its answer: it was refused on arrival, or its budget
    # (the deadline) ran out, or the cascade saw the client go, and retrieval did not run
    assert counted["ok"] == counted["low_confidence"] == counted["no_match"] == 0, counted
    assert counted["failed"] + counted["refused"] <= 1, counted
    # ... and its slot is back: the next call (VLOC_MAX_IN_FLIGHT=1) is admitted and answered
    reply = server["stub"].Localize(
        pb.LocalizeRequest(image=server["photo"], options=pb.LocalizeOptions(map="corridor", until="retrieve")),
        timeout=120,
    )
    assert reply.status in ("ok", "low_confidence"), reply.status


def test_a_call_whose_deadline_passed_stops_and_frees_its_slot(server, photo):
    def short_deadline(stub, request):
        with pytest.raises(grpc.RpcError) as err:
            stub.Localize(request, timeout=0.05)
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED

    server = {**server, "photo": photo}
    assert_stopped_early_and_slot_free(server, abandoned_call_ends(server, short_deadline))


def test_a_call_the_client_cancelled_stops_and_frees_its_slot(server, photo):
    def cancelled(stub, request):
        future = stub.Localize.future(request, timeout=120)
        time.sleep(0.05)
        assert future.cancel()

    server = {**server, "photo": photo}
    assert_stopped_early_and_slot_free(server, abandoned_call_ends(server, cancelled))


def half_a_slow_request_s(url: str, photo: bytes) -> float:
    """Half of what a SLOW localization of ``photo`` takes on this machine, warm (the faster of
    two): a client that gives up after it leaves during the extraction. A fixed 0.3 s was too
    long for a warm server on a fast CPU, which answered within it."""
    took = []
    for _ in range(2):
        start = time.perf_counter()
        reply = httpx.post(
            f"{url}/localize",
            files={"image": ("q.jpg", photo, "image/jpeg")},
            data={"options": json.dumps(SLOW)},
            timeout=120,
        )
        assert reply.status_code == 200, reply.text
        took.append(time.perf_counter() - start)
    return min(took) / 2


def rest_abandoned_request_ends(url: str, before: dict[str, float]) -> dict[str, float]:
    """Wait until the server has counted a localization since ``before`` and holds no slot;
    what it counted."""

    def finished():
        now = localized(url, "rest")
        counted = {k: now[k] - before[k] for k in now}
        idle = metric(f"{url}/metrics", "vloc_in_flight", where="gateway") == 0
        return counted if idle and sum(counted.values()) else None

    return poll(finished, timeout_s=120)


def test_a_rest_request_whose_client_went_away_stops_and_frees_its_slot(server, photo):
    """REST had no cancel: a client that timed out and closed its connection left its request
    running to the answer nobody read, holding its admission slot all along."""
    url = server["url"]
    leave_after_s = half_a_slow_request_s(url, photo)
    before = localized(url, "rest")
    with pytest.raises(httpx.ReadTimeout):  # httpx closes the connection when it gives up
        httpx.post(
            f"{url}/localize",
            files={"image": ("q.jpg", photo, "image/jpeg")},
            data={"options": json.dumps(SLOW)},
            timeout=httpx.Timeout(30, read=leave_after_s),
        )
    counted = rest_abandoned_request_ends(url, before)
    # its extraction ran (the client left during it), retrieval did not: no location, no answer
    assert counted["failed"] == 1 and sum(counted.values()) == 1, counted
    reply = httpx.post(
        f"{url}/localize",
        files={"image": ("q.jpg", photo, "image/jpeg")},
        data={"options": json.dumps({"map": "corridor", "until": "retrieve"})},
        timeout=120,
    )
    assert reply.status_code == 200 and reply.json()["status"] in ("ok", "low_confidence"), reply.text


def test_a_rest_sequence_whose_client_went_away_localizes_no_further_frame(server, shared_data):
    """A REST sequence went on localizing its frames one after the other for a client that had
    left: now the frame it left during stops at its next stage, and no later frame starts."""
    url = server["url"]
    frames = [path.read_bytes() for path in sorted((shared_data / "corridor" / "queries").glob("*.jpg"))[:3]]
    leave_after_s = half_a_slow_request_s(url, frames[0])  # half-way through the first frame
    before = localized(url, "rest")
    with pytest.raises(httpx.ReadTimeout):
        httpx.post(
            f"{url}/localize/sequence",
            files=[("images", (f"{i}.jpg", frame, "image/jpeg")) for i, frame in enumerate(frames)],
            data={"options": json.dumps(SLOW)},
            timeout=httpx.Timeout(30, read=leave_after_s),
        )
    counted = rest_abandoned_request_ends(url, before)
    # the first frame's extraction ran (the client left during it), its retrieval did not; the
    # other two were not started (each would count as one localization, as a gRPC frame does)
    assert counted["failed"] == 1 and sum(counted.values()) == 1, counted


class Context:
    """The part of a gRPC servicer context :func:`within_deadline` reads."""

    def __init__(self, remaining_s: float | None):
        self.remaining_s = remaining_s

    def time_remaining(self):
        return self.remaining_s


def test_the_budget_is_at_most_what_is_left_of_the_deadline():
    options = LocalizeOptions(map="corridor", budget_ms=10_000)
    assert within_deadline(options, Context(0.25)).budget_ms == 250
    assert within_deadline(options, Context(60.0)) is options  # a later deadline: the budget asked for
    assert within_deadline(options, Context(None)) is options  # no deadline
    with pytest.raises(DeadlineExceeded, match="deadline passed before"):
        within_deadline(options, Context(0.0))


@pytest.mark.parametrize("times", [1.5, UPLOAD_HEADROOM])
def test_a_photo_up_to_the_headroom_over_the_limit_gets_vlocs_own_error(server, times):
    image = b"\xff" * int(times * UPLOAD_LIMIT)
    with pytest.raises(grpc.RpcError) as err:
        server["stub"].Localize(pb.LocalizeRequest(image=image, options=pb.LocalizeOptions(map="corridor")), timeout=60)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value
    assert dict(err.value.trailing_metadata())["vloc-error-code"] == "image_too_large"
    assert f"the limit is {UPLOAD_LIMIT} bytes" in err.value.details()


def test_a_photo_beyond_the_headroom_gets_grpcs_own_refusal(server):
    image = b"\xff" * (upload_message_bytes(UPLOAD_LIMIT) + 1)
    assert len(image) > UPLOAD_HEADROOM * UPLOAD_LIMIT + MESSAGE_OVERHEAD_BYTES
    with pytest.raises(grpc.RpcError) as err:
        server["stub"].Localize(pb.LocalizeRequest(image=image, options=pb.LocalizeOptions(map="corridor")), timeout=60)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, err.value
    # and the server goes on
    assert check_health_ok(server)


def check_health_ok(server) -> bool:
    return httpx.get(f"{server['url']}/readyz", timeout=10).status_code == 200


def test_a_cancelled_request_starts_no_stage(corridor_map, maps_dir, shared_data):
    """The cascade's hook: once the transport sets ``cancelled`` no stage starts (the
    descriptor's extraction included), each one reported as timed out with why."""
    registry = MapRegistry(maps_dir)
    stages = in_process_stages(registry)
    cascade = Cascade(registry, stages)
    rgb = read_image_file(sorted((shared_data / "corridor" / "queries").glob("*.jpg"))[0])
    options = LocalizeOptions(map="corridor", budget_ms=600_000)

    gone = threading.Event()
    gone.set()
    result = cascade.localize(rgb, options, cancelled=gone)
    assert "extract" not in result.timings_ms and result.location is None and result.status == "failed"
    retrieve = next(s for s in result.stages if s.stage == "retrieve")
    assert retrieve.status == StageStatus.TIMEOUT and "the caller went away" in retrieve.reason

    # the client goes while the descriptor is extracted: retrieval does not start
    extract = stages.descriptor.extract
    leaving = threading.Event()

    def extract_then_leave(*args, **kwargs):
        out = extract(*args, **kwargs)
        leaving.set()
        return out

    stages.descriptor.extract = extract_then_leave
    try:
        result = cascade.localize(rgb, options, cancelled=leaving)
    finally:
        stages.descriptor.extract = extract
    assert "extract" in result.timings_ms and result.location is None
    retrieve = next(s for s in result.stages if s.stage == "retrieve")
    assert retrieve.status == StageStatus.TIMEOUT and "the caller went away" in retrieve.reason
    # and a request nobody cancels is answered as before
    assert cascade.localize(rgb, options).location is not None
