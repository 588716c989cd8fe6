"""Matching two feature sets: mutual nearest neighbours (with Lowe's ratio test where configured)
or LighterGlue for XFeat.

A matcher returns ``(M, 2)`` int64 index pairs ``(query index, database index)``. Distances are
computed as one matrix product per candidate on torch (BLAS, both cores): squared L2 from
``|a|^2 + |b|^2 - 2ab`` for float descriptors, and Hamming from the unpacked bits as
``|a| + |b| - 2ab`` for ORB, so both metrics share the same mutual-NN code.
"""

from __future__ import annotations

import numpy as np
import torch

from services.rerank.config import FeatureConfig
from services.rerank.features import LocalFeatures

NO_MATCHES = np.zeros((0, 2), dtype=np.int64)


def _as_matrix(descriptors: np.ndarray, binary: bool) -> torch.Tensor:
    if binary:
        return torch.from_numpy(np.unpackbits(np.ascontiguousarray(descriptors, dtype=np.uint8), axis=1)).float()
    return torch.from_numpy(np.ascontiguousarray(descriptors, dtype=np.float32))


def distance_matrix(query: torch.Tensor, database: torch.Tensor, binary: bool) -> torch.Tensor:
    """``(Nq, Nd)`` distances: Euclidean for float descriptors, bit counts for unpacked binary ones."""
    products = query @ database.T
    if binary:
        return query.sum(1, keepdim=True) + database.sum(1)[None] - 2.0 * products
    squared = (query * query).sum(1, keepdim=True) + (database * database).sum(1)[None] - 2.0 * products
    return squared.clamp_min_(0.0).sqrt_()


def mutual_nearest_neighbours(
    distances: torch.Tensor, ratio_test: float | None = None, max_distance: float | None = None
) -> np.ndarray:
    """Pairs ``(i, j)`` where j is i's nearest neighbour and i is j's, optionally kept only when
    the nearest distance is below ``ratio_test`` times the second nearest (the ratio is taken on
    the query side, against all database descriptors) and below ``max_distance``."""
    num_query, num_database = distances.shape
    if num_query == 0 or num_database == 0:
        return NO_MATCHES
    nearest_distance, query_to_database = distances.min(dim=1)
    database_to_query = distances.argmin(dim=0)
    query_index = torch.arange(num_query)
    keep = database_to_query[query_to_database] == query_index
    if ratio_test is not None and num_database >= 2:
        two_nearest = distances.topk(2, dim=1, largest=False).values
        keep &= two_nearest[:, 0] < ratio_test * two_nearest[:, 1]
    if max_distance is not None:
        keep &= nearest_distance < max_distance
    return torch.stack([query_index[keep], query_to_database[keep]], dim=1).numpy().astype(np.int64)


class MutualNearestNeighbourMatcher:
    def __init__(self, config: FeatureConfig):
        self.config = config
        self.binary = config.extractor == "orb"

    def __call__(self, query: LocalFeatures, database: LocalFeatures) -> np.ndarray:
        if len(query) == 0 or len(database) == 0:
            return NO_MATCHES
        with torch.inference_mode():
            distances = distance_matrix(
                _as_matrix(query.descriptors, self.binary), _as_matrix(database.descriptors, self.binary), self.binary
            )
            return mutual_nearest_neighbours(distances, self.config.ratio_test, self.config.max_descriptor_distance)


class LighterGlueMatcher:
    """XFeat's LighterGlue (kornia's LightGlue with the wheel's weights), one pair per call."""

    def __init__(self, config: FeatureConfig):
        from services.rerank.xfeat import load_lighterglue

        self.config = config
        self._model = load_lighterglue(config.lighterglue_min_confidence)

    @staticmethod
    def _side(features: LocalFeatures) -> dict:
        return {
            "keypoints": torch.from_numpy(np.ascontiguousarray(features.keypoints, dtype=np.float32))[None],
            "descriptors": torch.from_numpy(np.ascontiguousarray(features.descriptors, dtype=np.float32))[None],
            "image_size": torch.tensor([features.image_size], dtype=torch.float32),
        }

    def __call__(self, query: LocalFeatures, database: LocalFeatures) -> np.ndarray:
        if len(query) == 0 or len(database) == 0:
            return NO_MATCHES
        with torch.inference_mode():
            out = self._model({"image0": self._side(query), "image1": self._side(database)})
        return out["matches"][0].cpu().numpy().astype(np.int64).reshape(-1, 2)


def make_matcher(config: FeatureConfig):
    """The matcher for ``config``: a callable ``(query, database) -> (M, 2) index pairs``."""
    if config.matcher == "lighterglue":
        return LighterGlueMatcher(config)
    return MutualNearestNeighbourMatcher(config)
