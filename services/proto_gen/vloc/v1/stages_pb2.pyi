from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class MapRef(_message.Message):
    __slots__ = ("name", "version")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("encoded", "raw")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("rgb", "height", "width")
    RGB_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    rgb: bytes
    height: int
    width: int
    def __init__(self, rgb: _Optional[bytes] = ..., height: _Optional[int] = ..., width: _Optional[int] = ...) -> None: ...

class DescriptorVector(_message.Message):
    __slots__ = ("float32", "dim", "rows")
    FLOAT32_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    ROWS_FIELD_NUMBER: _ClassVar[int]
    float32: bytes
    dim: int
    rows: int
    def __init__(self, float32: _Optional[bytes] = ..., dim: _Optional[int] = ..., rows: _Optional[int] = ...) -> None: ...

class ExtractRequest(_message.Message):
    __slots__ = ("map", "image", "query_processing")
    MAP_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    QUERY_PROCESSING_FIELD_NUMBER: _ClassVar[int]
    map: MapRef
    image: Image
    query_processing: str
    def __init__(self, map: _Optional[_Union[MapRef, _Mapping]] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., query_processing: _Optional[str] = ...) -> None: ...

class ExtractResponse(_message.Message):
    __slots__ = ("descriptor",)
    DESCRIPTOR_FIELD_NUMBER: _ClassVar[int]
    descriptor: DescriptorVector
    def __init__(self, descriptor: _Optional[_Union[DescriptorVector, _Mapping]] = ...) -> None: ...

class SearchRequest(_message.Message):
    __slots__ = ("map", "descriptor", "k", "cells", "restrict_to_cells", "query_processing")
    MAP_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTOR_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    CELLS_FIELD_NUMBER: _ClassVar[int]
    RESTRICT_TO_CELLS_FIELD_NUMBER: _ClassVar[int]
    QUERY_PROCESSING_FIELD_NUMBER: _ClassVar[int]
    map: MapRef
    descriptor: DescriptorVector
    k: int
    cells: _containers.RepeatedScalarFieldContainer[int]
    restrict_to_cells: bool
    query_processing: str
    def __init__(self, map: _Optional[_Union[MapRef, _Mapping]] = ..., descriptor: _Optional[_Union[DescriptorVector, _Mapping]] = ..., k: _Optional[int] = ..., cells: _Optional[_Iterable[int]] = ..., restrict_to_cells: _Optional[bool] = ..., query_processing: _Optional[str] = ...) -> None: ...

class SearchResponse(_message.Message):
    __slots__ = ("ids", "similarities", "detail_json")
    IDS_FIELD_NUMBER: _ClassVar[int]
    SIMILARITIES_FIELD_NUMBER: _ClassVar[int]
    DETAIL_JSON_FIELD_NUMBER: _ClassVar[int]
    ids: _containers.RepeatedScalarFieldContainer[int]
    similarities: _containers.RepeatedScalarFieldContainer[float]
    detail_json: str
    def __init__(self, ids: _Optional[_Iterable[int]] = ..., similarities: _Optional[_Iterable[float]] = ..., detail_json: _Optional[str] = ...) -> None: ...

class ClassifyRequest(_message.Message):
    __slots__ = ("map", "descriptor", "n")
    MAP_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTOR_FIELD_NUMBER: _ClassVar[int]
    N_FIELD_NUMBER: _ClassVar[int]
    map: MapRef
    descriptor: DescriptorVector
    n: int
    def __init__(self, map: _Optional[_Union[MapRef, _Mapping]] = ..., descriptor: _Optional[_Union[DescriptorVector, _Mapping]] = ..., n: _Optional[int] = ...) -> None: ...

class LatLon(_message.Message):
    __slots__ = ("lat", "lon")
    LAT_FIELD_NUMBER: _ClassVar[int]
    LON_FIELD_NUMBER: _ClassVar[int]
    lat: float
    lon: float
    def __init__(self, lat: _Optional[float] = ..., lon: _Optional[float] = ...) -> None: ...

class ClassifyResponse(_message.Message):
    __slots__ = ("cell_ids", "probabilities", "centres", "confidence", "detail_json")
    CELL_IDS_FIELD_NUMBER: _ClassVar[int]
    PROBABILITIES_FIELD_NUMBER: _ClassVar[int]
    CENTRES_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    DETAIL_JSON_FIELD_NUMBER: _ClassVar[int]
    cell_ids: _containers.RepeatedScalarFieldContainer[int]
    probabilities: _containers.RepeatedScalarFieldContainer[float]
    centres: _containers.RepeatedCompositeFieldContainer[LatLon]
    confidence: float
    detail_json: str
    def __init__(self, cell_ids: _Optional[_Iterable[int]] = ..., probabilities: _Optional[_Iterable[float]] = ..., centres: _Optional[_Iterable[_Union[LatLon, _Mapping]]] = ..., confidence: _Optional[float] = ..., detail_json: _Optional[str] = ...) -> None: ...

