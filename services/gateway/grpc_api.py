"""The public gRPC API, ``vloc.v1.Localization``, over the same cascade as the REST app.

``Localize`` answers exactly what ``POST /localize`` answers (the response is built by the REST
serialiser and copied field by field). ``LocalizeSequence`` localizes each frame of a stream on
its own and answers it with that frame's answer, the track of the tracking filter and a late
fusion of the recent answers (:mod:`services.gateway.sequence`). Frames are read by one thread
per stream into a queue of ``SEQUENCE_QUEUE`` frames: while the cascade works on a frame, gRPC's
flow control holds the client back; a stream that sends nothing for ``sequence_idle_s`` is
closed with DEADLINE_EXCEEDED, so a stalled client holds no worker.

A call's deadline bounds its work: the cascade's budget is at most what is left of it
(:func:`within_deadline`), and a call that ends early (the client cancelled, or the deadline
passed) starts no further stage (:func:`call_ended`, the cascade's :class:`Budget`); its
admission slot is given back when the handler returns, however the call ended.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass

import grpc
from google.protobuf.message import DecodeError

from services.common import metrics
from services.common.admission import MIN_REMAINING_S, REJECTED, Admission, Overloaded, server_threads
from services.common.config import Settings
from services.common.errors import (
    DeadlineExceeded,
    InvalidImage,
    InvalidOption,
    StageUnavailable,
    StreamStalled,
    VlocError,
)
from services.common.grpc_service import (
    ERROR_CODE_KEY,
    MESSAGE_OVERHEAD_BYTES,
    GrpcServer,
    call_ended,
    image_message_bytes,
    upload_message_bytes,
)
from services.common.logs import REQUEST_ID_KEY, request_id_or_new
from services.common.tls import TlsFiles
from services.contracts.options import LocalizeOptions
from services.contracts.stages import StageStatus
from services.gateway.app import to_response, validated
from services.gateway.auth import Auth
from services.gateway.cascade import Cascade
from services.gateway.sequence import SequenceSession, TrackMaps
from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import localization_pb2_grpc

log = logging.getLogger("vloc.grpc")

SERVICE_NAME = "vloc.v1.Localization"
SEQUENCE_QUEUE = 2  # frames read ahead of the one being localized
_END = object()  # the client closed its side of the stream


def options_from_proto(message: pb.LocalizeOptions, settings: Settings, default_map) -> LocalizeOptions:
    """The proto's options through the same model as REST's: proto3 has no "unset" for
    scalars, so a zero means "the default", as the .proto documents."""
    fields = {
        "map": message.map or None,
        "until": message.until or None,
        "budget_ms": message.budget_ms or settings.default_budget_ms,
        "top_k": message.top_k or None,
        "top_cells": message.top_cells or None,
        "rerank_k": message.rerank_k or None,
        "init_pose": list(message.init_pose) or None,
        "matches_png": message.matches_png,
        "query_processing": message.query_processing or None,
    }
    fields = {k: v for k, v in fields.items() if v is not None}
    if message.HasField("prior"):
        fields["prior"] = {"lat": message.prior.lat, "lon": message.prior.lon, "radius_m": message.prior.radius_m}
    if message.HasField("intrinsics"):
        i = message.intrinsics
        fields["intrinsics"] = {"model": i.model, "width": i.width, "height": i.height, "params": list(i.params)}
    opts = LocalizeOptions.validate_fields(fields)
    name = opts.map or default_map()
    if not name:
        raise InvalidOption("name a map in options.map; this server has no default map")
    return opts.model_copy(update={"map": name})


def location_to_proto(loc: dict) -> pb.Location:
    return pb.Location(
        lat=loc["lat"],
        lon=loc["lon"],
        height=loc.get("height"),
        utm=pb.UTM(**{k: loc["utm"][k] for k in ("east", "north", "zone", "letter")}),
        accuracy_m=loc["accuracy_m"],
        confidence=loc["confidence"],
        stage=loc["stage"],
    )


def response_to_proto(body: dict) -> pb.LocalizeResponse:
    """The REST response body (``app.to_response``) as the gRPC message, field for field."""
    out = pb.LocalizeResponse(
        request_id=body["request_id"],
        status=body["status"],
        map=pb.MapVersion(**body["map"]),
        timings_ms=body["timings_ms"],
    )
    if body["location"]:
        out.location.CopyFrom(location_to_proto(body["location"]))
    for c in body["candidates"]:
        out.candidates.add(**c)
    for s in body["stages"]:
        out.stages.add(
            stage=s["stage"],
            status=s["status"],
            confidence=s["confidence"],
            ms=s["ms"],
            reason=s["reason"],
            detail_json=json.dumps(s["detail"], allow_nan=False) if s["detail"] else "",
        )
    if body.get("pose"):
        p = body["pose"]
        out.pose.CopyFrom(
            pb.CameraPose(
                frame=p["frame"],
                position=p["position"],
                quaternion_wxyz=p["quaternion_wxyz"],
                world_qvec=p["world_to_camera"]["qvec"],
                world_tvec=p["world_to_camera"]["tvec"],
                lat=p.get("lat"),
                lon=p.get("lon"),
                height=p.get("height"),
                heading_deg=p.get("heading_deg"),
                score=p["score"],
                steps=p["steps"],
                method=p["method"],
                status=p.get("status", ""),
                orientation_accuracy_deg=p.get("orientation_accuracy_deg"),
                # what REST's GeoPose quaternion is built from (app.geopose): one value for both
                enu_quaternion_wxyz=p.get("enu_quaternion_wxyz") or (),
            )
        )
    return out


class LocalizationServicer(localization_pb2_grpc.LocalizationServicer):
    def __init__(self, cascade: Cascade, settings: Settings, default_map, auth: Auth | None = None, admission=None):
        self.cascade = cascade
        self.settings = settings
        self.default_map = default_map
        self.auth = auth or Auth.from_settings(settings)
        # the REST app's (app.state.admission): one in-flight limit for both APIs
        self.admission = admission or Admission("gateway", settings.max_in_flight, settings.max_queued)
        self.track_maps = TrackMaps(cascade.registry)
        # a stream holds a server thread from its first frame to its last, however slowly it
        # sends: without a bound, a few idle streams would take every thread, health checks' too
        self._streams = threading.BoundedSemaphore(settings.max_sequence_streams)

    def _authenticate(self, context):
        return self.auth.authenticate(dict(context.invocation_metadata()).get("authorization"), api="grpc")

    def _localize(
        self, image: bytes, options: pb.LocalizeOptions, request_id: str, key, context, ended: threading.Event
    ) -> dict:
        """``ended``: the call's :func:`call_ended` (a stream's, for its frames)."""
        self.auth.authorize(key, options.map or self.default_map(), api="grpc")
        self.auth.charge(key, api="grpc")  # one token per localization (per frame of a sequence)
        start = time.perf_counter()
        opts = within_deadline(options_from_proto(options, self.settings, self.default_map), context)
        with self.admission.slot(opts.budget_ms / 1000, "grpc"):  # RESOURCE_EXHAUSTED at once beyond it
            opts = within_deadline(opts, context)  # what is left after a wait in the queue
            return self._run(image, opts, request_id, start, ended)

    def _run(self, image: bytes, opts: LocalizeOptions, request_id: str, start: float, ended=None) -> dict:
        result = self.cascade.localize_photo(
            image, opts, request_id, self.settings.max_upload_bytes, self.settings.max_image_pixels, ended
        )
        metrics.LOCALIZE_SECONDS.labels("grpc", result.status).observe(time.perf_counter() - start)
        return validated(to_response(result))

    @staticmethod
    def _abort(context, exc: VlocError):
        if exc.has_server_detail:  # what only the operator is told (a path) goes to the log
            log.info("answered %s: %s", exc.code, exc.operator_message)
        # the REST headers (retry-after, www-authenticate) as trailing metadata
        context.set_trailing_metadata(((ERROR_CODE_KEY, exc.code), *((k.lower(), v) for k, v in exc.headers().items())))
        context.abort(grpc.StatusCode[exc.grpc_status], exc.message)

    def Localize(self, request, context):
        if isinstance(request, Unparsable):
            self._abort(context, InvalidOption(request.reason))
        try:
            request_id = request_id_or_new(
                request.request_id or dict(context.invocation_metadata()).get(REQUEST_ID_KEY)
            )
            key = self._authenticate(context)
            body = self._localize(request.image, request.options, request_id, key, context, call_ended(context))
            check_answered(body)
            return response_to_proto(body)
        except VlocError as exc:
            self._abort(context, exc)

    def LocalizeSequence(self, request_iterator, context):
        if not self._streams.acquire(blocking=False):
            limit = self.settings.max_sequence_streams
            self._abort(
                context,
                Overloaded(
                    f"{limit} sequence streams are open, this server's limit (VLOC_MAX_SEQUENCE_STREAMS); "
                    "retry when one has ended, or localize frames one by one with Localize"
                ),
            )
        slot = StreamSlot(self._streams)
        # however the stream ends: the callback when the call ends while this generator is
        # suspended (cancelled), the finally when it returns, raises or is closed; gRPC runs no
        # callback for a call already over when the handler starts (add_callback is False)
        context.add_callback(slot.release)
        try:
            yield from self._stream_frames(request_iterator, context)
        finally:
            slot.release()

    def _stream_frames(self, request_iterator, context):
        try:
            stream_id = request_id_or_new(dict(context.invocation_metadata()).get(REQUEST_ID_KEY), 12)
        except VlocError as exc:
            self._abort(context, exc)
        session = SequenceSession(self.track_maps, self.settings.max_sequence_frames)
        ended = call_ended(context)  # one for the stream: its frames stop with it
        options = None
        try:
            key = self._authenticate(context)  # before the first frame is read
        except VlocError as exc:
            self._abort(context, exc)
        frames = self._read_ahead(request_iterator, context)
        while True:
            try:
                frame = frames.get(timeout=self.settings.sequence_idle_s)
            except queue.Empty:
                self._abort(
                    context,
                    StreamStalled(
                        f"no frame for {self.settings.sequence_idle_s:g} s: the stream is closed; "
                        "send frames more often or start a new stream"
                    ),
                )
            if frame is _END:
                return
            if isinstance(frame, Unparsable):
                self._abort(context, InvalidOption(frame.reason))
            if frame.HasField("options"):
                if options is None and session.frames:
                    self._abort(
                        context,
                        InvalidOption(
                            f"frame {frame.index} carries options, but the stream's first frames were localized "
                            "without any (with the defaults); a stream's options are fixed: send them with its "
                            "first frame, or start a new stream"
                        ),
                    )
                if options is None:
                    options = frame.options
                elif frame.options != options:  # kept for the stream: a change would be ignored otherwise
                    self._abort(
                        context,
                        InvalidOption(
                            f"frame {frame.index} changes the options the stream took from its first frame "
                            "that carried them; a stream's options are fixed: send them again unchanged or "
                            "not at all, or start a new stream"
                        ),
                    )
            timestamp = frame.timestamp_s if frame.HasField("timestamp_s") else None
            odometry = frame.odometry.distance_m if frame.HasField("odometry") else None
            try:
                session.check(frame.index, timestamp, odometry)  # before any work on a bad frame
                if not frame.image:
                    raise InvalidImage(f"frame {frame.index} has no image bytes")
                body = self._localize(
                    frame.image, options or pb.LocalizeOptions(), f"{stream_id}-{frame.index}", key, context, ended
                )
                sequence = session.add(body, frame.index, timestamp, odometry)
            except VlocError as exc:
                self._abort(context, exc)
            yield sequence_update(frame.index, body, sequence)

    @staticmethod
    def _read_ahead(request_iterator, context) -> queue.Queue:
        """Frames from the client into a small queue, on a thread of the stream's own: the
        handler can then wait for the next frame with a timeout. The bounded queue blocks the
        reader, so gRPC's flow control, not server memory, absorbs a client sending too fast."""
        frames: queue.Queue = queue.Queue(maxsize=SEQUENCE_QUEUE)

        def offer(item) -> bool:
            while context.is_active():
                try:
                    frames.put(item, timeout=1.0)
                    return True
                except queue.Full:
                    continue
            return False  # the call ended (aborted, cancelled): stop reading

        def read():
            try:
                for frame in request_iterator:
                    if not offer(frame):
                        return
            except grpc.RpcError:
                return  # the client went away; the handler's wait ends with the call
            offer(_END)

        threading.Thread(target=read, name="sequence-reader", daemon=True).start()
        return frames


