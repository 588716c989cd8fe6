"""Build step for the re-rank stage: every database image's local features, cached in the map
(extracted in the same pass that computes the global descriptors, so each image is decoded
once), and the inlier -> confidence calibration on held-out database images."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from services.common.geo import distances_m
from services.common.manifest import DEFAULT_RADIUS_M, RerankSection
from services.common.mapstore import ImageTable
from services.index.store import FaissStore
from services.rerank.cache import FeatureCacheReader, FeatureCacheWriter
from services.rerank.calibration import fit_inlier_calibration
from services.rerank.config import FeatureConfig
from services.rerank.features import LOCAL_FEATURES, make_extractor
from services.rerank.reranker import Reranker

log = logging.getLogger("vloc.build")
DEFAULT_RERANK_K = 10  # candidates verified per query (docs/rerank.md: cost grows linearly in K)


class LocalFeatureStep:
    def __init__(self, directory: Path, config: FeatureConfig):
        self.config = config
        self.extract = make_extractor(config)
        self.writer = FeatureCacheWriter(
            directory / RerankSection.FEATURES_DIR, config, LOCAL_FEATURES[config.extractor].descriptor_dim
        )

    def add(self, index: int, rgb: np.ndarray) -> None:
        self.writer.add(str(index), self.extract(rgb))

    def close(self) -> dict:
        return self.writer.close()


def calibrate_rerank(
    directory: Path,
    config: FeatureConfig,
    table: ImageTable,
    descriptors: np.ndarray,
    store: FaissStore,
    samples: int,
    k: int,
    seed: int = 0,
) -> dict:
    """Leave-one-out on database images: each sampled image's cached features are re-ranked
    against its own top-k retrieval (itself excluded); the best candidate's inliers and whether
    it is within 25 m give the calibration, and the distances of verified answers give the
    accuracy radius (68th percentile) that the stage reports."""
    reranker = Reranker(config, FeatureCacheReader(directory / RerankSection.FEATURES_DIR))
    rng = np.random.default_rng(seed)
    sample = np.sort(rng.choice(len(table), size=min(samples, len(table)), replace=False))
    result = store.search(descriptors[sample], k + 1)
    inliers, correct, verified_distances = [], [], []
    for row, i in enumerate(sample):
        ids = [int(j) for j in result.ids[row] if j >= 0 and j != i][:k]
        if not ids:
            continue
        ranked = reranker.rerank_features(reranker.cache.get(str(i)), [str(j) for j in ids])
        best = ranked.verifications[0]
        j = int(best.image_id)
        d = distances_m(
            table.lat[i],
            table.lon[i],
            table.east[i],
            table.north[i],
            table.zone[i],
            table.lat[j : j + 1],
            table.lon[j : j + 1],
            table.east[j : j + 1],
            table.north[j : j + 1],
            table.zone[j : j + 1],
        )[0]
        inliers.append(best.inliers)
        correct.append(d <= DEFAULT_RADIUS_M)
        if best.verified:
            verified_distances.append(d)
    correct = np.array(correct, dtype=bool)
    out = {
        "method": "leave-one-out on database images",
        "samples": len(correct),
        "k": k,
        "top1_correct": float(correct.mean()) if len(correct) else None,
        "verified": len(verified_distances),
        "accuracy_m": round(float(np.percentile(verified_distances, 68)), 2)
        if verified_distances
        else DEFAULT_RADIUS_M,
    }
    if len(correct) >= 2 and correct.min() != correct.max():
        out.update(fit_inlier_calibration(inliers, correct).to_dict())
    else:
        out.update({"kind": "none", "reason": "held-out answers were all right or all wrong: nothing to fit"})
    log.info(
        "re-rank calibration: %d samples, %.0f%% top-1 correct, accuracy %.1f m (68th percentile of verified)",
        out["samples"],
        100 * (out["top1_correct"] or 0),
        out["accuracy_m"],
    )
    return out
