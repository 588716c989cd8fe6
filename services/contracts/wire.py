"""The contract values as protobuf messages (``proto/vloc/v1/stages.proto``): what a stage's
gRPC server and the gateway's gRPC client both encode and decode, so each is written once."""

from __future__ import annotations

import json

import numpy as np

from services.common.config import Settings
from services.common.errors import InvalidImage, InvalidInput, InvalidOption
from services.common.images import decode_image
from services.contracts.query_processing import DEFAULT_QUERY_PROCESSING, QueryProcessing
from services.contracts.stages import MapRef
from services.proto_gen.vloc.v1 import stages_pb2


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
    """A ``(D,)`` vector, or ``(rows, D)`` rows (a query's crops)."""
    vector = np.ascontiguousarray(vector, dtype="<f4")
    rows = len(vector) if vector.ndim == 2 else 0
    return stages_pb2.DescriptorVector(float32=vector.tobytes(), dim=vector.shape[-1], rows=rows)


def vector_from_proto(message: stages_pb2.DescriptorVector) -> np.ndarray:
    rows = max(message.rows, 1)
    if message.dim == 0 or len(message.float32) != 4 * message.dim * rows:
        raise InvalidInput(
            f"descriptor of {len(message.float32)} bytes does not hold {rows} x {message.dim} float32 values"
        )
    vector = np.frombuffer(message.float32, "<f4").astype(np.float32)
    return vector.reshape(rows, message.dim) if message.rows else vector


def processing_from_proto(name: str) -> QueryProcessing:
    """A stage request's ``query_processing`` (empty: the default), or InvalidOption naming the choices."""
    try:
        return QueryProcessing(name or DEFAULT_QUERY_PROCESSING)
    except ValueError:
        raise InvalidOption(f"unknown query_processing '{name}'; choose from {', '.join(QueryProcessing)}") from None


def detail_to_json(detail: dict) -> str:
    return json.dumps(detail) if detail else ""


def detail_from_json(text: str) -> dict:
    return json.loads(text) if text else {}
