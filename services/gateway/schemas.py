"""Typed REST schemas (they are also the OpenAPI documentation at ``/docs``)."""

from __future__ import annotations

import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from services.common.errors import InvalidOption
from services.gateway.cascade import LocalizeOptions, Prior

CAMERA_MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}
# the `options` part of a request is a few hundred bytes; a bound on its size and nesting keeps
# the JSON parser's work (and its recursion) small whatever a client sends
MAX_OPTIONS_BYTES = 16 * 1024
MAX_OPTIONS_DEPTH = 8
# intrinsics and poses are finite and physically plausible: anything beyond is a client bug, and
# would reach the renderer and the response as inf/NaN
MAX_IMAGE_SIDE = 100_000
MAX_FOCAL_PX = 1e6
MAX_DISTORTION = 10.0
MAX_TRANSLATION_M = 1e7
STRICT_NUMBERS = ConfigDict(allow_inf_nan=False)


class PriorIn(BaseModel):
    model_config = STRICT_NUMBERS
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    radius_m: float = Field(gt=0, le=100_000, description="keep candidates within this distance of the prior")


class IntrinsicsIn(BaseModel):
    model_config = STRICT_NUMBERS

    model: str = Field(description="COLMAP camera model, e.g. SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL")
    width: int = Field(gt=0, le=MAX_IMAGE_SIDE)
    height: int = Field(gt=0, le=MAX_IMAGE_SIDE)
    params: list[float] = Field(description="COLMAP order: focal length(s) in pixels, principal point, distortion")

    @field_validator("model")
    @classmethod
    def known_model(cls, v: str) -> str:
        if v not in CAMERA_MODELS:
            raise ValueError(f"unknown camera model '{v}'; supported: {', '.join(CAMERA_MODELS)}")
        return v

    def model_post_init(self, __context) -> None:
        expected = CAMERA_MODELS[self.model]
        if len(self.params) != expected:
            raise ValueError(f"{self.model} takes {expected} params, got {len(self.params)}")
        focals = 2 if self.model in ("PINHOLE", "OPENCV") else 1
        for f in self.params[:focals]:
            if not 0 < f <= MAX_FOCAL_PX:
                raise ValueError(f"focal length {f} px is outside (0, {MAX_FOCAL_PX:g}]")
        cx, cy = self.params[focals:focals + 2]
        if not (abs(cx) <= MAX_IMAGE_SIDE and abs(cy) <= MAX_IMAGE_SIDE):
            raise ValueError(f"principal point ({cx}, {cy}) is outside +-{MAX_IMAGE_SIDE} px")
        for k in self.params[focals + 2:]:
            if abs(k) > MAX_DISTORTION:
                raise ValueError(f"distortion coefficient {k} is outside +-{MAX_DISTORTION:g}")


