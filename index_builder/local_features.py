"""Build step for the re-rank stage: every database image's local features, cached in the map
(extracted in the same pass that computes the global descriptors, so each image is decoded
once), and the inlier -> confidence calibration on held-out database images."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from index_builder.pseudo_queries import METHOD as PSEUDO_METHOD
from index_builder.pseudo_queries import PseudoQueries, image_distance_m, pseudo_retrieval
from services.common.calibration import Calibration
from services.common.manifest import DEFAULT_RADIUS_M, RerankSection
from services.common.mapstore import ImageTable
from services.index.store import FaissStore
from services.rerank.cache import FeatureCacheReader, FeatureCacheWriter
from services.rerank.calibration import RERANK_TRANSFORMS, evidence_columns, rerank_evidence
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
    pseudo: PseudoQueries,
    store: FaissStore,
    samples: int,
    k: int,
    progress: bool = False,
) -> dict:
    """On the first ``samples`` pseudo-queries (perturbed held-out database images,
    :mod:`index_builder.pseudo_queries`): each one's local features re-rank its own top-k
    retrieval (its original left out where its place has other images); the re-ranked list's
    evidence (the best's inliers, its margin over the best rival place) and whether the best is
    within the map's radius give the calibration. The stage states
    that radius as its accuracy, the confidence being the probability it holds. ``progress``:
    a bar (each pseudo-query verifies k candidates: a minute and more with SIFT)."""
    reranker = Reranker(config, FeatureCacheReader(directory / RerankSection.FEATURES_DIR))
    extract = make_extractor(config)
    rows, ids_per_row, _, _ = pseudo_retrieval(pseudo, table, store, DEFAULT_RADIUS_M, k)
    evidence, correct = [], []
    chosen = list(zip(rows, ids_per_row))[:samples]
    for row, ids in tqdm(chosen, desc="re-rank calibration", unit="query", disable=not progress, dynamic_ncols=True):
        ranked = reranker.rerank_features(extract(pseudo.images[row]), [str(int(j)) for j in ids[:k]])
        best = ranked.verifications[0]
        evidence.append(
            rerank_evidence(
                table,
                [int(v.image_id) for v in ranked.verifications],
                [v.inliers for v in ranked.verifications],
                DEFAULT_RADIUS_M,
            )
        )
        correct.append(image_distance_m(table, int(pseudo.sample[row]), int(best.image_id)) <= DEFAULT_RADIUS_M)
    correct = np.array(correct, dtype=bool)
    out = {
        "method": PSEUDO_METHOD,
        "samples": len(correct),
        "k": k,
        "top1_correct": float(correct.mean()) if len(correct) else None,
        "accuracy_m": DEFAULT_RADIUS_M,
    }
    if len(correct):
        # shrunk toward the prior, so a split of one outcome still fits (near, not at, 0 or 1)
        out.update(Calibration.fit(evidence_columns(evidence), correct, RERANK_TRANSFORMS).to_dict())
    else:
        out.update({"kind": "none", "reason": "no pseudo-query had candidates to re-rank"})
    log.info(
        "re-rank calibration: %d pseudo-queries, %.0f%% top-1 correct",
        out["samples"],
        100 * (out["top1_correct"] or 0),
    )
    return out
