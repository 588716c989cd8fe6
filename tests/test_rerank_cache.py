"""The database feature store: round trip, size, refusal of mismatched or broken stores, and
re-ranking through it against re-extracting both images per pair."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.common.errors import InvalidInput, MapFormatError, NotFound
from services.common.images import read_image_file
from services.rerank import FeatureCacheReader, FeatureCacheWriter, Reranker, fit_inlier_calibration, get_preset
from services.rerank.features import OpenCVExtractor, downscale

NAMES = ("DSC_0410.JPG", "DSC_0411.JPG", "sacre_coeur1.jpg", "sacre_coeur2.jpg")
# bytes per keypoint: float16 x, y + float16 score + the descriptor (docs/rerank.md)
BYTES_PER_KEYPOINT = {"sift": 4 + 2 + 128, "xfeat-lighterglue": 4 + 2 + 64 * 2}


@pytest.fixture(scope="module")
def images(shared_data):
    return {name: read_image_file(shared_data / "pairs" / name) for name in NAMES}


@pytest.fixture(scope="module", params=["sift", "xfeat-lighterglue"])
def store(request, images, tmp_path_factory):
    """A store of the four pair images for one preset, and the features that went into it."""
    reranker = Reranker(request.param)
    features = {name: reranker.extract(rgb) for name, rgb in images.items()}
    directory = tmp_path_factory.mktemp(request.param) / "local_features"
    with FeatureCacheWriter(directory, reranker.config, reranker.extract.descriptor_dim) as writer:
        for name, feature in features.items():
            writer.add(name, feature)
    return request.param, features, FeatureCacheReader(directory)


def test_round_trip_is_equal_within_float16(store):
    preset, written, reader = store
    assert reader.ids == list(NAMES)
    for name, original in written.items():
        cached = reader.get(name)
        assert cached.image_size == original.image_size and cached.original_size == original.original_size
        # extractors round keypoints and float descriptors to float16 already, SIFT values are
        # integers 0..255 stored as uint8: these come back exactly
        np.testing.assert_array_equal(cached.keypoints, original.keypoints)
        np.testing.assert_array_equal(cached.descriptors, original.descriptors)
        np.testing.assert_allclose(cached.scores, original.scores, rtol=1e-3, atol=1e-6)


def test_extracted_keypoints_are_within_float16_of_the_detector(images):
    # the rounding that makes the round trip exact moves a point by at most 0.25 px (< 1024 px)
    extractor = OpenCVExtractor(get_preset("sift"))
    gray = cv2.cvtColor(downscale(images["DSC_0410.JPG"], 1024), cv2.COLOR_RGB2GRAY)
    raw = np.array([kp.pt for kp in cv2.SIFT_create(nfeatures=2048).detect(gray, None)], dtype=np.float32)
    rounded = extractor(images["DSC_0410.JPG"]).keypoints
    nearest = np.abs(rounded[:, None, :] - raw[None, :, :]).max(axis=2).min(axis=1)
    assert nearest.max() <= 0.25 and nearest.max() > 0


def test_bytes_per_image_is_as_documented(store):
    preset, written, reader = store
    keypoints = sum(len(f) for f in written.values())
    ids = sum(len(name) + 1 for name in written)
    expected = keypoints * BYTES_PER_KEYPOINT[preset] + len(written) * 16 + (len(written) + 1) * 8 + ids
    assert reader.header["total_bytes"] == expected
    assert reader.bytes_per_image == pytest.approx(expected / len(written))
    assert reader.header["num_keypoints"] == keypoints


def test_rerank_through_the_store_matches_re_extracting(store, images):
    preset, written, reader = store
    reranker = Reranker(preset, reader)
    query = "DSC_0410.JPG"
    result = reranker.rerank(images[query], ["sacre_coeur1.jpg", "DSC_0411.JPG", "sacre_coeur2.jpg"])
    assert [v.image_id for v in result.verifications][0] == "DSC_0411.JPG"
    assert result.best is not None and result.best.image_id == "DSC_0411.JPG"
    assert [v.inliers for v in result.verifications] == sorted((v.inliers for v in result.verifications), reverse=True)
    assert set(result.timings_ms) == {"query_extraction", "loading", "matching", "verification", "total"}
    assert result.timings_ms["query_extraction"] > 0
    for verification in result.verifications:
        fresh = reranker.verify_pair(reranker.extract(images[query]), reranker.extract(images[verification.image_id]))[
            0
        ]
        assert (verification.matches, verification.inliers) == (fresh.matches, fresh.inliers)


def test_calibration_gives_confidence_to_verifications(store, images):
    preset, _, reader = store
    calibration = fit_inlier_calibration([0, 5, 10, 12, 40, 80, 200, 400], [0, 0, 0, 0, 1, 1, 1, 1])
    result = Reranker(preset, reader, calibration).rerank(images["DSC_0410.JPG"], ["DSC_0411.JPG", "sacre_coeur1.jpg"])
    confident, doubtful = result.verifications
    assert confident.confidence > 0.9 > 0.5 > doubtful.confidence


def test_a_store_from_another_extraction_is_refused(store):
    preset, _, reader = store
    other = get_preset(preset, max_keypoints=1000)
    with pytest.raises(MapFormatError):
        Reranker(other, reader)


def test_the_matcher_may_change_but_not_the_extractor(store, images):
    preset, _, reader = store
    if preset == "sift":  # RootSIFT descriptors differ from the stored SIFT ones
        with pytest.raises(MapFormatError):
            Reranker("rootsift", reader)
    else:  # XFeat's mutual-NN matcher reads the same features as LighterGlue
        result = Reranker("xfeat-mnn", reader).rerank(images["DSC_0410.JPG"], ["DSC_0411.JPG"])
        assert result.best is not None and result.best.inliers > 400


def test_unknown_candidate_is_not_found(store, images):
    preset, _, reader = store
    with pytest.raises(NotFound):
        Reranker(preset, reader).rerank(images["DSC_0410.JPG"], ["no-such-image"])


def test_unfinished_and_truncated_stores_are_refused(tmp_path, images):
    config = get_preset("orb")
    reranker = Reranker(config)
    with pytest.raises(RuntimeError):
        with FeatureCacheWriter(tmp_path / "interrupted", config, 32) as writer:
            writer.add("a", reranker.extract(images["DSC_0410.JPG"]))
            raise RuntimeError("build killed")
    with pytest.raises(MapFormatError):
        FeatureCacheReader(tmp_path / "interrupted")

    with FeatureCacheWriter(tmp_path / "complete", config, 32) as writer:
        writer.add("a", reranker.extract(images["DSC_0410.JPG"]))
    descriptors = tmp_path / "complete" / "descriptors.uint8"
    descriptors.write_bytes(descriptors.read_bytes()[:-32])
    with pytest.raises(MapFormatError):
        FeatureCacheReader(tmp_path / "complete")


def test_writer_refuses_bad_input(tmp_path, images):
    config = get_preset("sift")
    features = Reranker(config).extract(images["DSC_0410.JPG"])
    with FeatureCacheWriter(tmp_path / "store", config, 128) as writer:
        writer.add("a", features)
        with pytest.raises(InvalidInput):
            writer.add("a", features)
        with pytest.raises(InvalidInput):
            writer.add("b\nc", features)
        features.descriptors = features.descriptors + 0.5  # not integers: uint8 would lose them
        with pytest.raises(InvalidInput):
            writer.add("b", features)
    with pytest.raises(InvalidInput):
        FeatureCacheWriter(tmp_path / "store", config, 128)
