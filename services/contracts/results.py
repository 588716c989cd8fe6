"""The cascade's answer to one request, as plain values: what every transport serialises
(REST JSON, the gRPC message) and what ``vloc eval`` scores."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from services.contracts.stages import AnswerStatus, MapRef, Stage, StageStatus


@dataclass
class StageReport:
    stage: Stage
    status: StageStatus
    confidence: float = 0.0
    ms: float = 0.0
    reason: str = ""
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass
class Candidate:
    image_id: int
    path: str
    lat: float
    lon: float
    score: float
    inliers: int | None = None
    distance_to_prior_m: float | None = None


@dataclass
class Location:
    lat: float
    lon: float
    utm: dict
    accuracy_m: float
    confidence: float
    stage: Stage
    height: float | None = None


@dataclass
class LocalizeResult:
    request_id: str
    status: AnswerStatus
    map: MapRef
    location: Location | None
    candidates: list[Candidate]
    stages: list[StageReport]
    timings_ms: dict[str, float]
    pose: dict | None = None
    images: dict[str, bytes] = field(default_factory=dict)  # PNGs asked for (matches, render)

    def report(self, stage: Stage) -> StageReport | None:
        """The report of ``stage``, None when the cascade did not reach it."""
        return next((r for r in self.stages if r.stage == stage), None)
