"""Re-ranking retrieval candidates by verified local-feature inliers (thesis ch. 5).

The query's features are extracted once; each candidate's features come from the map's
memory-mapped store, so a query costs one extraction plus K matchings and K verifications,
instead of the published protocol's 2K extractions.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.common.calibration import Calibration
from services.common.errors import MapFormatError
from services.rerank.cache import FeatureCacheReader
from services.rerank.config import FeatureConfig, get_preset
from services.rerank.features import LocalFeatures, make_extractor
from services.rerank.matching import make_matcher
from services.rerank.verification import verify_matches


@dataclass
class Verification:
    """The verdict on one candidate.

    matches: putative matches before geometric verification; inliers: those MAGSAC kept.
    verified: ``inliers >= min_inliers``; an unverified candidate is ``no_match`` for the cascade.
    confidence: from the calibration when the reranker has one, else ``None``.
    query_points / database_points: the inlier correspondences, ``(inliers, 2)`` float32 ``(x, y)``
    in pixels of the original query and database images (for drawing, or for the pose stage).
    """

    image_id: str
    matches: int
    inliers: int
    verified: bool
    confidence: float | None = None
    query_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32), repr=False)
    database_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32), repr=False)

    def to_dict(self) -> dict:
        return {
            "image_id": self.image_id,
            "matches": self.matches,
            "inliers": self.inliers,
            "verified": self.verified,
            "confidence": self.confidence,
        }


@dataclass
class RerankResult:
    """Candidates sorted by inliers, descending (ties keep the retrieval order), and where the
    time went, in milliseconds: ``query_extraction``, ``loading`` (reading cached features),
    ``matching``, ``verification`` and ``total``."""

    verifications: list[Verification]
    timings_ms: dict[str, float]
    query_keypoints: int

    @property
    def best(self) -> Verification | None:
        """The top candidate if it verified, else ``None`` (no candidate is the place)."""
        if self.verifications and self.verifications[0].verified:
            return self.verifications[0]
        return None


class Reranker:
    """Re-ranks candidates of one map with one feature configuration.

    ``Reranker("sift", FeatureCacheReader(map_dir / "local_features"))``. The configuration must
    extract features the way the store's were extracted (checked here); its matching and
    verification fields may differ from the store's (e.g. ``xfeat-mnn`` on an ``xfeat-lighterglue``
    store). Safe to call from several threads at once: OpenCV detectors, which hold state, are
    one per calling thread (:class:`services.rerank.features.OpenCVExtractor`); the cache reader
    and the XFeat/LighterGlue weights are shared.
    """

    def __init__(
        self,
        feature_config: FeatureConfig | str,
        cache_reader: FeatureCacheReader | None = None,
        calibration: Calibration | None = None,
    ):
        self.config = get_preset(feature_config) if isinstance(feature_config, str) else feature_config
        if cache_reader is not None and cache_reader.header["extraction"] != self.config.extraction_key():
            raise MapFormatError(
                f"the map's local features were extracted with {cache_reader.header['extraction']}, "
                f"but re-ranking is configured for {self.config.extraction_key()}: rebuild them or pick the "
                f"map's preset ({cache_reader.header['feature']})"
            )
        self.cache = cache_reader
        self.calibration = calibration
        self.extract = make_extractor(self.config)
        self._match = make_matcher(self.config)

    def verify_pair(
        self, query: LocalFeatures, database: LocalFeatures, image_id: str = "", min_inliers: int | None = None
    ) -> tuple[Verification, float, float]:
        """Match and verify one pair; returns the verdict and the matching and verification
        times in milliseconds."""
        threshold = self.config.min_inliers if min_inliers is None else min_inliers
        started = time.perf_counter()
        pairs = self._match(query, database)
        matched = time.perf_counter()
        points_query = query.keypoints[pairs[:, 0]]
        points_database = database.keypoints[pairs[:, 1]]
        inlier_mask = verify_matches(points_query, points_database, self.config)
        verified_at = time.perf_counter()
        inliers = int(inlier_mask.sum())
        verification = Verification(
            image_id=image_id,
            matches=len(pairs),
            inliers=inliers,
            verified=inliers >= threshold,
            confidence=self.calibration.probability(inliers=inliers) if self.calibration else None,
            query_points=query.to_original(points_query[inlier_mask]),
            database_points=database.to_original(points_database[inlier_mask]),
        )
        return verification, (matched - started) * 1e3, (verified_at - matched) * 1e3

    def rerank(
        self, query_rgb: np.ndarray, candidate_ids: Sequence[str], min_inliers: int | None = None
    ) -> RerankResult:
        """Extract the query's features once and verify it against each candidate's cached features."""
        started = time.perf_counter()
        query = self.extract(query_rgb)
        extraction_ms = (time.perf_counter() - started) * 1e3
        return self.rerank_features(query, candidate_ids, min_inliers, query_extraction_ms=extraction_ms)

    def rerank_features(
        self,
        query: LocalFeatures,
        candidate_ids: Sequence[str],
        min_inliers: int | None = None,
        query_extraction_ms: float = 0.0,
    ) -> RerankResult:
        """:meth:`rerank` for a query whose features are already extracted."""
        if self.cache is None:
            raise MapFormatError("this reranker has no database feature store; give it a FeatureCacheReader")
        timings = {"query_extraction": query_extraction_ms, "loading": 0.0, "matching": 0.0, "verification": 0.0}
        verifications = []
        for image_id in candidate_ids:
            loading_started = time.perf_counter()
            database = self.cache.get(image_id)
            timings["loading"] += (time.perf_counter() - loading_started) * 1e3
            verification, matching_ms, verification_ms = self.verify_pair(query, database, image_id, min_inliers)
            timings["matching"] += matching_ms
            timings["verification"] += verification_ms
            verifications.append(verification)
        # sorted() is stable: equal inlier counts keep the retrieval order
        verifications = sorted(verifications, key=lambda v: -v.inliers)
        timings["total"] = sum(timings.values())
        return RerankResult(verifications=verifications, timings_ms=timings, query_keypoints=len(query))
