"""Inlier-count calibration and the match picture."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from services.common.errors import InvalidInput
from services.common.images import read_image_file
from services.rerank import InlierCalibration, Reranker, draw_verification_png


def sample(rng, size=400):
    """Inlier counts like the measured ones: wrong candidates ~ 5-20, right ones 20-600."""
    correct = rng.random(size) < 0.4
    inliers = np.where(correct, rng.lognormal(np.log(80), 1.0, size), rng.poisson(10, size)).round()
    return inliers, correct


def test_fit_is_monotone_and_separates():
    inliers, correct = sample(np.random.default_rng(0))
    calibration = InlierCalibration.fit(inliers, correct)
    curve = calibration.confidence(np.arange(0, 2000))
    assert np.all((curve >= 0) & (curve <= 1))
    assert np.all(np.diff(curve) >= 0)
    assert calibration.confidence(5) < 0.1 and calibration.confidence(300) > 0.95
    predicted = calibration.confidence(inliers) > 0.5
    assert (predicted == correct).mean() > 0.9


def test_separable_data_gives_a_finite_curve():
    calibration = InlierCalibration.fit([1, 3, 8, 60, 100, 300], [0, 0, 0, 1, 1, 1])
    assert np.isfinite(calibration.slope) and 0 < calibration.slope < 100
    assert calibration.confidence(3) < 0.5 < calibration.confidence(60)


def test_decreasing_evidence_never_makes_confidence_drop():
    # a (nonsensical) set where more inliers came with more errors: the slope is held at 0
    calibration = InlierCalibration.fit([100, 200, 300, 1, 2, 3], [0, 0, 0, 1, 1, 0])
    assert calibration.slope == 0.0
    assert calibration.confidence(0) == pytest.approx(calibration.confidence(1000)) == pytest.approx(1 / 3)


def test_round_trip_through_a_dict():
    calibration = InlierCalibration.fit(*sample(np.random.default_rng(1)))
    again = InlierCalibration.from_dict(calibration.to_dict())
    assert again == calibration
    with pytest.raises(InvalidInput):
        InlierCalibration.from_dict({"kind": "isotonic"})


def test_one_class_is_refused():
    with pytest.raises(InvalidInput):
        InlierCalibration.fit([1, 2, 3], [1, 1, 1])


def test_png_decodes_at_the_expected_size(shared_data):
    query = read_image_file(shared_data / "pairs" / "DSC_0410.JPG")
    database = read_image_file(shared_data / "pairs" / "sacre_coeur1.jpg")  # another aspect ratio
    reranker = Reranker("orb")
    verification = reranker.verify_pair(reranker.extract(query), reranker.extract(read_image_file(shared_data / "pairs" / "DSC_0411.JPG")))[0]
    png = draw_verification_png(query, database, verification, height=300)
    decoded = Image.open(io.BytesIO(png))
    assert decoded.format == "PNG" and decoded.mode == "RGB"
    expected_width = round(query.shape[1] * 300 / query.shape[0]) + round(database.shape[1] * 300 / database.shape[0])
    assert decoded.size == (expected_width, 300)
    # the lines are drawn: the picture differs from the two images side by side
    pixels = np.asarray(decoded)
    assert pixels.std() > 0 and verification.inliers > 0
