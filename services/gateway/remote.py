"""Stage clients over gRPC: the stage interface of :mod:`services.contracts.stages`, for the
distributed deployment.

Every call
- gets a deadline from what is left of the request's budget (``timeout_s``),
- is retried on UNAVAILABLE a few times with exponential backoff, within the deadline (a
  restarting service, a connection being re-established),
- fails fast while the stage is known to be down: after a failure the stage's circuit breaker
  opens for a short cool-down, then lets one call through as a probe,
- is cancelled when the request's caller has gone (the refinement: the one long call),
- turns every failure into :class:`StageUnavailable` (down, too slow, broken), which the cascade
  reports as a failed stage and degrades on; an error that is the stage's verdict on the input
  (INVALID_ARGUMENT, NOT_FOUND, FAILED_PRECONDITION, with vloc's error code in the trailers)
  is re-raised as the same typed error the in-process stage raises; RESOURCE_EXHAUSTED (the
  stage is over its in-flight limit) degrades the request without opening the breaker.
"""

from __future__ import annotations

import json
import threading
import time

import grpc
import numpy as np

from services.common import metrics
from services.common.errors import MapNotFound, StageUnavailable, VlocError
from services.common.grpc_service import (
    ERROR_CODE_KEY,
    MESSAGE_OPTIONS,
    SMALL_MESSAGE_BYTES,
    error_class,
    image_message_bytes,
    message_options,
    request_id_var,
)
from services.common.logs import REQUEST_ID_KEY
from services.common.tls import tls_mismatch_hint
from services.contracts.query_processing import QueryProcessing
from services.contracts.stages import CellPrediction, MapRef, PoseOutput, RerankOutput, SearchHits, Stages, Verified
from services.contracts.wire import (
    detail_from_json,
    image_to_proto,
    map_ref_to_proto,
    vector_from_proto,
    vector_to_proto,
)
from services.proto_gen.vloc.v1 import stages_pb2, stages_pb2_grpc

# a down peer should be noticed again quickly once it is back: gRPC's default reconnect backoff
# grows to two minutes, far longer than any request's budget
RECONNECT_OPTIONS = [
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.min_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 1000),
]
CHANNEL_OPTIONS = [*MESSAGE_OPTIONS, *RECONNECT_OPTIONS]  # a client built without message_bytes
# codes that say the stage itself is unwell (not the request): they open the breaker
STAGE_FAULTS = {
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.INTERNAL,
    grpc.StatusCode.UNKNOWN,
    grpc.StatusCode.UNIMPLEMENTED,
    grpc.StatusCode.DATA_LOSS,
}
# a restarting service or a dropped connection comes back within a few hundred ms; a service
# that is down stays down: retry briefly, then let the breaker answer for it
FIRST_BACKOFF_S = 0.05
MAX_RETRIES = 3  # waits of 50, 100, 200 ms
DEFAULT_TIMEOUT_S = 30.0  # a call made without a budget (the cascade always passes one)
# how soon a cancellable call notices that its caller has gone (its answer never waits for it)
CANCEL_CHECK_S = 0.05


class CircuitBreaker:
    """closed -> (a failure) -> open: fail fast for ``cooldown_s`` -> half-open: one probe call
    goes through (others still fail fast) -> closed on success, open again on failure."""

    def __init__(self, cooldown_s: float, clock=time.monotonic):
        self.cooldown_s = cooldown_s
        self._clock = clock
        self._lock = threading.Lock()
        self._opened_at: float | None = None
        self._probing = False
        self.last_failure = ""

    @property
    def is_open(self) -> bool:
        return self._opened_at is not None

    def admit(self) -> str | None:
        """None when a call may go ahead; otherwise why it must fail fast."""
        with self._lock:
            if self._opened_at is None:
                return None
            waited = self._clock() - self._opened_at
            if waited < self.cooldown_s:
                return f"failing fast for {self.cooldown_s - waited:.1f} s more after: {self.last_failure}"
            if self._probing:
                return f"a probe call is checking whether it is back (last failure: {self.last_failure})"
            self._probing = True
            return None

    def succeeded(self) -> None:
        with self._lock:
            self._opened_at, self._probing = None, False

    def failed(self, reason: str) -> None:
        with self._lock:
            self._opened_at, self._probing, self.last_failure = self._clock(), False, reason

    def released(self) -> None:
        """A call that proved nothing either way (its deadline passed): let another probe."""
        with self._lock:
            self._probing = False


