"""Post-processing of multi-view queries (:mod:`services.contracts.query_processing`): one
ranked list from the hits of each crop's descriptor, searched in one batch."""

from __future__ import annotations

import numpy as np


def merge_nearest(ids: np.ndarray, sims: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each database image ranked by its highest similarity over the crops (the crop nearest to
    it). ``ids``/``sims``: (crops, k') per-crop hits, -1 padded; exact for the top ``k`` when
    ``k' >= k`` (an image of the merged top k is in the top k of the crop nearest to it)."""
    unique, best, _ = _per_image(ids, sims)
    order = np.lexsort((unique, -best))[:k]
    return unique[order], best[order]


def merge_voting(ids: np.ndarray, sims: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each crop's hits vote once for each image in them: images ranked by votes, ties by their
    best similarity. The similarity reported is that best one (what the confidence reads)."""
    unique, best, votes = _per_image(ids, sims)
    order = np.lexsort((unique, -best, -votes))[:k]
    return unique[order], best[order]


def _per_image(ids: np.ndarray, sims: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The images found by any crop, each with its best similarity and its number of crops."""
    found = ids >= 0
    flat_ids, flat_sims = ids[found].astype(np.int64), sims[found].astype(np.float32)
    unique, inverse, votes = np.unique(flat_ids, return_inverse=True, return_counts=True)
    best = np.full(len(unique), -np.inf, np.float32)
    np.maximum.at(best, inverse, flat_sims)
    return unique, best, votes


MERGES = {"nearest": merge_nearest, "voting": merge_voting}