def within_deadline(opts: LocalizeOptions, context) -> LocalizeOptions:
    """The options with a budget of at most what is left of the call's deadline: the budget is
    what bounds the cascade's stages, and an answer after the deadline reaches nobody. A call
    with (all but) nothing left is refused with DEADLINE_EXCEEDED before any work."""
    remaining = context.time_remaining()
    if remaining is None or remaining * 1000 >= opts.budget_ms:  # no deadline, or a later one
        return opts
    if remaining < MIN_REMAINING_S:
        REJECTED.labels("grpc", "deadline_exceeded").inc()
        raise DeadlineExceeded(
            "the call's deadline passed before its localization started; call again with a longer deadline"
        )
    return opts.model_copy(update={"budget_ms": max(1, int(remaining * 1000))})


def check_answered(body: dict) -> None:
    """No location because a stage the cascade needed failed: UNAVAILABLE, as REST answers 503,
    so that a client's retry policy sees an outage rather than an OK without an answer. (A
    sequence stream's frame keeps its ``failed`` update: the stream and its track go on.)"""
    failed = [s for s in body["stages"] if s["status"] == StageStatus.FAILED]
    if body.get("location") is None and failed:
        reasons = "; ".join(f"{s['stage']}: {s['reason']}" for s in failed)
        raise StageUnavailable(f"no answer, a stage the cascade needs failed ({reasons}); retry later")