class OptionsIn(BaseModel):
    """Options of ``POST /localize``, as query parameters or as a JSON form part ``options``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    map: str | None = Field(None, description="map name; the server's default map when omitted")
    until: Literal["classify", "retrieve", "rerank", "refine"] = Field(
        "refine", description="deepest stage to run; the answer is the finest stage reached")
    budget_ms: int = Field(10_000, ge=1, le=600_000, description="time budget for the whole cascade")
    top_k: int = Field(10, ge=1, le=100, description="candidates returned")
    top_cells: int | None = Field(None, ge=1, le=10_000, description="Divide&Classify: cells searched (default: the map's)")
    rerank_k: int | None = Field(None, ge=1, le=100, description="candidates verified by re-ranking (default: the map's)")
    prior: PriorIn | None = None
    init_pose: list[float] | None = Field(None, min_length=7, max_length=7,
                                          description="pose to refine from: qw qx qy qz tx ty tz (world-to-camera, map frame)")
    intrinsics: IntrinsicsIn | None = None
    matches_png: bool = Field(False, description="include a PNG of the query beside its best match (base64)")

    @field_validator("init_pose")
    @classmethod
    def plausible_pose(cls, v: list[float] | None) -> list[float] | None:
        if v is None:
            return v
        if sum(q * q for q in v[:4]) < 1e-12:
            raise ValueError("the quaternion qw qx qy qz is zero; it must have a length")
        if any(abs(t) > MAX_TRANSLATION_M for t in v[4:]):
            raise ValueError(f"the translation is beyond +-{MAX_TRANSLATION_M:g} m")
        return v

    def to_cascade(self, map_name: str) -> LocalizeOptions:
        return LocalizeOptions(
            map=map_name, until=self.until, budget_ms=self.budget_ms, top_k=self.top_k, top_cells=self.top_cells,
            rerank_k=self.rerank_k, init_pose=tuple(self.init_pose) if self.init_pose else None,
            prior=Prior(**self.prior.model_dump()) if self.prior else None,
            intrinsics=self.intrinsics.model_dump() if self.intrinsics else None, want_matches_png=self.matches_png)

    @classmethod
    def parse_json(cls, text: str) -> "OptionsIn":
        if len(text) > MAX_OPTIONS_BYTES:
            raise InvalidOption(f"the 'options' part is {len(text)} bytes; at most {MAX_OPTIONS_BYTES} are accepted")
        if json_depth(text) > MAX_OPTIONS_DEPTH:
            raise InvalidOption(f"the 'options' part nests deeper than {MAX_OPTIONS_DEPTH} levels; "
                                "it is a flat object with a few small objects inside")
        try:
            return cls.model_validate(json.loads(text))
        except json.JSONDecodeError as exc:
            raise InvalidOption(f"the 'options' part is not valid JSON: {exc}") from None
        except ValidationError as exc:
            raise InvalidOption(describe_validation_error(exc)) from None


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
        parts.append(f"{where}: {err['msg']}")
    return "invalid options: " + "; ".join(parts)


class UTMOut(BaseModel):
    east: float
    north: float
    zone: int
    letter: str


class LocationOut(BaseModel):
    lat: float
    lon: float
    height: float | None = None
    utm: UTMOut
    accuracy_m: float = Field(description="radius within which the true position lies with probability `confidence`")
    confidence: float = Field(ge=0, le=1)
    stage: str = Field(description="the stage that produced this location")


class PoseOut(BaseModel):
    frame: str = Field(description="coordinate frame of position/quaternion (the map's scene frame)")
    position: list[float] = Field(description="camera centre in the scene frame (metres)")
    quaternion_wxyz: list[float] = Field(description="camera-to-world rotation, w x y z")
    world_to_camera: dict = Field(description="COLMAP convention: qvec (wxyz) and tvec")
    lat: float | None = None
    lon: float | None = None
    height: float | None = None
    heading_deg: float | None = None
    score: float = Field(description="mean feature distance between the query and the render (lower is better)")
    steps: int
    status: str = Field(description="ok (converged), timeout (budget spent first), low_confidence")
    orientation_accuracy_deg: float | None = None


class CandidateOut(BaseModel):
    image_id: int
    path: str
    lat: float
    lon: float
    score: float = Field(description="cosine similarity of the global descriptors")
    inliers: int | None = Field(None, description="geometrically verified inliers (re-rank stage)")
    distance_to_prior_m: float | None = None
    thumbnail: str = Field(description="URL of the database image's thumbnail")


class StageOut(BaseModel):
    stage: str
    status: Literal["ok", "low_confidence", "no_match", "skipped", "failed", "timeout"]
    confidence: float
    ms: float
    reason: str = ""
    detail: dict = Field(default_factory=dict)


class MapOut(BaseModel):
    name: str
    version: str


class GeoPoseOut(BaseModel):
    """The OSCP GeoPose response shape, which AR clients speak."""

    id: str
    timestamp: int = Field(description="milliseconds since the epoch")
    type: str = "geopose"
    accuracy: dict
    geopose: dict


class LocalizeOut(BaseModel):
    request_id: str
    status: Literal["ok", "low_confidence", "no_match", "failed", "degraded"]
    location: LocationOut | None
    pose: PoseOut | None = None
    candidates: list[CandidateOut]
    stages: list[StageOut]
    timings_ms: dict[str, float]
    map: MapOut
    geopose: GeoPoseOut | None = None
    images: dict[str, str] = Field(default_factory=dict, description="base64 PNGs asked for (matches, render)")


class ErrorOut(BaseModel):
    error: dict = Field(description="code (stable, machine-readable), message (what to do), detail")
