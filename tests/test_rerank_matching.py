"""Local features, matching and verification on real photos (shared/data/pairs and landmarks).

The thresholds are the counts measured on these images (docs/rerank.md) with a margin of about
25%: they catch a broken extractor, matcher or verifier without flaking on BLAS differences.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.common.errors import InvalidOption
from services.common.images import read_image_file
from services.rerank import FeatureConfig, Reranker, get_preset


@pytest.fixture(scope="module")
def images(shared_data):
    pairs = shared_data / "pairs"
    return {
        name: read_image_file(pairs / name)
        for name in ("DSC_0410.JPG", "DSC_0411.JPG", "sacre_coeur1.jpg", "sacre_coeur2.jpg")
    }


@pytest.fixture(scope="module")
def sift():
    return Reranker("sift")


@pytest.fixture(scope="module")
def xfeat():
    return Reranker("xfeat-lighterglue")


def verify(reranker, first, second):
    return reranker.verify_pair(reranker.extract(first), reranker.extract(second))[0]


def rotate(rgb, degrees):
    height, width = rgb.shape[:2]
    return cv2.warpAffine(rgb, cv2.getRotationMatrix2D((width / 2, height / 2), degrees, 1.0), (width, height))


TRANSFORMS = {
    "rotated 90": lambda rgb: cv2.rotate(rgb, cv2.ROTATE_90_CLOCKWISE),
    "rotated 15": lambda rgb: rotate(rgb, 15),
    "half size": lambda rgb: cv2.resize(rgb, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA),
    "darkened": lambda rgb: (rgb * 0.3).astype(np.uint8),
}


# measured: SIFT 325 inliers of 396 matches; XFeat+LighterGlue 561 of 712
@pytest.mark.parametrize(
    "preset, at_least", [("sift", 250), ("orb", 150), ("xfeat-mnn", 420), ("xfeat-lighterglue", 420)]
)
def test_matching_pair_verifies_with_many_inliers(images, preset, at_least):
    verification = verify(Reranker(preset), images["DSC_0410.JPG"], images["DSC_0411.JPG"])
    assert verification.verified
    assert verification.inliers >= at_least
    assert verification.inliers <= verification.matches
    assert verification.query_points.shape == verification.database_points.shape == (verification.inliers, 2)


def test_wide_baseline_pair_verifies_with_xfeat_lighterglue(images, xfeat):
    # measured 163 inliers; SIFT finds only ~11 on this pair (see docs/rerank.md), so it is not asserted
    verification = verify(xfeat, images["sacre_coeur1.jpg"], images["sacre_coeur2.jpg"])
    assert verification.verified
    assert verification.inliers >= 120


@pytest.mark.parametrize("preset", ["sift", "xfeat-lighterglue"])
@pytest.mark.parametrize("first, second", [("sacre_coeur1.jpg", "DSC_0410.JPG"), ("sacre_coeur2.jpg", "DSC_0411.JPG")])
def test_non_matching_pair_stays_below_the_threshold(images, preset, first, second):
    # measured at most 10 (SIFT, threshold 20) and 10 (XFeat, threshold 25)
    reranker = Reranker(preset)
    verification = verify(reranker, images[first], images[second])
    assert not verification.verified
    assert verification.inliers < reranker.config.min_inliers


def test_different_landmarks_stay_below_the_threshold(shared_data, sift):
    database = shared_data / "landmarks" / "database"
    capitol = read_image_file(next(database.glob("*united_states_capitol*")))
    st_pauls = read_image_file(next(database.glob("*st_pauls_cathedral*")))
    assert not verify(sift, capitol, st_pauls).verified


@pytest.mark.parametrize("transform", list(TRANSFORMS))
def test_sift_keeps_its_inliers_on_a_transformed_copy(images, sift, transform):
    # the real pair with the second photo transformed; measured 242..324 against 325 untouched
    verification = verify(sift, images["DSC_0410.JPG"], TRANSFORMS[transform](images["DSC_0411.JPG"]))
    assert verification.inliers >= 190


@pytest.mark.parametrize("transform", ["rotated 15", "half size", "darkened"])
def test_xfeat_keeps_its_inliers_on_a_transformed_copy(images, xfeat, transform):
    # measured 523..544 against 561 untouched; XFeat is not rotation invariant, so no 90 degrees
    verification = verify(xfeat, images["DSC_0410.JPG"], TRANSFORMS[transform](images["DSC_0411.JPG"]))
    assert verification.inliers >= 400


def test_points_are_in_original_image_pixels(images):
    # DSC_0410 is 1024 wide; at max 512 px the working image is half size, the points are not
    reranker = Reranker(get_preset("sift", max_image_size=512))
    query = reranker.extract(images["DSC_0410.JPG"])
    assert query.image_size == (512, 341) and query.original_size == (1024, 682)
    assert query.keypoints[:, 0].max() < 512
    verification = reranker.verify_pair(query, reranker.extract(images["DSC_0411.JPG"]))[0]
    assert verification.inliers > 50
    assert verification.query_points[:, 0].max() > 512


def test_homography_option_verifies_the_matching_pair(images):
    reranker = Reranker(get_preset("sift", geometric_model="homography", ransac_threshold_px=24.0))
    verification = verify(reranker, images["DSC_0410.JPG"], images["DSC_0411.JPG"])
    assert verification.inliers >= 250  # measured 329


def test_max_keypoints_is_respected(images):
    features = Reranker(get_preset("sift", max_keypoints=300)).extract(images["DSC_0410.JPG"])
    assert len(features) == 300
    assert np.all(np.diff(features.scores) <= 0)  # strongest first


def test_blank_image_gives_no_match(images, sift):
    blank = np.full((480, 640, 3), 127, np.uint8)
    features = sift.extract(blank)
    assert len(features) == 0
    verification = sift.verify_pair(features, sift.extract(images["DSC_0410.JPG"]))[0]
    assert (verification.matches, verification.inliers, verification.verified) == (0, 0, False)


def test_invalid_configurations_are_refused():
    with pytest.raises(InvalidOption):
        FeatureConfig(name="bad", extractor="sift", matcher="lighterglue", descriptor_storage="uint8")
    with pytest.raises(InvalidOption):
        get_preset("superpoint")
    with pytest.raises(InvalidOption):
        get_preset("xfeat-mnn", max_image_size=4096)


def test_degenerate_matches_verify_nothing_instead_of_raising():
    """Nine collinear matches: OpenCV's USAC asserts on such sets; verification must say
    "no inliers", not crash the request."""
    from services.rerank.config import get_preset
    from services.rerank.verification import verify_matches

    points = np.stack([np.linspace(10, 100, 9), np.linspace(10, 100, 9)], axis=1).astype(np.float32)
    for preset in ("sift", "xfeat-mnn"):
        mask = verify_matches(points, points * 1.5 + 3, get_preset(preset))
        assert mask.dtype == bool and len(mask) == 9
