"""Post-processing of multi-view queries (:mod:`services.contracts.query_processing`): one
ranked list from the hits of each crop's descriptor, searched in one batch."""

from __future__ import annotations

import numpy as np


def merge_nearest(ids: np.ndarray, sims: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each database image ranked by its highest similarity over the crops (the crop nearest to
    it). ``ids``/``sims``: (crops, k') per-crop hits, -1 padded; exact for the top ``k`` when
    ``k' >= k`` (an image of the merged top k is in the top k of the crop nearest to it)."""
    best: dict[int, float] = {}
    for i, s in zip(ids.ravel().tolist(), sims.ravel().tolist()):
        if i >= 0 and s > best.get(i, -np.inf):
            best[i] = s
    ranked = sorted(best.items(), key=lambda kv: (-kv[1], kv[0]))[:k]
    return _arrays(ranked)


def merge_voting(ids: np.ndarray, sims: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each crop's hits vote once for each image in them: images ranked by votes, ties by their
    best similarity. The similarity reported is that best one (what the confidence reads)."""
    votes: dict[int, int] = {}
    best: dict[int, float] = {}
    for row_ids, row_sims in zip(ids.tolist(), sims.tolist()):
        for i, s in zip(row_ids, row_sims):
            if i < 0:
                continue
            votes[i] = votes.get(i, 0) + 1
            best[i] = max(s, best.get(i, -np.inf))
    ranked = sorted(best.items(), key=lambda kv: (-votes[kv[0]], -kv[1], kv[0]))[:k]
    return _arrays(ranked)


def _arrays(ranked: list[tuple[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    return np.array([i for i, _ in ranked], np.int64), np.array([s for _, s in ranked], np.float32)


MERGES = {"nearest": merge_nearest, "voting": merge_voting}
