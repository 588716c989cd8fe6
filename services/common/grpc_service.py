"""What every vloc gRPC server and client shares: the error contract, per-call logging and
metrics with the request id, and a server bootstrap with health checking, reflection, metrics and
graceful shutdown. (The messages' codecs are contracts: :mod:`services.contracts.wire`.)

Error contract: a servicer that raises a :class:`VlocError` answers with that error's gRPC
status and its stable ``code`` in the trailing metadata key ``vloc-error-code``, so the remote
client re-raises the very same error class the in-process stage would have raised. Anything
else is INTERNAL (the client degrades on it).
"""

from __future__ import annotations

import errno
import functools
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable
from concurrent import futures
from contextvars import ContextVar
from typing import TYPE_CHECKING, Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from services.common import metrics
from services.common.config import Settings
from services.common.errors import VlocError, bounded, without_paths
from services.common.logs import REQUEST_ID_KEY
from services.common.tls import TlsFiles

if TYPE_CHECKING:
    from services.common.registry import MapRegistry

log = logging.getLogger("vloc.grpc")

# the request id of the call being handled (servers) or made (the gateway), for log lines and
# for the x-request-id metadata the gateway sends to every stage
request_id_var: ContextVar[str | None] = ContextVar("vloc_request_id", default=None)

ERROR_CODE_KEY = "vloc-error-code"
# raw RGB travels uncompressed between stages (encoding would cost more than loopback or a
# cluster network saves): allow the largest image the gateway accepts (40 Mpx x 3 bytes)
MAX_MESSAGE_BYTES = 128 * 1024 * 1024
MESSAGE_OPTIONS = [
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
]
# every vloc server and stage client sizes its limits to what its calls carry: an image-carrying
# call (Extract, Verify, Refine, the public Localize) the largest accepted image, every other
# message (descriptors, ids, scores, JSON details) far less; beyond it: RESOURCE_EXHAUSTED
SMALL_MESSAGE_BYTES = 4 * 1024 * 1024
MESSAGE_OVERHEAD_BYTES = 1024 * 1024  # the fields around an image, its PNGs in a reply


def image_message_bytes(max_image_pixels: int) -> int:
    """The largest message carrying one raw RGB image of at most ``max_image_pixels``."""
    return 3 * max_image_pixels + MESSAGE_OVERHEAD_BYTES


# the public API receives photos up to this many times the upload limit (VLOC_MAX_UPLOAD_BYTES):
# one over the limit is then refused by vloc (INVALID_ARGUMENT, image_too_large, with what to do),
# not by gRPC's own RESOURCE_EXHAUSTED "Received message larger than max" (beyond this multiple)
UPLOAD_HEADROOM = 2


def upload_message_bytes(max_upload_bytes: int) -> int:
    """The largest public request (``LocalizeRequest``, a sequence's ``Frame``) a server receives:
    :data:`UPLOAD_HEADROOM` times the upload limit, plus the fields around the photo."""
    return UPLOAD_HEADROOM * max_upload_bytes + MESSAGE_OVERHEAD_BYTES


def message_options(receive_bytes: int, send_bytes: int) -> list[tuple[str, int]]:
    return [("grpc.max_receive_message_length", receive_bytes), ("grpc.max_send_message_length", send_bytes)]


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
                log.info("%s.%s -> %s: %s", service, method, code, exc.operator_message, extra=extra)
                context.set_trailing_metadata(((ERROR_CODE_KEY, exc.code),))
                context.abort(grpc.StatusCode[exc.grpc_status], exc.message)
            except Exception as exc:  # a bug or a broken dependency: the caller degrades, we log why
                if context.code() is not None:
                    raise  # the handler called context.abort(): it already chose the status
                code = "INTERNAL"
                log.exception("%s.%s failed", service, method, extra=extra)
                # the gateway puts this in its answer's stage reason: no server path in it (the log has them)
                detail = without_paths(f"{type(exc).__name__}: {exc}")
                context.abort(grpc.StatusCode.INTERNAL, bounded(f"{service} stage error: {detail}"))
            finally:
                seconds = time.perf_counter() - start
                metrics.RPC_SECONDS.labels(service, method, code).observe(seconds)
                if code == "OK":
                    log.info("%s.%s ok in %.1f ms", service, method, seconds * 1000, extra=extra)
                request_id_var.reset(token)

        return call

    return wrap


def call_ended(context: grpc.ServicerContext) -> threading.Event:
    """An event set when the call ends, however it ends (answered, failed, cancelled by the
    client, its deadline passed): what a handler hands its work so that none of it goes on for
    nobody (the cascade starts no stage after it is set, MCLoc takes no further step)."""
    ended = threading.Event()
    if not context.add_callback(ended.set):  # the call is already over
        ended.set()
    return ended


# ------------------------------------------------------------------ server bootstrap


