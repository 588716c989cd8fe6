"""The one interface between the gateway's cascade and the stages.

Each stage is a small protocol of plain values (numpy arrays, dataclasses), implemented twice:
by the stage's own service class in-process (``services.<stage>.service``, the embedded
deployment) and by a gRPC client (:mod:`services.gateway.remote`, the distributed one). The
cascade only sees :class:`Stages`, so both deployments run the same code.

A remote stage that cannot answer raises :class:`services.common.errors.StageUnavailable`;
the cascade turns that into a degraded answer, never an error page.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

import numpy as np

from services.contracts.query_processing import QueryProcessing


class Stage(StrEnum):
    """The cascade's stages, coarse to fine: their order is the order of this enum."""

    CLASSIFY = "classify"
    RETRIEVE = "retrieve"
    RERANK = "rerank"
    REFINE = "refine"

    @property
    def depth(self) -> int:
        return STAGE_ORDER.index(self)


# what produced a sequence's location beside a frame's own answer (services/gateway/sequence.py):
# the tracking filter over the map's database runs, or late fusion of single-frame answers
TRACK_STAGE = "track"
FUSED_STAGE = "sequence"


STAGE_ORDER: tuple[Stage, ...] = tuple(Stage)


class StageStatus(StrEnum):
    """What one stage did for one request."""

    OK = "ok"
    LOW_CONFIDENCE = "low_confidence"
    NO_MATCH = "no_match"
    SKIPPED = "skipped"
    FAILED = "failed"
    TIMEOUT = "timeout"


class AnswerStatus(StrEnum):
    """A whole answer: the status of the stage that produced its location, or ``degraded`` when
    a wanted stage failed or ran out of budget and an earlier stage's answer stands."""

    OK = "ok"
    LOW_CONFIDENCE = "low_confidence"
    NO_MATCH = "no_match"
    FAILED = "failed"
    DEGRADED = "degraded"


class RefineMethod(StrEnum):
    """How the refine stage produced a pose: render-and-compare over a dense model, PnP over an
    SfM model, or MCLoc started from the PnP pose."""

    MCLOC = "mcloc"
    PNP = "pnp"
    PNP_MCLOC = "pnp+mcloc"


# the refine detail's ``init`` when MCLoc started from the request's ``init_pose``: a start no
# build-time calibration describes (others: "database image N", "PnP pose")
REQUEST_INIT = "request"


class IntrinsicsSource(StrEnum):
    """Where the query camera the refine stage used came from: the request's ``intrinsics``,
    the photo's EXIF focal length (principal point at the centre), the database camera scaled
    to the query (MCLoc, when neither is given; PnP, when the matched images' focal length
    explains the correspondences as well as one estimated), or estimated with the pose (PnP). The
    intrinsics dict the cascade passes to :meth:`PoseStage.refine` carries it as ``source``."""

    REQUEST = "request"
    EXIF = "exif"
    DATABASE_CAMERA = "database camera"
    ESTIMATED = "estimated"


class PoseFrame(StrEnum):
    """The frame of a refined pose: the map's east-north-up frame, or an SfM model's own."""

    ENU = "enu"
    MODEL = "model"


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
    def extract(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        timeout_s: float | None = None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> np.ndarray:
        """``(D,)``, or ``(crops, D)`` where ``processing.searched_rows`` is the number of crops."""
        ...


class IndexStage(Protocol):
    def search(
        self,
        map_ref: MapRef,
        descriptor: np.ndarray,
        k: int,
        cells: list[int] | None = None,
        timeout_s: float | None = None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> SearchHits: ...

    def classify(
        self, map_ref: MapRef, descriptor: np.ndarray, n: int, timeout_s: float | None = None
    ) -> CellPrediction: ...


class RerankStage(Protocol):
    def verify(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        candidate_ids: list[int],
        want_png: bool = False,
        timeout_s: float | None = None,
    ) -> RerankOutput: ...


class PoseStage(Protocol):
    def refine(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        init_image_id: int | None,
        init_pose: tuple | None,
        intrinsics: dict | None,  # {model, width, height, params, source: IntrinsicsSource}
        budget_s: float,
        want_png: bool = False,
        timeout_s: float | None = None,
        candidate_ids: list[int] | None = None,  # best first: what a map's PnP method matches against
        # set when the caller has gone (cancelled, or its connection closed): a refinement
        # under way stops before its next step rather than finish for nobody
        cancelled: threading.Event | None = None,
    ) -> PoseOutput: ...


@dataclass
class Stages:
    """What the cascade can call. A ``None`` stage is not deployed (reported as ``skipped``)."""

    descriptor: DescriptorStage
    index: IndexStage
    rerank: RerankStage | None = None
    pose: PoseStage | None = None
