"""Errors that reach a user carry a stable machine code, an HTTP status and a sentence a person
can act on. Transports (REST, gRPC, CLI) translate them; algorithm code only raises them."""

from __future__ import annotations


class VlocError(Exception):
    """Base class. ``code`` is stable (clients switch on it); ``message`` says what to do."""

    code = "internal"
    http_status = 500
    grpc_status = "INTERNAL"

    def __init__(self, message: str, **detail):
        super().__init__(message)
        self.message = message
        self.detail = detail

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