class StageOverloaded(StageUnavailable):
    """The stage refused the call at once (RESOURCE_EXHAUSTED): this request degrades."""


class CallCancelled(StageUnavailable):
    """The request's caller went away, so this call was cancelled: no verdict on the stage."""


class StageClient:
    """One stage service at one address: a channel, a breaker and the call policy above."""

    def __init__(
        self,
        stage: str,
        address: str,
        cooldown_s: float = 2.0,
        credentials: grpc.ChannelCredentials | None = None,
        message_bytes: tuple[int, int] | None = None,
    ):
        """``credentials``: mutual TLS with the stage (:mod:`services.common.tls`); plaintext without.
        ``message_bytes``: (receive, send) limits, what this stage's calls carry."""
        self.stage = stage
        self.address = address
        self.over_tls = credentials is not None
        options = [*message_options(*message_bytes), *RECONNECT_OPTIONS] if message_bytes else CHANNEL_OPTIONS
        self.channel = (
            grpc.secure_channel(address, credentials, options=options)
            if credentials is not None
            else grpc.insecure_channel(address, options=options)
        )
        self.breaker = CircuitBreaker(cooldown_s)

    def call(self, method: str, rpc, request, timeout_s: float | None, cancelled: threading.Event | None = None):
        """``cancelled``: set when the request's caller has gone; the call is then cancelled,
        so the stage stops working for nobody (gRPC tells the stage's handler)."""
        start = time.perf_counter()
        outcome = "ok"
        try:
            timeout_s = DEFAULT_TIMEOUT_S if timeout_s is None else timeout_s
            return self._call(method, rpc, request, timeout_s, cancelled)
        except StageOverloaded:
            outcome = "overloaded"
            raise
        except CallCancelled:
            outcome = "cancelled"
            raise
        except StageUnavailable:
            outcome = "unavailable"
            raise
        except VlocError:
            outcome = "rejected"
            raise
        finally:
            metrics.STAGE_CALL_SECONDS.labels(self.stage, method, outcome).observe(time.perf_counter() - start)
            metrics.BREAKER_OPEN.labels(self.stage).set(1 if self.breaker.is_open else 0)

    def _call(self, method: str, rpc, request, timeout_s: float, cancelled: threading.Event | None):
        where = f"{self.stage} service at {self.address}"
        refused = self.breaker.admit()
        if refused:
            metrics.STAGE_ERRORS.labels(self.stage, method, "FAIL_FAST").inc()
            raise StageUnavailable(f"{where} is down: {refused}")
        deadline = time.monotonic() + timeout_s
        metadata = ((REQUEST_ID_KEY, request_id_var.get() or ""),)
        backoff, retries = FIRST_BACKOFF_S, 0
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.breaker.released()
                raise StageUnavailable(f"{where}: no time left in the request's budget")
            try:
                response = (
                    rpc(request, timeout=remaining, metadata=metadata)
                    if cancelled is None
                    else self._cancellable(rpc, request, remaining, metadata, cancelled)
                )
            except grpc.FutureCancelledError:
                # the caller went away: nothing to say about the stage, and nobody to answer
                self.breaker.released()
                raise CallCancelled(f"{where}: call cancelled, the caller went away") from None
            except grpc.RpcError as err:
                code = err.code()
                metrics.STAGE_ERRORS.labels(self.stage, method, code.name).inc()
                if (
                    code == grpc.StatusCode.UNAVAILABLE
                    and retries < MAX_RETRIES
                    and deadline - time.monotonic() > backoff
                ):
                    time.sleep(backoff)
                    backoff, retries = backoff * 2, retries + 1
                    continue
                raise self._translate(err, where, timeout_s) from None
            self.breaker.succeeded()
            return response

    @staticmethod
    def _cancellable(rpc, request, timeout_s: float, metadata, cancelled: threading.Event):
        """``rpc(request)``, cancelled once ``cancelled`` is set: the call waits for its answer in
        slices of CANCEL_CHECK_S, looking at ``cancelled`` between them (an answer is returned as
        soon as it arrives)."""
        call = rpc.future(request, timeout=timeout_s, metadata=metadata)
        while True:
            try:
                return call.result(timeout=CANCEL_CHECK_S)
            except grpc.FutureTimeoutError:
                if cancelled.is_set():
                    call.cancel()

    def _translate(self, err: grpc.RpcError, where: str, timeout_s: float) -> VlocError:
        code = err.code()
        if code == grpc.StatusCode.DEADLINE_EXCEEDED:
            # too slow for this request's budget: not evidence that the stage is down
            self.breaker.released()
            return StageUnavailable(f"{where} did not answer within {timeout_s * 1000:.0f} ms")
        if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
            # the stage is over its in-flight limit (vloc-error-code "overloaded") or a message
            # is over a size limit: an answer, not a fault. Degrade this request only, and do
            # not retry (that adds load) or open the breaker: an overloaded stage is not a broken
            # one, and failing every request fast for the cool-down would turn its partial
            # overload (the excess refused, the rest served) into a full outage that leaves
            # its capacity idle. It answered, so it is up: that closes a half-open breaker.
            trailers = dict(err.trailing_metadata() or ())
            if trailers.get(ERROR_CODE_KEY) == "overloaded":
                self.breaker.succeeded()
                return StageOverloaded(f"{where} is overloaded: {err.details()}")
            self.breaker.released()
            return StageOverloaded(f"{where}: RESOURCE_EXHAUSTED: {err.details()}")
        if code in STAGE_FAULTS:
            reason = f"{code.name}: {err.details()}"
            if code == grpc.StatusCode.UNAVAILABLE:
                reason += tls_mismatch_hint(err.details() or "", self.over_tls)
            self.breaker.failed(reason)
            return StageUnavailable(f"{where}: {reason}")
        self.breaker.succeeded()  # it answered, with a verdict on the request
        vloc_code = dict(err.trailing_metadata() or ()).get(ERROR_CODE_KEY)
        cls = error_class(vloc_code) if vloc_code else None
        if cls is None or cls is StageUnavailable:
            return StageUnavailable(f"{where}: {code.name}: {err.details()}")
        if issubclass(cls, MapNotFound):
            # the gateway resolved this map and version from its own maps directory: a stage
            # that lacks them reads another one, a fault of the deployment (503), not of the
            # request (a 404 would tell the client the map does not exist)
            return StageUnavailable(
                f"{where} does not have the map this gateway serves ({err.details()}): every service "
                "must read the same maps directory"
            )
        return cls(err.details())

    def close(self) -> None:
        self.channel.close()


