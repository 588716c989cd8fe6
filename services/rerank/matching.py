"""Matching two feature sets: mutual nearest neighbours (with Lowe's ratio test where configured)
or LighterGlue for XFeat.

A matcher returns ``(M, 2)`` int64 index pairs ``(query index, database index)``.

Both metrics have the form ``d(a, b) = n(a) + n(b) - 2 a.b``: squared L2 with ``n = |x|^2`` for
float descriptors, and Hamming with ``n = popcount`` over the unpacked bits for ORB. So a fused
matrix product per candidate, ``S = 2 a.b - n(b)``, ranks every row (``d = n(a) - S``) without
building the distance matrix, and its mirror ``2 b.a - n(a)`` ranks every column: a second product
plus a row-wise argmax is twice as fast on CPU as a column-wise argmax over the first.
"""

from __future__ import annotations

import numpy as np
import torch

from services.common.config import Settings
from services.rerank.config import FeatureConfig
from services.rerank.features import LOCAL_FEATURES, LocalFeatures

NO_MATCHES = np.zeros((0, 2), dtype=np.int64)


def _as_matrix(descriptors: np.ndarray, binary: bool) -> torch.Tensor:
    if binary:
        return torch.from_numpy(np.unpackbits(np.ascontiguousarray(descriptors, dtype=np.uint8), axis=1)).float()
    return torch.from_numpy(np.ascontiguousarray(descriptors, dtype=np.float32))


def mutual_nearest_neighbours(
    query: torch.Tensor,
    database: torch.Tensor,
    binary: bool,
    ratio_test: float | None = None,
    max_distance: float | None = None,
) -> np.ndarray:
    """Pairs ``(i, j)`` where j is i's nearest neighbour and i is j's.

    query, database: ``(N, D)`` float descriptors (L2) or unpacked bits (Hamming, ``binary``).
    ratio_test: keep a pair only when its distance is below this times the distance from i to
    its second-nearest database descriptor. max_distance: keep it only below this distance.
    """
    num_query, num_database = len(query), len(database)
    if num_query == 0 or num_database == 0:
        return NO_MATCHES
    if binary:
        norm_query, norm_database = query.sum(1), database.sum(1)
    else:
        norm_query, norm_database = (query * query).sum(1), (database * database).sum(1)
    # row_score[i, j] = n(q_i) - d(q_i, d_j): larger is nearer along a row
    row_score = torch.addmm(-norm_database[None], query, database.T, alpha=2.0)
    best = row_score.topk(min(2, num_database), dim=1)
    query_to_database = best.indices[:, 0]
    database_to_query = torch.addmm(-norm_query[None], database, query.T, alpha=2.0).argmax(dim=1)
    query_index = torch.arange(num_query)
    keep = database_to_query[query_to_database] == query_index
    # distances as the metric defines them: squared for L2 (thresholds squared to match)
    nearest = (norm_query - best.values[:, 0]).clamp_min(0.0)
    power = 1 if binary else 2
    if ratio_test is not None and num_database >= 2:
        second = (norm_query - best.values[:, 1]).clamp_min(0.0)
        keep &= nearest < (ratio_test**power) * second
    if max_distance is not None:
        keep &= nearest < max_distance**power
    return torch.stack([query_index[keep], query_to_database[keep]], dim=1).numpy().astype(np.int64)


class MutualNearestNeighbourMatcher:
    def __init__(self, config: FeatureConfig):
        self.config = config
        self.binary = LOCAL_FEATURES[config.extractor].binary

    def __call__(self, query: LocalFeatures, database: LocalFeatures) -> np.ndarray:
        if len(query) == 0 or len(database) == 0:
            return NO_MATCHES
        with torch.inference_mode():
            return mutual_nearest_neighbours(
                _as_matrix(query.descriptors, self.binary),
                _as_matrix(database.descriptors, self.binary),
                self.binary,
                self.config.ratio_test,
                self.config.max_descriptor_distance,
            )


class LighterGlueMatcher:
    """XFeat's LighterGlue (kornia's LightGlue with the wheel's weights), one pair per call, on
    ``device`` (default: the setting ``VLOC_DEVICE``; a CUDA device torch cannot see is refused)."""

    def __init__(self, config: FeatureConfig, device: str | None = None):
        from services.descriptor.runtime import torch_device
        from services.rerank.xfeat import load_lighterglue

        self.config = config
        self.device = torch_device(device or Settings().device)
        self._model = load_lighterglue(config.lighterglue_min_confidence, str(self.device))

    def _side(self, features: LocalFeatures) -> dict:
        def tensor(values: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32))[None].to(self.device)

        return {
            "keypoints": tensor(features.keypoints),
            "descriptors": tensor(features.descriptors),
            "image_size": torch.tensor([features.image_size], dtype=torch.float32, device=self.device),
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