class GrpcServer:
    """A gRPC server with the standard health service, reflection and graceful shutdown.

    Health is NOT_SERVING until :meth:`set_serving` (stage services call it once their maps are
    loaded, so a probe or a compose health check waits for a warm service). ``credentials``:
    TLS (:mod:`services.common.tls`); plaintext without."""

    def __init__(
        self,
        port: int,
        service_names: Iterable[str],
        host: str = "0.0.0.0",
        workers: int = 8,
        credentials: grpc.ServerCredentials | None = None,
        admission=None,
        message_bytes: tuple[int, int] | None = None,
    ):
        """``admission``: an :class:`~services.common.admission.Admission` every unary call
        but health and reflection passes (the pool gets threads beyond its limit for those);
        ``message_bytes``: (receive, send) limits, by default :data:`MAX_MESSAGE_BYTES`."""
        from services.common.admission import AdmissionInterceptor, server_threads

        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=server_threads(workers, admission)),
            interceptors=[AdmissionInterceptor(admission)] if admission else None,
            # grpcio turns SO_REUSEPORT on: a second server on a taken port would start and share
            # the clients with the first; off, binding a taken port fails as REST's does
            options=[
                *(message_options(*message_bytes) if message_bytes else MESSAGE_OPTIONS),
                ("grpc.so_reuseport", 0),
            ],
        )
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        self.service_names = list(service_names)
        reflection.enable_server_reflection(
            [*self.service_names, health.SERVICE_NAME, reflection.SERVICE_NAME], self.server
        )
        address = f"{host}:{port}"
        try:
            self.port = (
                self.server.add_secure_port(address, credentials)
                if credentials is not None
                else self.server.add_insecure_port(address)
            )
        except RuntimeError:  # grpcio's "Failed to bind": the CLI says it as the OS error it is
            raise OSError(
                errno.EADDRINUSE,
                f"gRPC cannot listen on {address}: the port is in use (another server?) "
                "or the host is not an address of this machine",
            ) from None
        self._set_status(health_pb2.HealthCheckResponse.NOT_SERVING)

    def _set_status(self, status) -> None:
        for name in ("", *self.service_names):
            self.health.set(name, status)

    def start(self) -> GrpcServer:
        self.server.start()
        return self

    def set_serving(self) -> None:
        self._set_status(health_pb2.HealthCheckResponse.SERVING)

    def stop(self, grace_s: float) -> None:
        """Report NOT_SERVING (load balancers stop routing here), refuse new calls, let the
        calls in flight finish for up to ``grace_s`` seconds."""
        self.health.enter_graceful_shutdown()
        self.server.stop(grace_s).wait()


def stage_server(settings: Settings, port: int, service_name: str, carries_images: bool = False) -> GrpcServer:
    """The gRPC server of one stage service: mutual TLS when the deployment has certificates
    (only a client with a certificate of the deployment's CA, the gateway, may call it), at most
    ``settings.max_in_flight`` calls at a time, messages bounded by what its calls carry
    (``carries_images``: raw images in, PNGs out; else descriptors and ids only)."""
    from services.common.admission import Admission

    tls = TlsFiles.from_settings(settings)
    size = image_message_bytes(settings.max_image_pixels) if carries_images else SMALL_MESSAGE_BYTES
    return GrpcServer(
        port,
        [service_name],
        settings.grpc_host,
        settings.grpc_workers,
        tls.server_credentials(client_auth=True) if tls else None,
        admission=Admission(service_name.rsplit(".", 1)[-1].lower(), settings.max_in_flight, settings.max_queued),
        message_bytes=(size, size),
    )


def run_until_terminated(
    server: GrpcServer, grace_s: float, warm_up: Callable[[], None] | None = None, readiness=None
) -> None:
    """Serve until SIGTERM or SIGINT, then shut down gracefully. ``warm_up`` (loading the
    maps) runs after the port is open, and the service reports SERVING when it is done.
    ``readiness`` (a :class:`~services.common.readiness.MapReadiness`, stage services) instead
    warms every map and owns the health status from then on: SERVING only while it serves a map."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    server.start()
    log.info("gRPC %s listening on port %d", ", ".join(server.service_names), server.port)
    if readiness is not None:
        readiness.start()
    else:
        if warm_up:
            try:
                warm_up()
            except VlocError as exc:  # a map that cannot load must not keep the service down for others
                log.warning("warm-up incomplete: %s", exc.message)
        server.set_serving()
    stop.wait()
    log.info("shutting down: finishing calls in flight (up to %.0f s)", grace_s)
    server.stop(grace_s)


def serve_stage(
    settings: Settings,
    port: int,
    service_name: str,
    servicer_for: Callable[[MapRegistry], Any],
    add_servicer: Callable[[Any, grpc.Server], None],
    carries_images: bool = False,
) -> None:
    """Serve one stage service until SIGTERM or SIGINT: the servicer ``servicer_for`` makes over
    the maps of ``settings.maps_dir``, added to the stage's :func:`stage_server` by
    ``add_servicer`` (the generated ``add_<Stage>Servicer_to_server``). Every map's version is
    warmed up by the servicer's ``preload(name, version)`` and then marked in the map-version
    metric; health follows the maps (:func:`~services.common.readiness.stage_readiness`)."""
    from services.common.readiness import stage_readiness
    from services.common.registry import MapRegistry

    registry = MapRegistry(settings.maps_dir, settings.verify_checksums)
    servicer = servicer_for(registry)
    server = stage_server(settings, port, service_name, carries_images)
    add_servicer(servicer, server.server)

    def preload(name: str, version: str) -> None:
        servicer.preload(name, version)
        metrics.mark_map_version(name, version)

    run_until_terminated(server, settings.grace_s, readiness=stage_readiness(server, registry, preload, settings))


def check_health(
    address: str, timeout_s: float = 2.0, service: str = "", credentials: grpc.ChannelCredentials | None = None
) -> str:
    """The health status of a gRPC server (``SERVING``, ``NOT_SERVING``, ...), or the gRPC error
    code name when it does not answer (``vloc probe``, compose health checks, tests).
    ``credentials``: for a server behind (mutual) TLS."""
    channel = grpc.secure_channel(address, credentials) if credentials is not None else grpc.insecure_channel(address)
    with channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout_s
            )
        except grpc.RpcError as exc:
            return exc.code().name
        return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