class RemoteDescriptor:
    def __init__(self, client: StageClient):
        self.client = client
        self.stub = stages_pb2_grpc.DescriptorStub(client.channel)

    def extract(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        timeout_s: float | None = None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> np.ndarray:
        request = stages_pb2.ExtractRequest(
            map=map_ref_to_proto(map_ref), image=image_to_proto(rgb), query_processing=processing.value
        )
        return vector_from_proto(self.client.call("Extract", self.stub.Extract, request, timeout_s).descriptor)


class RemoteIndex:
    def __init__(self, client: StageClient):
        self.client = client
        self.stub = stages_pb2_grpc.IndexStub(client.channel)

    def search(
        self,
        map_ref: MapRef,
        descriptor: np.ndarray,
        k: int,
        cells: list[int] | None = None,
        timeout_s: float | None = None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> SearchHits:
        request = stages_pb2.SearchRequest(
            map=map_ref_to_proto(map_ref),
            descriptor=vector_to_proto(descriptor),
            k=k,
            cells=cells or [],
            restrict_to_cells=cells is not None,
            query_processing=processing.value,
        )
        reply = self.client.call("Search", self.stub.Search, request, timeout_s)
        return SearchHits(
            np.asarray(reply.ids, np.int64),
            np.asarray(reply.similarities, np.float32),
            detail_from_json(reply.detail_json),
        )

    def classify(
        self, map_ref: MapRef, descriptor: np.ndarray, n: int, timeout_s: float | None = None
    ) -> CellPrediction:
        request = stages_pb2.ClassifyRequest(map=map_ref_to_proto(map_ref), descriptor=vector_to_proto(descriptor), n=n)
        reply = self.client.call("Classify", self.stub.Classify, request, timeout_s)
        return CellPrediction(
            list(reply.cell_ids),
            list(reply.probabilities),
            [(c.lat, c.lon) for c in reply.centres],
            reply.confidence,
            detail_from_json(reply.detail_json),
        )


class RemoteRerank:
    def __init__(self, client: StageClient):
        self.client = client
        self.stub = stages_pb2_grpc.RerankStub(client.channel)

    def verify(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        candidate_ids: list[int],
        want_png: bool = False,
        timeout_s: float | None = None,
    ) -> RerankOutput:
        request = stages_pb2.VerifyRequest(
            map=map_ref_to_proto(map_ref), image=image_to_proto(rgb), candidate_ids=candidate_ids, want_png=want_png
        )
        reply = self.client.call("Verify", self.stub.Verify, request, timeout_s)
        return RerankOutput(
            [Verified(v.image_id, v.matches, v.inliers, v.verified) for v in reply.candidates],
            reply.confidence,
            detail_from_json(reply.detail_json),
            reply.matches_png or None,
        )


class RemotePose:
    def __init__(self, client: StageClient):
        self.client = client
        self.stub = stages_pb2_grpc.PoseStub(client.channel)

    def refine(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        init_image_id: int | None,
        init_pose: tuple | None,
        intrinsics: dict | None,
        budget_s: float,
        want_png: bool = False,
        timeout_s: float | None = None,
        candidate_ids: list[int] | None = None,
        cancelled: threading.Event | None = None,
    ) -> PoseOutput:
        request = stages_pb2.PoseRequest(
            map=map_ref_to_proto(map_ref),
            image=image_to_proto(rgb),
            init_image_id=init_image_id,
            init_pose=list(init_pose or ()),
            intrinsics_json=json.dumps(intrinsics) if intrinsics else "",
            budget_s=budget_s,
            want_png=want_png,
            candidate_ids=list(candidate_ids or ()),
        )
        reply = self.client.call("Refine", self.stub.Refine, request, timeout_s, cancelled)
        return PoseOutput(
            tuple(reply.qvec),
            tuple(reply.tvec),
            reply.score,
            reply.steps,
            reply.status,
            reply.confidence,
            detail_from_json(reply.detail_json),
            reply.render_png or None,
        )


def remote_stages(
    descriptor: str,
    index: str,
    rerank: str | None = None,
    pose: str | None = None,
    cooldown_s: float = 2.0,
    credentials: grpc.ChannelCredentials | None = None,
    max_image_pixels: int = 40_000_000,
) -> Stages:
    """Stage clients for the given ``host:port`` addresses; re-rank and pose are optional
    (an absent one is reported as not deployed). Message limits (receive, send) mirror the
    stage servers': raw images of at most ``max_image_pixels`` go out to descriptor, re-rank and
    pose (PNGs come back from the last two), descriptors and ids only to and from the index."""
    image, small = image_message_bytes(max_image_pixels), SMALL_MESSAGE_BYTES

    def client(stage: str, address: str, message_bytes: tuple[int, int]) -> StageClient:
        return StageClient(stage, address, cooldown_s, credentials, message_bytes)

    return Stages(
        descriptor=RemoteDescriptor(client("descriptor", descriptor, (small, image))),
        index=RemoteIndex(client("index", index, (small, small))),
        rerank=RemoteRerank(client("rerank", rerank, (image, image))) if rerank else None,
        pose=RemotePose(client("pose", pose, (image, image))) if pose else None,
    )