def sequence_update(index: int, body: dict, sequence: dict) -> pb.LocationUpdate:
    update = pb.LocationUpdate(index=index, frame=response_to_proto(body), track_reason=sequence["track_reason"])
    if sequence["fused"]:
        update.fused.CopyFrom(location_to_proto(sequence["fused"]))
        update.agreeing_frames = sequence["fused"]["frames"]
    if sequence["track"]:
        update.track.CopyFrom(location_to_proto(sequence["track"]))
        update.relocalized = sequence["track"]["relocalized"]
        update.track_frames = sequence["track"]["frames"]
    return update


def public_grpc_server(
    cascade: Cascade, settings: Settings, default_map, port: int, auth: Auth | None = None, admission=None
) -> GrpcServer:
    """``auth``: the REST app's (``app.state.auth``), so both APIs share one key store and buckets;
    ``admission``: the REST app's (``app.state.admission``), so both share one in-flight limit."""
    tls = TlsFiles.from_settings(settings)  # TLS without client certificates: clients present API keys
    admission = admission or Admission("gateway", settings.max_in_flight, settings.max_queued)
    reply = settings.max_upload_bytes + MESSAGE_OVERHEAD_BYTES  # JSON and PNGs out
    server = GrpcServer(
        port,
        [SERVICE_NAME],
        settings.grpc_host,
        # threads beyond the admission limit and the open streams answer health checks and refusals
        server_threads(settings.grpc_workers, admission) + settings.max_sequence_streams,
        tls.server_credentials(client_auth=False) if tls else None,
        # a photo in, with room for one over the limit to get vloc's image_too_large, not gRPC's own refusal
        message_bytes=(
            upload_message_bytes(settings.max_upload_bytes),
            max(reply, image_message_bytes(settings.max_image_pixels) // 3),
        ),
    )
    add_servicer(LocalizationServicer(cascade, settings, default_map, auth, admission), server.server)
    return server


class StreamSlot:
    """One of the server's sequence-stream slots, given back once however many paths try."""

    def __init__(self, semaphore: threading.BoundedSemaphore):
        self._semaphore, self._lock, self._held = semaphore, threading.Lock(), True

    def release(self) -> None:
        with self._lock:
            if self._held:
                self._held = False
                self._semaphore.release()


@dataclass
class Unparsable:
    """A request whose bytes are not the message the method takes (its handler answers
    INVALID_ARGUMENT; gRPC's own deserialisation failure would be INTERNAL)."""

    reason: str


def _parse(message_type):
    def parse(data: bytes):
        try:
            return message_type.FromString(data)
        except DecodeError as exc:
            return Unparsable(f"the request is not a valid {message_type.DESCRIPTOR.full_name} message ({exc})")

    return parse


def add_servicer(servicer: LocalizationServicer, server) -> None:
    """``localization_pb2_grpc.add_LocalizationServicer_to_server``, with request parsing that
    reports malformed bytes to the handler instead of failing the call as INTERNAL."""
    handlers = {
        "Localize": grpc.unary_unary_rpc_method_handler(
            servicer.Localize,
            request_deserializer=_parse(pb.LocalizeRequest),
            response_serializer=pb.LocalizeResponse.SerializeToString,
        ),
        "LocalizeSequence": grpc.stream_stream_rpc_method_handler(
            servicer.LocalizeSequence,
            request_deserializer=_parse(pb.Frame),
            response_serializer=pb.LocationUpdate.SerializeToString,
        ),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)