class VerifyRequest(_message.Message):
    __slots__ = ("map", "image", "candidate_ids", "want_png")
    MAP_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    CANDIDATE_IDS_FIELD_NUMBER: _ClassVar[int]
    WANT_PNG_FIELD_NUMBER: _ClassVar[int]
    map: MapRef
    image: Image
    candidate_ids: _containers.RepeatedScalarFieldContainer[int]
    want_png: bool
    def __init__(self, map: _Optional[_Union[MapRef, _Mapping]] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., candidate_ids: _Optional[_Iterable[int]] = ..., want_png: _Optional[bool] = ...) -> None: ...

class Verified(_message.Message):
    __slots__ = ("image_id", "matches", "inliers", "verified")
    IMAGE_ID_FIELD_NUMBER: _ClassVar[int]
    MATCHES_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    VERIFIED_FIELD_NUMBER: _ClassVar[int]
    image_id: int
    matches: int
    inliers: int
    verified: bool
    def __init__(self, image_id: _Optional[int] = ..., matches: _Optional[int] = ..., inliers: _Optional[int] = ..., verified: _Optional[bool] = ...) -> None: ...

class VerifyResponse(_message.Message):
    __slots__ = ("candidates", "confidence", "detail_json", "matches_png")
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    DETAIL_JSON_FIELD_NUMBER: _ClassVar[int]
    MATCHES_PNG_FIELD_NUMBER: _ClassVar[int]
    candidates: _containers.RepeatedCompositeFieldContainer[Verified]
    confidence: float
    detail_json: str
    matches_png: bytes
    def __init__(self, candidates: _Optional[_Iterable[_Union[Verified, _Mapping]]] = ..., confidence: _Optional[float] = ..., detail_json: _Optional[str] = ..., matches_png: _Optional[bytes] = ...) -> None: ...

class PoseRequest(_message.Message):
    __slots__ = ("map", "image", "init_image_id", "init_pose", "intrinsics_json", "budget_s", "want_png", "candidate_ids")
    MAP_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    INIT_IMAGE_ID_FIELD_NUMBER: _ClassVar[int]
    INIT_POSE_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_JSON_FIELD_NUMBER: _ClassVar[int]
    BUDGET_S_FIELD_NUMBER: _ClassVar[int]
    WANT_PNG_FIELD_NUMBER: _ClassVar[int]
    CANDIDATE_IDS_FIELD_NUMBER: _ClassVar[int]
    map: MapRef
    image: Image
    init_image_id: int
    init_pose: _containers.RepeatedScalarFieldContainer[float]
    intrinsics_json: str
    budget_s: float
    want_png: bool
    candidate_ids: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, map: _Optional[_Union[MapRef, _Mapping]] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., init_image_id: _Optional[int] = ..., init_pose: _Optional[_Iterable[float]] = ..., intrinsics_json: _Optional[str] = ..., budget_s: _Optional[float] = ..., want_png: _Optional[bool] = ..., candidate_ids: _Optional[_Iterable[int]] = ...) -> None: ...

class PoseResponse(_message.Message):
    __slots__ = ("qvec", "tvec", "score", "steps", "status", "confidence", "detail_json", "render_png")
    QVEC_FIELD_NUMBER: _ClassVar[int]
    TVEC_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    DETAIL_JSON_FIELD_NUMBER: _ClassVar[int]
    RENDER_PNG_FIELD_NUMBER: _ClassVar[int]
    qvec: _containers.RepeatedScalarFieldContainer[float]
    tvec: _containers.RepeatedScalarFieldContainer[float]
    score: float
    steps: int
    status: str
    confidence: float
    detail_json: str
    render_png: bytes
    def __init__(self, qvec: _Optional[_Iterable[float]] = ..., tvec: _Optional[_Iterable[float]] = ..., score: _Optional[float] = ..., steps: _Optional[int] = ..., status: _Optional[str] = ..., confidence: _Optional[float] = ..., detail_json: _Optional[str] = ..., render_png: _Optional[bytes] = ...) -> None: ...
