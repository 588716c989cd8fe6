"""A new local feature is one extractor plus one entry in ``LOCAL_FEATURES``: nothing else in
the re-rank stage names the features it knows. Shi-Tomasi corners described by SIFT (a feature
vloc does not ship) go through config validation, extraction, matching, MAGSAC verification and
the map's feature store on the real DSC_0410/0411 pair."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.common.errors import InvalidOption
from services.common.images import read_image_file
from services.rerank import FeatureCacheReader, FeatureCacheWriter, FeatureConfig, LocalFeatures, Reranker
from services.rerank.features import LOCAL_FEATURES, LocalFeatureSpec, downscale


class CornerSiftExtractor:
    def __init__(self, config: FeatureConfig):
        self.config = config
        self._detector = cv2.GFTTDetector_create(maxCorners=config.max_keypoints, qualityLevel=0.001, minDistance=4)
        self._describer = cv2.SIFT_create()

    def __call__(self, rgb: np.ndarray) -> LocalFeatures:
        work = downscale(rgb, self.config.max_image_size)
        gray = cv2.cvtColor(work, cv2.COLOR_RGB2GRAY)
        keypoints = [cv2.KeyPoint(k.pt[0], k.pt[1], 16.0, -1, k.response) for k in self._detector.detect(gray)]
        keypoints, descriptors = self._describer.compute(gray, keypoints)
        scores = np.array([k.response for k in keypoints], np.float32)
        keep = np.argsort(-scores, kind="stable")[: self.config.max_keypoints]
        xy = np.array([k.pt for k in keypoints], np.float32)[keep].astype(np.float16).astype(np.float32)
        return LocalFeatures(
            xy, descriptors[keep], scores[keep], (work.shape[1], work.shape[0]), (rgb.shape[1], rgb.shape[0])
        )


@pytest.fixture
def corners(monkeypatch):
    monkeypatch.setitem(
        LOCAL_FEATURES,
        "corner-sift",
        LocalFeatureSpec(CornerSiftExtractor, 128, "uint8", "SIFT values are integers 0..255"),
    )
    return FeatureConfig(name="corner-sift", extractor="corner-sift", descriptor_storage="uint8")


def test_a_registered_feature_verifies_a_real_pair_and_round_trips_the_store(corners, shared_data, tmp_path):
    pairs = shared_data / "pairs"
    query, database = (read_image_file(pairs / name) for name in ("DSC_0410.JPG", "DSC_0411.JPG"))
    reranker = Reranker(corners)
    database_features = reranker.extract(database)
    fresh = reranker.verify_pair(reranker.extract(query), database_features)[0]
    assert fresh.verified and fresh.inliers >= 100, fresh  # the same scene seen twice: hundreds of inliers

    with FeatureCacheWriter(tmp_path / "store", corners, 128) as writer:
        writer.add("0", database_features)
    cached = Reranker(corners, FeatureCacheReader(tmp_path / "store")).rerank(query, ["0"]).best
    assert cached.inliers == fresh.inliers  # bits stored as they are: the same verdict from the cache


def test_an_unregistered_feature_or_wrong_storage_is_named(corners):
    with pytest.raises(InvalidOption, match="unknown local feature extractor 'surf'.*corner-sift"):
        FeatureConfig(name="surf", extractor="surf")
    with pytest.raises(InvalidOption, match="corner-sift descriptors are stored as uint8"):
        FeatureConfig(name="c", extractor="corner-sift", descriptor_storage="float16")
    with pytest.raises(InvalidOption, match="corner-sift features are matched with mnn, not lighterglue"):
        FeatureConfig(name="c", extractor="corner-sift", descriptor_storage="uint8", matcher="lighterglue")
