"""Stage 3: re-rank retrieval candidates by local-feature matching and geometric verification.

Public API (algorithm only; no transport here)::

    from services.rerank import (PRESETS, get_preset, FeatureConfig, LocalFeatures, make_extractor,
        FeatureCacheWriter, FeatureCacheReader, Reranker, Verification, RerankResult,
        fit_inlier_calibration, draw_verification_png)
"""

from services.rerank.cache import FeatureCacheReader, FeatureCacheWriter
from services.rerank.calibration import fit_inlier_calibration
from services.rerank.config import PRESETS, FeatureConfig, get_preset
from services.rerank.drawing import draw_correspondences, draw_verification_png
from services.rerank.features import LocalFeatures, make_extractor
from services.rerank.matching import make_matcher
from services.rerank.reranker import Reranker, RerankResult, Verification
from services.rerank.verification import verify_matches

__all__ = [
    "PRESETS",
    "FeatureConfig",
    "get_preset",
    "LocalFeatures",
    "make_extractor",
    "make_matcher",
    "verify_matches",
    "FeatureCacheWriter",
    "FeatureCacheReader",
    "Reranker",
    "RerankResult",
    "Verification",
    "fit_inlier_calibration",
    "draw_correspondences",
    "draw_verification_png",
]
