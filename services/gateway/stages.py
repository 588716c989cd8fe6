"""The one interface between the gateway's cascade and the stages.

Each stage is a small protocol of plain values (numpy arrays, dataclasses), implemented twice:
in-process (:mod:`services.gateway.local`, the embedded default) and over gRPC (the distributed
deployment). The cascade only sees :class:`Stages`, so both deployments run the same code.

A remote stage that cannot answer raises :class:`services.common.errors.StageUnavailable`;
the cascade turns that into a degraded answer, never an error page.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class MapRef:
    name: str
    version: str


@dataclass
class CellPrediction:
    cell_ids: list[int]
    probabilities: list[float]
    centres_latlon: list[tuple[float, float]]
    confidence: float
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass
class SearchHits:
    ids: np.ndarray  # (k,) int64 database ids, best first
    similarities: np.ndarray  # (k,) float32
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass
class Verified:
    image_id: int
    matches: int
    inliers: int
    verified: bool


@dataclass
class RerankOutput:
    candidates: list[Verified]  # best first
    confidence: float
    detail: dict[str, Any] = field(default_factory=dict)
    matches_png: bytes | None = None


@dataclass
class PoseOutput:
    qvec: tuple[float, float, float, float]  # world-to-camera, wxyz (COLMAP)
    tvec: tuple[float, float, float]
    score: float
    steps: int
    status: str  # ok | timeout | low_confidence | failed
    confidence: float
    detail: dict[str, Any] = field(default_factory=dict)
    render_png: bytes | None = None


class DescriptorStage(Protocol):
    def extract(self, map_ref: MapRef, rgb: np.ndarray, timeout_s: float | None = None) -> np.ndarray: ...


class IndexStage(Protocol):
    def search(self, map_ref: MapRef, descriptor: np.ndarray, k: int, cells: list[int] | None = None,
               timeout_s: float | None = None) -> SearchHits: ...

    def classify(self, map_ref: MapRef, descriptor: np.ndarray, n: int,
                 timeout_s: float | None = None) -> CellPrediction: ...


class RerankStage(Protocol):
    def verify(self, map_ref: MapRef, rgb: np.ndarray, candidate_ids: list[int], want_png: bool = False,
               timeout_s: float | None = None) -> RerankOutput: ...


class PoseStage(Protocol):
    def refine(self, map_ref: MapRef, rgb: np.ndarray, init_image_id: int | None, init_pose: tuple | None,
               intrinsics: dict | None, budget_s: float, want_png: bool = False,
               timeout_s: float | None = None) -> PoseOutput: ...


@dataclass
class Stages:
    """What the cascade can call. A ``None`` stage is not deployed (reported as ``skipped``)."""

    descriptor: DescriptorStage
    index: IndexStage
    rerank: RerankStage | None = None
    pose: PoseStage | None = None
