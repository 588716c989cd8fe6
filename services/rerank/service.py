"""The re-rank stage's algorithm side, per map version: the map's cached local features, a
:class:`Reranker` with the map's preset, the confidence from the map's calibration of the
re-ranked list's evidence (:mod:`services.rerank.calibration`), and the drawing of a match."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from services.common.calibration import Calibration, is_calibration
from services.common.mapstore import MapArtifact, read_thumbnail
from services.common.registry import MapRegistry, VersionCache
from services.contracts.stages import MapRef, RerankOutput, Stage, Verified
from services.rerank.cache import FeatureCacheReader
from services.rerank.calibration import rerank_evidence
from services.rerank.config import FeatureConfig
from services.rerank.drawing import draw_verification_png
from services.rerank.reranker import Reranker


class MapReranker:
    """One map version's re-ranker; concurrent queries verify side by side (each thread has its
    own OpenCV detector, :class:`services.rerank.features.OpenCVExtractor`)."""

    def __init__(self, artifact: MapArtifact):
        section = artifact.manifest.rerank
        calibration = artifact.manifest.calibration.get(Stage.RERANK) or {}
        self.artifact = artifact
        self.config = FeatureConfig.from_dict(section.config)
        self.reranker = Reranker(self.config, FeatureCacheReader(artifact.dir / section.FEATURES_DIR))
        self.calibration = Calibration.from_dict(calibration) if is_calibration(calibration) else None
        self.radius_m = artifact.manifest.rerank_radius_m

    def verify(self, rgb: np.ndarray, candidate_ids: list[int], want_png: bool = False) -> RerankOutput:
        result = self.reranker.rerank(rgb, [str(i) for i in candidate_ids])
        best = result.best
        evidence = None
        if result.verifications:
            evidence = rerank_evidence(
                self.artifact.images,
                [int(v.image_id) for v in result.verifications],
                [v.inliers for v in result.verifications],
                self.radius_m,
            )
        confidence = float(self.calibration.probability(**evidence)) if self.calibration and evidence else 0.0
        png = None
        if want_png and best is not None:
            png = self._draw(rgb, best)
        return RerankOutput(
            candidates=[Verified(int(v.image_id), v.matches, v.inliers, v.verified) for v in result.verifications],
            confidence=confidence,
            detail={
                "preset": self.config.name,
                "min_inliers": self.config.min_inliers,
                "query_keypoints": result.query_keypoints,
                "evidence": evidence,
                "timings_ms": {k: round(v, 2) for k, v in result.timings_ms.items()},
            },
            matches_png=png,
        )

    def _draw(self, rgb: np.ndarray, verification) -> bytes:
        """The query beside the matched database image (its stored thumbnail: the map does not
        keep full-size images), inliers drawn; points are scaled into the thumbnail."""
        thumb = np.asarray(
            Image.open(io.BytesIO(read_thumbnail(self.artifact, int(verification.image_id)))).convert("RGB")
        )
        original = self.reranker.cache.get(verification.image_id).original_size
        scale = np.array([thumb.shape[1] / original[0], thumb.shape[0] / original[1]], dtype=np.float32)
        scaled = type(verification)(
            **{**verification.__dict__, "database_points": verification.database_points * scale}
        )
        return draw_verification_png(rgb, thumb, scaled)


class RerankService:
    """The re-rank stage in-process (:class:`services.contracts.stages.RerankStage`)."""

    def __init__(self, registry: MapRegistry):
        self.registry = registry
        self._rerankers = VersionCache(lambda name, version: MapReranker(registry.get(name, version)))

    def verify(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        candidate_ids: list[int],
        want_png: bool = False,
        timeout_s: float | None = None,
    ) -> RerankOutput:
        return self._rerankers.get(map_ref.name, map_ref.version).verify(rgb, candidate_ids, want_png)
