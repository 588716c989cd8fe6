"""The options of one localization request: the single owner of their names, defaults and
bounds. REST query parameters, the REST ``options`` JSON part and the gRPC ``LocalizeOptions``
message are all validated by :class:`LocalizeOptions`; the cascade reads the same object.

Every number is finite and bounded here, before any stage sees it: a NaN focal length or a
1e308 translation would otherwise reach the renderer, and the response, as inf/NaN.
"""

from __future__ import annotations

import json

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from services.common.errors import InvalidOption, validation_message
from services.common.geometry import CAMERA_MODELS as CAMERA_PARAMS
from services.common.geometry import TWO_FOCAL_MODELS
from services.common.mapstore import NAME_RE, check_map_name
from services.contracts.query_processing import DEFAULT_QUERY_PROCESSING, QueryProcessing
from services.contracts.stages import Stage

# COLMAP camera model -> number of parameters (focal length(s), principal point, distortion)
CAMERA_MODELS = {model: len(params) for model, params in CAMERA_PARAMS.items()}  # parameters per model

# the `options` part of a request is a few hundred bytes; a bound on its size and nesting keeps
# the JSON parser's work (and its recursion) small whatever a client sends
MAX_OPTIONS_BYTES = 16 * 1024
MAX_OPTIONS_DEPTH = 8
MAX_IMAGE_SIDE = 100_000
MAX_FOCAL_PX = 1e6
MIN_FOCAL_PX = 1.0  # below a pixel the field of view is ~180 degrees: no pinhole camera
MAX_DISTORTION = 10.0
MAX_TRANSLATION_M = 1e7
# a quaternion is normalised before use: its components are bounded (their squares stay finite)
# and at least one must be clear of zero (its norm stays clear of underflow)
MAX_QUATERNION = 1e6
MIN_QUATERNION = 1e-6
MAX_PRIOR_RADIUS_M = 100_000
MAX_BUDGET_MS = 600_000
MAX_TOP_K = 100
MAX_TOP_CELLS = 10_000
DEFAULT_BUDGET_MS = 10_000
DEFAULT_TOP_K = 10
# sequences (services/gateway/sequence.py): images one POST /localize/sequence may carry, the
# largest odometry step believed between two frames (frames per stream: Settings)
MAX_SEQUENCE_UPLOAD_FRAMES = 32
MAX_ODOMETRY_M = 1_000.0

STRICT_NUMBERS = ConfigDict(allow_inf_nan=False, extra="forbid")


def _number(low: float, high: float, exclusive_low: bool = False) -> dict:
    return {"type": "number", "exclusiveMinimum" if exclusive_low else "minimum": low, "maximum": high}


def _intrinsics_schema(schema: dict) -> None:
    """The JSON schema states what :meth:`Intrinsics.plausible_params` checks: the model names
    and, per model, how many params and each one's bounds (so a schema-valid camera is accepted)."""
    schema["properties"]["model"]["enum"] = list(CAMERA_MODELS)
    variants = []
    for model, count in CAMERA_MODELS.items():
        focals = 2 if model in TWO_FOCAL_MODELS else 1
        items = [_number(MIN_FOCAL_PX, MAX_FOCAL_PX)] * focals + [_number(-MAX_IMAGE_SIDE, MAX_IMAGE_SIDE)] * 2
        items += [_number(-MAX_DISTORTION, MAX_DISTORTION)] * (count - len(items))
        variants.append(
            {
                "properties": {
                    "model": {"const": model},
                    "params": {"prefixItems": items, "minItems": count, "maxItems": count},
                }
            }
        )
    schema["oneOf"] = variants


def _options_schema(schema: dict) -> None:
    """``init_pose``'s per-position bounds and its non-zero quaternion, as the validator checks
    them; ``map``'s form (a name the registry can hold, or empty: the default map)."""
    name = next(s for s in schema["properties"]["map"]["anyOf"] if s.get("type") == "string")
    name["pattern"] = f"^({NAME_RE.pattern.strip('^$')})?$"
    array = next(s for s in schema["properties"]["init_pose"]["anyOf"] if s.get("type") == "array")
    near_zero = {"exclusiveMinimum": -MIN_QUATERNION, "exclusiveMaximum": MIN_QUATERNION}
    array["prefixItems"] = [_number(-MAX_QUATERNION, MAX_QUATERNION)] * 4 + [
        _number(-MAX_TRANSLATION_M, MAX_TRANSLATION_M)
    ] * 3
    array["not"] = {"prefixItems": [near_zero] * 4}


class Prior(BaseModel):
    model_config = STRICT_NUMBERS

    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    radius_m: float = Field(
        gt=0, le=MAX_PRIOR_RADIUS_M, description="keep candidates within this distance of the prior"
    )


