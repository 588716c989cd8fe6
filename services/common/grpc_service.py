"""What every vloc gRPC server and client shares: message codecs (images, descriptors, map
references), the error contract, per-call logging and metrics with the request id, and a server
bootstrap with health checking, reflection, metrics and graceful shutdown.

Error contract: a servicer that raises a :class:`VlocError` answers with that error's gRPC
status and its stable ``code`` in the trailing metadata key ``vloc-error-code``, so the remote
client re-raises the very same error class the in-process stage would have raised. Anything
else is INTERNAL (the client degrades on it).
"""

from __future__ import annotations

import functools
import json
import logging
import signal
import threading
import time
from concurrent import futures
from contextvars import ContextVar
from typing import Callable, Iterable

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from services.common import metrics
from services.common.config import Settings
from services.common.errors import InvalidImage, InvalidInput, VlocError
from services.common.images import decode_image
from services.gateway.stages import MapRef
from services.proto_gen.vloc.v1 import stages_pb2

log = logging.getLogger("vloc.grpc")

# the request id of the call being handled (servers) or made (the gateway), for log lines and
# for the x-request-id metadata the gateway sends to every stage
request_id_var: ContextVar[str | None] = ContextVar("vloc_request_id", default=None)

REQUEST_ID_KEY = "x-request-id"
ERROR_CODE_KEY = "vloc-error-code"
# raw RGB travels uncompressed between stages (encoding would cost more than loopback or a
# cluster network saves): allow the largest image the gateway accepts (40 Mpx x 3 bytes)
MAX_MESSAGE_BYTES = 128 * 1024 * 1024
MESSAGE_OPTIONS = [("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
                   ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)]


# ------------------------------------------------------------------ codecs


def map_ref_to_proto(ref: MapRef) -> stages_pb2.MapRef:
    return stages_pb2.MapRef(name=ref.name, version=ref.version)


def image_to_proto(rgb: np.ndarray) -> stages_pb2.Image:
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    return stages_pb2.Image(raw=stages_pb2.RawImage(rgb=rgb.tobytes(), height=rgb.shape[0], width=rgb.shape[1]))


def image_from_proto(image: stages_pb2.Image, settings: Settings) -> np.ndarray:
    """An RGB uint8 array, with the gateway's limits applied to either form."""
    kind = image.WhichOneof("data")
    if kind == "encoded":
        return decode_image(image.encoded, settings.max_upload_bytes, settings.max_image_pixels)
    if kind != "raw":
        raise InvalidImage("the request carries no image")
    h, w = image.raw.height, image.raw.width
    if h * w > settings.max_image_pixels:
        raise InvalidImage(f"the image has {h}x{w} pixels; at most {settings.max_image_pixels} are accepted")
    if h == 0 or w == 0 or len(image.raw.rgb) != h * w * 3:
        raise InvalidImage(f"raw image of {len(image.raw.rgb)} bytes does not match its shape {h}x{w}x3")
    return np.frombuffer(image.raw.rgb, np.uint8).reshape(h, w, 3)


def vector_to_proto(vector: np.ndarray) -> stages_pb2.DescriptorVector:
    vector = np.ascontiguousarray(vector, dtype="<f4").ravel()
    return stages_pb2.DescriptorVector(float32=vector.tobytes(), dim=len(vector))


def vector_from_proto(message: stages_pb2.DescriptorVector) -> np.ndarray:
    if message.dim == 0 or len(message.float32) != 4 * message.dim:
        raise InvalidInput(f"descriptor of {len(message.float32)} bytes does not hold {message.dim} float32 values")
    return np.frombuffer(message.float32, "<f4").astype(np.float32)


def detail_to_json(detail: dict) -> str:
    return json.dumps(detail) if detail else ""


def detail_from_json(text: str) -> dict:
    return json.loads(text) if text else {}


# ------------------------------------------------------------------ errors


def _error_classes() -> dict[str, type[VlocError]]:
    found, todo = {}, [VlocError]
    while todo:
        cls = todo.pop()
        found.setdefault(cls.code, cls)
        todo.extend(cls.__subclasses__())
    return found


def error_class(code: str) -> type[VlocError] | None:
    """The VlocError subclass with this stable ``code`` (None for an unknown one)."""
    return _error_classes().get(code)


