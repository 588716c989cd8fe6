"""Typed REST response schemas (they are also the OpenAPI documentation at ``/docs``). The
request's options are a contract of their own: :class:`services.contracts.options.LocalizeOptions`."""

from __future__ import annotations

from pydantic import BaseModel, Field

from services.contracts.stages import AnswerStatus, Stage, StageStatus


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
    stage: Stage = Field(description="the stage that produced this location")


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
    stage: Stage
    status: StageStatus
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
    status: AnswerStatus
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
