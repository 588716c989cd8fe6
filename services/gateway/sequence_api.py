"""REST ``POST /localize/sequence``: several frames in order in one multipart request, or one
frame at a time in a session; each frame is localized by the cascade exactly as
``POST /localize`` does, and the answer carries, per frame, that answer with the track and the
fused location of :mod:`services.gateway.sequence`, plus the sequence's latest track.

A request without ``session`` is a sequence of its own. ``session=new`` starts a session the
server keeps (its id is in the answer); later requests send ``session=<id>`` and continue its
track. A session that receives nothing for ``sequence_idle_s`` is forgotten (404 after).
The whole request obeys the upload limit; at most ``MAX_SEQUENCE_UPLOAD_FRAMES`` images each.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid

from fastapi import Depends, FastAPI, File, Form, Request, Response, UploadFile

from services.common import metrics
from services.common.admission import Admission, Overloaded
from services.common.config import Settings
from services.common.errors import InvalidSequence, MapNotFound, NotFound, SequenceTooLong, VlocError
from services.contracts.options import MAX_SEQUENCE_UPLOAD_FRAMES, LocalizeOptions, json_depth
from services.gateway.auth import Auth, request_key
from services.gateway.cascade import Cascade, TimedPhoto
from services.gateway.disconnect import watching_disconnect
from services.gateway.schemas import ErrorOut, refuse_undeclared_inputs
from services.gateway.sequence import SequenceSession, TrackMaps

NEW_SESSION = "new"
CLIENT_CLOSED_REQUEST = 499  # nginx's status for a request whose client left before its answer

log = logging.getLogger("vloc.gateway")


class Sessions:
    """Sessions by id, each with its own lock (a session's frames are localized one at a time),
    forgotten after ``idle_s`` without a frame."""

    def __init__(self, maps: TrackMaps, idle_s: float, max_frames: int, max_sessions: int):
        self.maps, self.idle_s, self.max_frames, self.max_sessions = maps, idle_s, max_frames, max_sessions
        self._lock = threading.Lock()
        self._sessions: dict[str, tuple[SequenceSession, threading.Lock, list[float]]] = {}

    def open(self, session_id: str | None):
        """``(id, session, lock, last_seen)``: a fresh unnamed one, a new kept one, or a kept one
        by id; ``last_seen[0]`` is the monotonic time of its latest frame."""
        now = time.monotonic()
        with self._lock:
            for key in [k for k, (_, _, seen) in self._sessions.items() if now - seen[0] > self.idle_s]:
                del self._sessions[key]
            if session_id is None:
                return None, SequenceSession(self.maps, self.max_frames), threading.Lock(), [now]
            if session_id == NEW_SESSION:
                if len(self._sessions) >= self.max_sessions:
                    raise Overloaded(
                        f"{self.max_sessions} sequence sessions are kept, this server's limit "
                        f"(VLOC_MAX_SEQUENCE_SESSIONS); one is forgotten {self.idle_s:g} s after its last frame: "
                        "retry then, or send the frames in one request without a session",
                        retry_after_s=self.idle_s,
                    )
                session_id = uuid.uuid4().hex
                self._sessions[session_id] = (SequenceSession(self.maps, self.max_frames), threading.Lock(), [now])
            if session_id not in self._sessions:
                raise NotFound(
                    f"no sequence session '{session_id}' (sessions are forgotten after {self.idle_s:g} s "
                    f"without a frame); start one with session={NEW_SESSION}"
                )
            session, lock, seen = self._sessions[session_id]
            seen[0] = now
            return session_id, session, lock, seen


def _floats(name: str, text: str | None, count: int) -> list[float | None]:
    """A JSON array of numbers (or nulls), one per image."""
    if text is None:
        return [None] * count
    limit = 64 * (count + 1)  # a number is a few dozen characters at most
    if len(text) > limit:
        raise InvalidSequence(f"{name} is {len(text)} characters; one number per image ({count}) needs at most {limit}")
    if json_depth(text) > 1:  # a flat array; json.loads would recurse once per level of [[[...]]]
        raise InvalidSequence(f"{name} must be a flat JSON array of numbers, one per image ({count})")
    try:
        values = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidSequence(f"{name} must be a JSON array of numbers, one per image ({exc})") from None
    if not isinstance(values, list) or len(values) != count:
        raise InvalidSequence(f"{name} must be a JSON array with one number per image ({count})")
    for v in values:
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
            raise InvalidSequence(f"{name} holds {v!r}: numbers (or null) only")
    return [None if v is None else float(v) for v in values]


def install_sequence_routes(
    app: FastAPI, settings: Settings, cascade: Cascade, auth: Auth, admission: Admission, default_map, to_body
) -> None:
    """``to_body(result)``: the app's validated JSON body of one cascade answer."""
    sessions = Sessions(
        TrackMaps(cascade.registry),
        settings.sequence_idle_s,
        settings.max_sequence_frames,
        settings.max_sequence_sessions,
    )
    app.state.sequence_sessions = sessions

    # the decoded frames a request keeps from its check to its localization: the first ones, as
    # many bytes as one photo of the largest size (what POST /localize holds), not 32 of them
    # (gigabytes); at most two such photos are held at once, the kept and the one being decoded
    kept_bytes = 3 * settings.max_image_pixels

    def decode(data: bytes) -> TimedPhoto:
        return TimedPhoto.decode(data, settings.max_upload_bytes, settings.max_image_pixels)

    def localize_frame(
        data: bytes, photo: TimedPhoto | None, opts: LocalizeOptions, request_id: str, gone: threading.Event
    ) -> dict:
        """One frame as ``POST /localize`` localizes a photo, under the same in-flight limit and
        counted as one localization, as a gRPC sequence's frames are; ``photo``: the frame decoded
        by the check, or None where it was not kept; ``gone``: set when the client has left."""
        start = time.perf_counter()
        with admission.slot(opts.budget_ms / 1000, "rest"):
            result = cascade.localize_decoded(photo or decode(data), opts, request_id, gone)
        metrics.LOCALIZE_SECONDS.labels("rest", result.status).observe(time.perf_counter() - start)
        return to_body(result)

    @app.post(
        "/localize/sequence",
        summary="localize several frames in order (or continue a session): an answer per frame and the track",
        description=(
            "Each frame is localized as by /localize; `track` is the tracking filter's answer over the "
            "frames so far. Unlike the stages' confidences, the track's is the filter's own belief, "
            "not calibrated on held-out data: with odometry it held on the fixtures measured, without "
            "it, across a season change, it overstated (docs/sequences.md)."
        ),
        dependencies=[Depends(refuse_undeclared_inputs)],
        responses={
            400: {"model": ErrorOut},
            404: {"model": ErrorOut},
            413: {"model": ErrorOut},
            422: {"model": ErrorOut},
            429: {"model": ErrorOut},
        },
    )
    def localize_sequence(
        request: Request,
        images: list[UploadFile] = File(..., description="the frames, in the order they were taken"),
        options: str | None = Form(None, description="JSON object of /localize options, for every frame"),
        session: str | None = Form(None, description=f"'{NEW_SESSION}' to start a kept session, or its id"),
        timestamps_s: str | None = Form(None, description="JSON array: each frame's capture time in seconds"),
        odometry_m: str | None = Form(
            None, description="JSON array: distance travelled since the previous frame (metres; null: none)"
        ),
        first_index: int = Form(0, ge=0, description="the first frame's index (a session's must keep growing)"),
    ):
        if len(images) > MAX_SEQUENCE_UPLOAD_FRAMES:
            raise SequenceTooLong(
                f"{len(images)} images in one request; at most {MAX_SEQUENCE_UPLOAD_FRAMES}: send the rest in "
                f"further requests of a session (session={NEW_SESSION})",
                limit=MAX_SEQUENCE_UPLOAD_FRAMES,
            )
        stamps = _floats("timestamps_s", timestamps_s, len(images))
        odometry = _floats("odometry_m", odometry_m, len(images))
        opts = LocalizeOptions.from_json(options) if options else LocalizeOptions()
        if "budget_ms" not in opts.model_fields_set:
            opts = opts.model_copy(update={"budget_ms": settings.default_budget_ms})
        name = opts.map or default_map()
        if not name:
            raise MapNotFound(f"name a map in options.map; {cascade.registry.available()}")
        key = request_key(request)
        auth.authorize(key, name)
        opts = opts.model_copy(update={"map": name})
        session_id, sequence, lock, last_seen = sessions.open(session)
        indices = [first_index + offset for offset in range(len(images))]
        frames = []
        with lock, watching_disconnect(request) as gone:
            # what can refuse a frame is checked for all of them before the first is localized:
            # a refusal at frame 3 used to come after frames 1 and 2 had advanced the session,
            # their answers lost, and their re-send refused as out of order
            sequence.check_frames(indices, stamps, odometry)
            uploads = [upload.file.read(settings.max_upload_bytes + 1) for upload in images]
            # decoded here to be refused now; the first ones kept for their localization while they
            # fit in kept_bytes, the rest decoded again then (only a prefix: a small frame kept
            # past a large one would still be held while the large one is decoded again)
            photos: list[TimedPhoto | None] = []
            held, keeping = 0, True
            for index, data in zip(indices, uploads):
                try:
                    photo = decode(data)
                except VlocError as exc:
                    where = f"frame {index}: "
                    exc.message = f"{where}{exc.message}; no frame of this request was localized"
                    exc.operator_message = where + exc.operator_message
                    raise
                size = photo.image.rgb.nbytes
                keeping = keeping and held + size <= kept_bytes
                if keeping:
                    held += size
                photos.append(photo if keeping else None)
                del photo  # one not kept is not held while the next frame is decoded
            if key is not None and len(images) > key.burst:
                raise SequenceTooLong(
                    f"{len(images)} frames in one request, one request each of key {key.id}'s burst of "
                    f"{key.burst}: send at most {key.burst} frames a request (a session continues the track)",
                    limit=key.burst,
                )
            if len(images) > 1:
                auth.charge(key, cost=len(images) - 1)  # one token per localization; the middleware charged one
            for offset, (index, data, stamp, moved) in enumerate(zip(indices, uploads, stamps, odometry)):
                if gone.is_set():
                    break
                last_seen[0] = time.monotonic()  # idle means no frame, not a long request
                photo, photos[offset] = photos[offset], None  # released once localized
                try:
                    body = localize_frame(data, photo, opts, f"{request.state.request_id}-{index}", gone)
                except VlocError as exc:  # overloaded, a stage down: what was answered is kept
                    if frames:
                        exc.message = (
                            f"frame {index}: {exc.message}; frames {indices[0]}-{index - 1} were localized "
                            f"(detail.frames) and the sequence goes on from them: send frame {index} again"
                        )
                        exc.detail["frames"] = frames
                    raise
                if gone.is_set():  # an answer cut short is not the frame's: the track does not take it
                    break
                frames.append({"index": index, "answer": body, **sequence.add(body, index, stamp, moved)})
        if gone.is_set():
            log.info(
                "the client went away after %d of its %d frames: the rest not localized%s",
                len(frames),
                len(images),
                f"; session {session_id} goes on from frame {frames[-1]['index']}" if session_id and frames else "",
                extra={"request_id": request.state.request_id},
            )
            return Response(status_code=CLIENT_CLOSED_REQUEST)  # nobody reads it
        last = frames[-1]
        return {
            "session": session_id,
            "frames": frames,
            "track": last["track"],
            "fused": last["fused"],
            "track_reason": last["track_reason"],
        }
