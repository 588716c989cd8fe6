"""Errors that reach a user carry a stable machine code, an HTTP status and a sentence a person
can act on. Transports (REST, gRPC, CLI) translate them; algorithm code only raises them."""

from __future__ import annotations

import math
import os
import re
import reprlib

# A message travels in a gRPC header (grpc-message): past gRPC's 8 KB metadata soft limit a call
# may be refused with RESOURCE_EXHAUSTED instead of answered, and no person reads 10 KB of it.
MAX_MESSAGE_CHARS = 1000
_quote = reprlib.Repr()
_quote.maxstring = 80


def quoted(value: object) -> str:
    """``repr`` of a caller's value with its middle elided past 80 characters, for messages."""
    return _quote.repr(value)


def validation_message(error: dict) -> str:
    """One pydantic validation error's sentence: a validator's own words without the
    "Value error, " pydantic puts in front of them, else pydantic's message."""
    return str(error["ctx"]["error"]) if error["type"] == "value_error" else error["msg"]


# an absolute path of two or more components, not part of a URL ("redis://h:p/0") but for a unix
# socket's ("unix:///run/redis.sock"), nor of a relative one ("city/v2")
_ABSOLUTE_PATH = re.compile(r"(?:(?<=unix://)|(?<![\w.:/~-]))/(?:[^\s/'\"`(),;:]+/)+[^\s/'\"`(),;:]*")


def _cut_server_path(match: re.Match) -> str:
    path = match.group(0)
    # a path under a folder of this machine's root (/srv, /home, /tmp ...) is the server's; one
    # that is not ("/localize/sequence", "/v1/localize") is a route, kept as written
    if not os.path.isdir("/" + path[1:].partition("/")[0]):
        return path
    return path.rstrip("/").rpartition("/")[2] or "/"


def without_paths(text: str) -> str:
    """``text`` with each of this server's absolute paths in it cut to its last component: what
    a client may be told of a message written for the server's operator (an ``OSError``'s, a
    library's) without learning the server's layout."""
    return _ABSOLUTE_PATH.sub(_cut_server_path, text)


def bounded(message: str) -> str:
    """``message`` cut to MAX_MESSAGE_CHARS, saying how much was left out."""
    if len(message) <= MAX_MESSAGE_CHARS:
        return message
    return message[:MAX_MESSAGE_CHARS] + f" ... ({len(message) - MAX_MESSAGE_CHARS} more characters)"


class VlocError(Exception):
    """Base class. ``code`` is stable (clients switch on it); ``message`` says what to do, and is
    what every transport sends (REST, gRPC, a stage's reason in an answer).

    ``message`` names no server path: a client learns maps by name and version, never where the
    server keeps them. What only the operator needs (the maps directory, a file's path) is
    ``server_detail``, in :attr:`operator_message` (the message and it): the server logs that
    beside its answer and the CLI prints it, so each message is written once. A server fault
    (5xx) whose message still holds an absolute path (one written from an ``OSError``, a
    library's words) is sent with each path cut to its last component, the whole message kept
    for the operator."""

    code = "internal"
    http_status = 500
    grpc_status = "INTERNAL"

    def __init__(self, message: str, *, server_detail: str | None = None, **detail):
        operator = message if server_detail is None else f"{message} [{server_detail}]"
        if self.http_status >= 500:
            message = without_paths(message)
        message = bounded(message)
        super().__init__(message)
        self.message = message
        # the message with what only the server's operator is told: the CLI prints it, servers log it
        self.operator_message = bounded(operator)
        # whether the operator is told more than the client (then the server logs it); kept from
        # here, as a transport that prefixes ``message`` (a sequence's "frame 3: ") adds no detail
        self.has_server_detail = self.operator_message != message
        self.detail = detail

    def headers(self) -> dict[str, str]:
        """Response headers this error sets (REST); gRPC sends them as trailing metadata."""
        return {}

    def to_dict(self) -> dict:
        out = {"code": self.code, "message": self.message}
        if self.detail:
            out["detail"] = self.detail
        return out


class InvalidInput(VlocError):
    code = "invalid_input"
    http_status = 400
    grpc_status = "INVALID_ARGUMENT"


class InvalidImage(InvalidInput):
    code = "invalid_image"


class ImageTooLarge(InvalidInput):
    code = "image_too_large"
    http_status = 413


class InvalidOption(InvalidInput):
    code = "invalid_option"
    http_status = 422


class NotFound(VlocError):
    code = "not_found"
    http_status = 404
    grpc_status = "NOT_FOUND"


class MapNotFound(NotFound):
    code = "map_not_found"


class MapFormatError(VlocError):
    """A map on disk is incomplete, corrupt or of an unsupported format version."""

    code = "map_invalid"
    http_status = 500
    grpc_status = "FAILED_PRECONDITION"


class ModelWeightsError(VlocError):
    """Weights a model needs are missing or do not match its architecture."""

    code = "model_weights"
    http_status = 500
    grpc_status = "FAILED_PRECONDITION"


class DatasetError(VlocError):
    code = "dataset_invalid"
    http_status = 400
    grpc_status = "INVALID_ARGUMENT"


class StageUnavailable(VlocError):
    """A stage service cannot be reached or answered too late; the cascade degrades."""

    code = "stage_unavailable"
    http_status = 503
    grpc_status = "UNAVAILABLE"


class Unauthenticated(VlocError):
    """No API key, or one this server does not know (or that was revoked)."""

    code = "unauthenticated"
    http_status = 401
    grpc_status = "UNAUTHENTICATED"

    def headers(self) -> dict[str, str]:
        return {"WWW-Authenticate": 'Bearer realm="vloc"'}


class PermissionDenied(VlocError):
    """A valid key asked for something outside its scope (a map it is not granted)."""

    code = "permission_denied"
    http_status = 403
    grpc_status = "PERMISSION_DENIED"


class RateLimited(VlocError):
    """A key over its rate or its daily quota; ``retry_after_s`` says when a request would pass."""

    code = "rate_limited"
    http_status = 429
    grpc_status = "RESOURCE_EXHAUSTED"

    def __init__(self, message: str, retry_after_s: float, **detail):
        # whole seconds, rounded up: a client that waits that long finds a token
        self.retry_after_s = max(1, math.ceil(retry_after_s - 1e-9))
        super().__init__(message, retry_after_s=self.retry_after_s, **detail)

    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}


class InvalidSequence(InvalidInput):
    """A frame of a sequence that breaks its rules (out of order, bad odometry)."""

    code = "invalid_sequence"
    http_status = 422


class SequenceTooLong(InvalidInput):
    code = "sequence_too_long"
    http_status = 413
    grpc_status = "OUT_OF_RANGE"


class BuildInProgress(VlocError):
    """The same build (same source, options and images) is running in another process: the two
    would share, and the first to publish delete, one work directory of saved chunks."""

    code = "build_in_progress"
    http_status = 409
    grpc_status = "ALREADY_EXISTS"


class DeadlineExceeded(VlocError):
    """The caller's deadline has passed (or all but passed) before the work began: nobody would
    read its answer."""

    code = "deadline_exceeded"
    http_status = 504
    grpc_status = "DEADLINE_EXCEEDED"


class StreamStalled(VlocError):
    """A stream that sent no frame for too long: it is closed so it holds no server thread."""

    code = "stream_stalled"
    http_status = 408
    grpc_status = "DEADLINE_EXCEEDED"
