from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Prior(_message.Message):
    __slots__ = ("lat", "lon", "radius_m")
    LAT_FIELD_NUMBER: _ClassVar[int]
    LON_FIELD_NUMBER: _ClassVar[int]
    RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    lat: float
    lon: float
    radius_m: float
    def __init__(self, lat: _Optional[float] = ..., lon: _Optional[float] = ..., radius_m: _Optional[float] = ...) -> None: ...

class Intrinsics(_message.Message):
    __slots__ = ("model", "width", "height", "params")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    model: str
    width: int
    height: int
    params: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, model: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., params: _Optional[_Iterable[float]] = ...) -> None: ...

class LocalizeOptions(_message.Message):
    __slots__ = ("map", "until", "budget_ms", "top_k", "top_cells", "prior", "intrinsics", "matches_png", "rerank_k", "init_pose", "query_processing")
    MAP_FIELD_NUMBER: _ClassVar[int]
    UNTIL_FIELD_NUMBER: _ClassVar[int]
    BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    TOP_K_FIELD_NUMBER: _ClassVar[int]
    TOP_CELLS_FIELD_NUMBER: _ClassVar[int]
    PRIOR_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    MATCHES_PNG_FIELD_NUMBER: _ClassVar[int]
    RERANK_K_FIELD_NUMBER: _ClassVar[int]
    INIT_POSE_FIELD_NUMBER: _ClassVar[int]
    QUERY_PROCESSING_FIELD_NUMBER: _ClassVar[int]
    map: str
    until: str
    budget_ms: int
    top_k: int
    top_cells: int
    prior: Prior
    intrinsics: Intrinsics
    matches_png: bool
    rerank_k: int
    init_pose: _containers.RepeatedScalarFieldContainer[float]
    query_processing: str
    def __init__(self, map: _Optional[str] = ..., until: _Optional[str] = ..., budget_ms: _Optional[int] = ..., top_k: _Optional[int] = ..., top_cells: _Optional[int] = ..., prior: _Optional[_Union[Prior, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., matches_png: _Optional[bool] = ..., rerank_k: _Optional[int] = ..., init_pose: _Optional[_Iterable[float]] = ..., query_processing: _Optional[str] = ...) -> None: ...

class LocalizeRequest(_message.Message):
    __slots__ = ("image", "options", "request_id")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    options: LocalizeOptions
    request_id: str
    def __init__(self, image: _Optional[bytes] = ..., options: _Optional[_Union[LocalizeOptions, _Mapping]] = ..., request_id: _Optional[str] = ...) -> None: ...

class UTM(_message.Message):
    __slots__ = ("east", "north", "zone", "letter")
    EAST_FIELD_NUMBER: _ClassVar[int]
    NORTH_FIELD_NUMBER: _ClassVar[int]
    ZONE_FIELD_NUMBER: _ClassVar[int]
    LETTER_FIELD_NUMBER: _ClassVar[int]
    east: float
    north: float
    zone: int
    letter: str
    def __init__(self, east: _Optional[float] = ..., north: _Optional[float] = ..., zone: _Optional[int] = ..., letter: _Optional[str] = ...) -> None: ...

class Location(_message.Message):
    __slots__ = ("lat", "lon", "height", "utm", "accuracy_m", "confidence", "stage")
    LAT_FIELD_NUMBER: _ClassVar[int]
    LON_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    UTM_FIELD_NUMBER: _ClassVar[int]
    ACCURACY_M_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    lat: float
    lon: float
    height: float
    utm: UTM
    accuracy_m: float
    confidence: float
    stage: str
    def __init__(self, lat: _Optional[float] = ..., lon: _Optional[float] = ..., height: _Optional[float] = ..., utm: _Optional[_Union[UTM, _Mapping]] = ..., accuracy_m: _Optional[float] = ..., confidence: _Optional[float] = ..., stage: _Optional[str] = ...) -> None: ...

class CameraPose(_message.Message):
    __slots__ = ("frame", "position", "quaternion_wxyz", "world_qvec", "world_tvec", "lat", "lon", "height", "heading_deg", "score", "steps", "method", "status", "orientation_accuracy_deg", "enu_quaternion_wxyz")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    QUATERNION_WXYZ_FIELD_NUMBER: _ClassVar[int]
    WORLD_QVEC_FIELD_NUMBER: _ClassVar[int]
    WORLD_TVEC_FIELD_NUMBER: _ClassVar[int]
    LAT_FIELD_NUMBER: _ClassVar[int]
    LON_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    HEADING_DEG_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_ACCURACY_DEG_FIELD_NUMBER: _ClassVar[int]
    ENU_QUATERNION_WXYZ_FIELD_NUMBER: _ClassVar[int]
    frame: str
    position: _containers.RepeatedScalarFieldContainer[float]
    quaternion_wxyz: _containers.RepeatedScalarFieldContainer[float]
    world_qvec: _containers.RepeatedScalarFieldContainer[float]
    world_tvec: _containers.RepeatedScalarFieldContainer[float]
    lat: float
    lon: float
    height: float
    heading_deg: float
    score: float
    steps: int
    method: str
    status: str
    orientation_accuracy_deg: float
    enu_quaternion_wxyz: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, frame: _Optional[str] = ..., position: _Optional[_Iterable[float]] = ..., quaternion_wxyz: _Optional[_Iterable[float]] = ..., world_qvec: _Optional[_Iterable[float]] = ..., world_tvec: _Optional[_Iterable[float]] = ..., lat: _Optional[float] = ..., lon: _Optional[float] = ..., height: _Optional[float] = ..., heading_deg: _Optional[float] = ..., score: _Optional[float] = ..., steps: _Optional[int] = ..., method: _Optional[str] = ..., status: _Optional[str] = ..., orientation_accuracy_deg: _Optional[float] = ..., enu_quaternion_wxyz: _Optional[_Iterable[float]] = ...) -> None: ...

class Candidate(_message.Message):
    __slots__ = ("image_id", "path", "lat", "lon", "score", "inliers", "distance_to_prior_m", "thumbnail")
    IMAGE_ID_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    LAT_FIELD_NUMBER: _ClassVar[int]
    LON_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_TO_PRIOR_M_FIELD_NUMBER: _ClassVar[int]
    THUMBNAIL_FIELD_NUMBER: _ClassVar[int]
    image_id: int
    path: str
    lat: float
    lon: float
    score: float
    inliers: int
    distance_to_prior_m: float
    thumbnail: str
    def __init__(self, image_id: _Optional[int] = ..., path: _Optional[str] = ..., lat: _Optional[float] = ..., lon: _Optional[float] = ..., score: _Optional[float] = ..., inliers: _Optional[int] = ..., distance_to_prior_m: _Optional[float] = ..., thumbnail: _Optional[str] = ...) -> None: ...

class StageReport(_message.Message):
    __slots__ = ("stage", "status", "confidence", "ms", "reason", "detail_json")
    STAGE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    MS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    DETAIL_JSON_FIELD_NUMBER: _ClassVar[int]
    stage: str
    status: str
    confidence: float
    ms: float
    reason: str
    detail_json: str
    def __init__(self, stage: _Optional[str] = ..., status: _Optional[str] = ..., confidence: _Optional[float] = ..., ms: _Optional[float] = ..., reason: _Optional[str] = ..., detail_json: _Optional[str] = ...) -> None: ...

class MapVersion(_message.Message):
    __slots__ = ("name", "version")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ...) -> None: ...

