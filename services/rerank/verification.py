"""Robust geometric verification of putative matches with OpenCV's USAC MAGSAC++.

The default model is the fundamental matrix: two photos of a 3D scene from different places are
related by epipolar geometry, not by a homography. The published re-ranking scorer fitted a
homography with a 24 px threshold; that model is kept as an option so the two can be compared
(``benchmarks/bench_rerank.py`` measures their separation of matching from non-matching pairs).
"""

from __future__ import annotations

import cv2
import numpy as np

from services.rerank.config import FeatureConfig

# the minimal samples are 7 (F) and 4 (H) points; OpenCV's USAC asserts when given fewer, and
# one spare point keeps a fit from being trivially perfect
MIN_MATCHES = {"fundamental": 8, "homography": 5}


def verify_matches(points_query: np.ndarray, points_database: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Boolean inlier mask over the ``(M, 2)`` matched points (working-image pixels).

    All ``False`` when there are too few matches or MAGSAC finds no model.
    """
    count = len(points_query)
    if count < MIN_MATCHES[config.geometric_model]:
        return np.zeros(count, dtype=bool)
    source = np.ascontiguousarray(points_query, dtype=np.float32)
    target = np.ascontiguousarray(points_database, dtype=np.float32)
    try:
        if config.geometric_model == "fundamental":
            model, mask = cv2.findFundamentalMat(
                source,
                target,
                cv2.USAC_MAGSAC,
                config.ransac_threshold_px,
                config.ransac_confidence,
                config.ransac_max_iters,
            )
        else:
            model, mask = cv2.findHomography(
                source,
                target,
                cv2.USAC_MAGSAC,
                config.ransac_threshold_px,
                maxIters=config.ransac_max_iters,
                confidence=config.ransac_confidence,
            )
    except cv2.error:
        # USAC asserts instead of returning no model on degenerate sets (e.g. a few matches
        # all on one line, seen on the 160x120 corridor frames): nothing verifies
        return np.zeros(count, dtype=bool)
    if model is None or mask is None:
        return np.zeros(count, dtype=bool)
    return mask.reshape(-1).astype(bool)