class Intrinsics(BaseModel):
    model_config = ConfigDict(**STRICT_NUMBERS, json_schema_extra=_intrinsics_schema)

    model: str = Field(description="COLMAP camera model: " + ", ".join(CAMERA_MODELS))
    width: int = Field(gt=0, le=MAX_IMAGE_SIDE)
    height: int = Field(gt=0, le=MAX_IMAGE_SIDE)
    params: list[float] = Field(description="COLMAP order: focal length(s) in pixels, principal point, distortion")

    @field_validator("model")
    @classmethod
    def known_model(cls, v: str) -> str:
        if v not in CAMERA_MODELS:
            raise ValueError(f"unknown camera model '{v}'; supported: {', '.join(CAMERA_MODELS)}")
        return v

    @model_validator(mode="after")
    def plausible_params(self) -> Intrinsics:
        expected = CAMERA_MODELS[self.model]
        if len(self.params) != expected:
            raise ValueError(f"{self.model} takes {expected} params, got {len(self.params)}")
        focals = 2 if self.model in TWO_FOCAL_MODELS else 1
        for f in self.params[:focals]:
            if not MIN_FOCAL_PX <= f <= MAX_FOCAL_PX:
                raise ValueError(f"focal length {f} px is outside [{MIN_FOCAL_PX:g}, {MAX_FOCAL_PX:g}]")
        cx, cy = self.params[focals : focals + 2]
        if not (abs(cx) <= MAX_IMAGE_SIDE and abs(cy) <= MAX_IMAGE_SIDE):
            raise ValueError(f"principal point ({cx}, {cy}) is outside +-{MAX_IMAGE_SIDE} px")
        for k in self.params[focals + 2 :]:
            if abs(k) > MAX_DISTORTION:
                raise ValueError(f"distortion coefficient {k} is outside +-{MAX_DISTORTION:g}")
        return self


class LocalizeOptions(BaseModel):
    """Options of a localization request. Omitted fields take the defaults shown; ``map``
    omitted means the server's default map (the transport resolves it before the cascade)."""

    model_config = ConfigDict(**STRICT_NUMBERS, json_schema_extra=_options_schema)

    map: str | None = Field(None, description="map name; the server's default map when omitted")
    until: Stage = Field(Stage.REFINE, description="deepest stage to run; the answer is the finest stage reached")
    budget_ms: int = Field(
        DEFAULT_BUDGET_MS,
        ge=1,
        le=MAX_BUDGET_MS,
        description="time budget for the whole cascade, from the photo's arrival (its decode counts)",
    )
    top_k: int = Field(DEFAULT_TOP_K, ge=1, le=MAX_TOP_K, description="candidates returned")
    top_cells: int | None = Field(
        None, ge=1, le=MAX_TOP_CELLS, description="Divide&Classify: cells searched (default: the map's)"
    )
    rerank_k: int | None = Field(
        None, ge=1, le=MAX_TOP_K, description="candidates verified by re-ranking (default: the map's)"
    )
    prior: Prior | None = Field(None, description="a GPS prior: only database images within radius_m are considered")
    init_pose: list[float] | None = Field(
        None,
        min_length=7,
        max_length=7,
        description="pose to refine from: qw qx qy qz tx ty tz (world-to-camera, map frame)",
    )
    intrinsics: Intrinsics | None = Field(
        None,
        description="the query camera; default: the photo's EXIF focal length, else the database camera scaled (MCLoc) or estimated (PnP)",
    )
    matches_png: bool = Field(
        False, description="include PNGs (query beside its best match, render at the pose), base64"
    )
    query_processing: QueryProcessing = Field(
        DEFAULT_QUERY_PROCESSING,
        description="retrieval's query pre/post-processing (docs/query_processing.md): single (the map's "
        "preprocessing), hard_resize, central_crop (to the database images' size), five_crops_mean, "
        "five_crops_nearest, five_crops_voting (five squares of the database's shorter side), multi_scale "
        "(scales 0.7, 1, 1.4 averaged)",
    )

    @field_validator("map")
    @classmethod
    def map_name_form(cls, v: str | None) -> str | None:
        """A name no map can have is a malformed request (422 / INVALID_ARGUMENT), not a map
        that is missing (404 / NOT_FOUND): a client retrying or waiting for it to be built would
        wait forever. Empty is the default map, as proto3's unset string."""
        return check_map_name(v) if v else v

    @field_validator("init_pose")
    @classmethod
    def plausible_pose(cls, v: list[float] | None) -> list[float] | None:
        if v is None:
            return v
        if all(abs(q) < MIN_QUATERNION for q in v[:4]):
            raise ValueError(
                f"the quaternion qw qx qy qz is zero (every component within +-{MIN_QUATERNION:g}); it must have a length"
            )
        if any(abs(q) > MAX_QUATERNION for q in v[:4]):
            raise ValueError(f"a quaternion component is beyond +-{MAX_QUATERNION:g}; send a unit quaternion")
        if any(abs(t) > MAX_TRANSLATION_M for t in v[4:]):
            raise ValueError(f"the translation is beyond +-{MAX_TRANSLATION_M:g} m")
        return v

    @classmethod
    def validate_fields(cls, fields: dict) -> LocalizeOptions:
        """Validated options, or :class:`InvalidOption` (422) naming each field that is wrong."""
        try:
            return cls.model_validate(fields)
        except ValidationError as exc:
            raise InvalidOption(describe_validation_error(exc)) from None

    @classmethod
    def from_json(cls, text: str) -> LocalizeOptions:
        if len(text) > MAX_OPTIONS_BYTES:
            raise InvalidOption(f"the 'options' part is {len(text)} bytes; at most {MAX_OPTIONS_BYTES} are accepted")
        if json_depth(text) > MAX_OPTIONS_DEPTH:
            raise InvalidOption(
                f"the 'options' part nests deeper than {MAX_OPTIONS_DEPTH} levels; "
                "it is a flat object with a few small objects inside"
            )
        try:
            fields = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidOption(f"the 'options' part is not valid JSON: {exc}") from None
        if not isinstance(fields, dict):
            raise InvalidOption(f"the 'options' part must be a JSON object, got {type(fields).__name__}")
        return cls.validate_fields(fields)


def json_depth(text: str) -> int:
    """The deepest nesting of objects and arrays in ``text``, brackets inside strings ignored
    (measured before parsing: the parser recurses once per level)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def describe_validation_error(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "options"
        parts.append(f"{where}: {validation_message(err)}")
    return "invalid options: " + "; ".join(parts)