class LocalizeResponse(_message.Message):
    __slots__ = ("request_id", "status", "location", "pose", "candidates", "stages", "timings_ms", "map", "images")
    class TimingsMsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    class ImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: bytes
        def __init__(self, key: _Optional[str] = ..., value: _Optional[bytes] = ...) -> None: ...
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    LOCATION_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    STAGES_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_MS_FIELD_NUMBER: _ClassVar[int]
    MAP_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    status: str
    location: Location
    pose: CameraPose
    candidates: _containers.RepeatedCompositeFieldContainer[Candidate]
    stages: _containers.RepeatedCompositeFieldContainer[StageReport]
    timings_ms: _containers.ScalarMap[str, float]
    map: MapVersion
    images: _containers.ScalarMap[str, bytes]
    def __init__(self, request_id: _Optional[str] = ..., status: _Optional[str] = ..., location: _Optional[_Union[Location, _Mapping]] = ..., pose: _Optional[_Union[CameraPose, _Mapping]] = ..., candidates: _Optional[_Iterable[_Union[Candidate, _Mapping]]] = ..., stages: _Optional[_Iterable[_Union[StageReport, _Mapping]]] = ..., timings_ms: _Optional[_Mapping[str, float]] = ..., map: _Optional[_Union[MapVersion, _Mapping]] = ..., images: _Optional[_Mapping[str, bytes]] = ...) -> None: ...

class Odometry(_message.Message):
    __slots__ = ("distance_m",)
    DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    distance_m: float
    def __init__(self, distance_m: _Optional[float] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("image", "options", "index", "timestamp_s", "odometry")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_S_FIELD_NUMBER: _ClassVar[int]
    ODOMETRY_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    options: LocalizeOptions
    index: int
    timestamp_s: float
    odometry: Odometry
    def __init__(self, image: _Optional[bytes] = ..., options: _Optional[_Union[LocalizeOptions, _Mapping]] = ..., index: _Optional[int] = ..., timestamp_s: _Optional[float] = ..., odometry: _Optional[_Union[Odometry, _Mapping]] = ...) -> None: ...

class LocationUpdate(_message.Message):
    __slots__ = ("index", "frame", "fused", "agreeing_frames", "track", "relocalized", "track_frames", "track_reason")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    FUSED_FIELD_NUMBER: _ClassVar[int]
    AGREEING_FRAMES_FIELD_NUMBER: _ClassVar[int]
    TRACK_FIELD_NUMBER: _ClassVar[int]
    RELOCALIZED_FIELD_NUMBER: _ClassVar[int]
    TRACK_FRAMES_FIELD_NUMBER: _ClassVar[int]
    TRACK_REASON_FIELD_NUMBER: _ClassVar[int]
    index: int
    frame: LocalizeResponse
    fused: Location
    agreeing_frames: int
    track: Location
    relocalized: bool
    track_frames: int
    track_reason: str
    def __init__(self, index: _Optional[int] = ..., frame: _Optional[_Union[LocalizeResponse, _Mapping]] = ..., fused: _Optional[_Union[Location, _Mapping]] = ..., agreeing_frames: _Optional[int] = ..., track: _Optional[_Union[Location, _Mapping]] = ..., relocalized: _Optional[bool] = ..., track_frames: _Optional[int] = ..., track_reason: _Optional[str] = ...) -> None: ...