# ------------------------------------------------------------------ servicer calls


def rpc(service: str, method: str):
    """Wrap a servicer method: request id from the metadata into the log lines, latency and
    status into the metrics, VlocError into its gRPC status (with its code in the trailers),
    anything else into INTERNAL with the traceback in the log."""

    def wrap(handler: Callable):
        @functools.wraps(handler)
        def call(self, request, context: grpc.ServicerContext):
            metadata = dict(context.invocation_metadata())
            token = request_id_var.set(metadata.get(REQUEST_ID_KEY))
            extra = {"request_id": request_id_var.get()}
            start = time.perf_counter()
            code = "OK"
            try:
                return handler(self, request, context)
            except VlocError as exc:
                code = exc.grpc_status
                log.info("%s.%s -> %s: %s", service, method, code, exc.message, extra=extra)
                context.set_trailing_metadata(((ERROR_CODE_KEY, exc.code),))
                context.abort(grpc.StatusCode[exc.grpc_status], exc.message)
            except Exception as exc:  # a bug or a broken dependency: the caller degrades, we log why
                if context.code() is not None:
                    raise  # the handler called context.abort(): it already chose the status
                code = "INTERNAL"
                log.exception("%s.%s failed", service, method, extra=extra)
                context.abort(grpc.StatusCode.INTERNAL, f"{service} stage error: {type(exc).__name__}: {exc}")
            finally:
                seconds = time.perf_counter() - start
                metrics.RPC_SECONDS.labels(service, method, code).observe(seconds)
                if code == "OK":
                    log.info("%s.%s ok in %.1f ms", service, method, seconds * 1000, extra=extra)
                request_id_var.reset(token)

        return call

    return wrap


# ------------------------------------------------------------------ server bootstrap


class GrpcServer:
    """A gRPC server with the standard health service, reflection and graceful shutdown.

    Health is NOT_SERVING until :meth:`set_serving` (stage services call it once their maps are
    loaded, so a probe or a compose health check waits for a warm service)."""

    def __init__(self, port: int, service_names: Iterable[str], host: str = "0.0.0.0", workers: int = 8):
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=workers), options=MESSAGE_OPTIONS)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        self.service_names = list(service_names)
        reflection.enable_server_reflection([*self.service_names, health.SERVICE_NAME, reflection.SERVICE_NAME], self.server)
        self.port = self.server.add_insecure_port(f"{host}:{port}")
        self._set_status(health_pb2.HealthCheckResponse.NOT_SERVING)

    def _set_status(self, status) -> None:
        for name in ("", *self.service_names):
            self.health.set(name, status)

    def start(self) -> "GrpcServer":
        self.server.start()
        return self

    def set_serving(self) -> None:
        self._set_status(health_pb2.HealthCheckResponse.SERVING)

    def stop(self, grace_s: float) -> None:
        """Report NOT_SERVING (load balancers stop routing here), refuse new calls, let the
        calls in flight finish for up to ``grace_s`` seconds."""
        self.health.enter_graceful_shutdown()
        self.server.stop(grace_s).wait()


def run_until_terminated(server: GrpcServer, grace_s: float, warm_up: Callable[[], None] | None = None) -> None:
    """Serve until SIGTERM or SIGINT, then shut down gracefully. ``warm_up`` (loading the
    maps) runs after the port is open, and the service reports SERVING when it is done."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    server.start()
    log.info("gRPC %s listening on port %d", ", ".join(server.service_names), server.port)
    if warm_up:
        try:
            warm_up()
        except VlocError as exc:  # a map that cannot load must not keep the service down for others
            log.warning("warm-up incomplete: %s", exc.message)
    server.set_serving()
    stop.wait()
    log.info("shutting down: finishing calls in flight (up to %.0f s)", grace_s)
    server.stop(grace_s)


def check_health(address: str, timeout_s: float = 2.0, service: str = "") -> str:
    """The health status of a gRPC server (``SERVING``, ``NOT_SERVING``, ...), or the gRPC error
    code name when it does not answer (``vloc probe``, compose health checks, tests)."""
    with grpc.insecure_channel(address) as channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service),
                                                              timeout=timeout_s)
        except grpc.RpcError as exc:
            return exc.code().name
        return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
