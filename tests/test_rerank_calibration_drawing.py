"""The re-ranking's calibration (its evidence, the fit) and the match picture."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from services.common.calibration import Calibration
from services.common.datasets import ImageRecord
from services.common.errors import InvalidInput
from services.common.images import read_image_file
from services.common.mapstore import ImageTable
from services.rerank import Reranker, draw_verification_png, fit_inlier_calibration
from services.rerank.calibration import fit_rerank_calibration, rerank_evidence


def sample(rng, size=400):
    """Inlier counts like the measured ones: wrong candidates ~ 5-20, right ones 20-600."""
    correct = rng.random(size) < 0.4
    inliers = np.where(correct, rng.lognormal(np.log(80), 1.0, size), rng.poisson(10, size)).round()
    return inliers, correct


def test_fit_is_monotone_and_separates():
    inliers, correct = sample(np.random.default_rng(0))
    calibration = fit_inlier_calibration(inliers, correct)
    curve = calibration.probability(inliers=np.arange(0, 2000))
    assert np.all((curve >= 0) & (curve <= 1))
    assert np.all(np.diff(curve) >= 0)
    assert calibration.probability(inliers=5) < 0.1 and calibration.probability(inliers=300) > 0.95
    predicted = calibration.probability(inliers=inliers) > 0.5
    assert (predicted == correct).mean() > 0.9


def test_separable_data_gives_a_finite_curve():
    calibration = fit_inlier_calibration([1, 3, 8, 60, 100, 300], [0, 0, 0, 1, 1, 1])
    assert np.isfinite(calibration.weights[0]) and 0 < calibration.weights[0] < 100
    assert calibration.probability(inliers=3) < 0.5 < calibration.probability(inliers=60)


def test_decreasing_evidence_never_makes_confidence_drop():
    # a (nonsensical) set where more inliers came with more errors: the slope is held at 0, and
    # the constant is the success rate shrunk by the prior's pseudo-observations: (2 + 1) / (6 + 2)
    calibration = fit_inlier_calibration([100, 200, 300, 1, 2, 3], [0, 0, 0, 1, 1, 0])
    assert calibration.weights == (0.0,)
    assert (
        calibration.probability(inliers=0)
        == pytest.approx(calibration.probability(inliers=1000))
        == pytest.approx(3 / 8)
    )


def test_round_trip_through_a_dict():
    calibration = fit_inlier_calibration(*sample(np.random.default_rng(1)))
    again = Calibration.from_dict(calibration.to_dict())
    assert again == calibration
    with pytest.raises(InvalidInput, match="unknown calibration kind 'isotonic'"):
        Calibration.from_dict({"kind": "isotonic"})


def test_a_curve_stored_before_the_shared_type_reads_the_same():
    """Format-1 maps stored the re-ranking curve as intercept + slope * log1p(inliers)."""
    legacy = Calibration.from_dict(
        {"kind": "logistic-log1p-inliers", "intercept": -4.0, "slope": 1.5, "num_samples": 60}
    )
    inliers = np.array([0, 10, 50, 400])
    assert np.allclose(legacy.probability(inliers=inliers), 1 / (1 + np.exp(-(-4.0 + 1.5 * np.log1p(inliers)))))


def test_one_class_is_refused():
    with pytest.raises(InvalidInput, match="both correct and wrong"):
        fit_inlier_calibration([1, 2, 3], [1, 1, 1])


def street(*east_m: float) -> ImageTable:
    """Database images along one street, ``east_m`` metres east of a point in UTM zone 32."""
    return ImageTable.from_records(
        [ImageRecord(f"{i}.jpg", 45.0, 7.6, 394_000.0 + e, 4_990_000.0, 32, "T") for i, e in enumerate(east_m)]
    )


def test_the_place_margin_is_over_the_best_candidate_beyond_the_radius():
    """Worked by hand: the best (image 0, 120 inliers) against the best candidate more than 25 m
    from it; candidates within 25 m are the same place, however many inliers they have."""
    table = street(0.0, 10.0, 30.0, 60.0)
    evidence = rerank_evidence(table, [0, 1, 2, 3], [120, 110, 40, 60], radius_m=25.0)
    assert evidence == {"inliers": 120.0, "place_margin": pytest.approx(np.log(121 / 61))}
    # distances are from the best (image 2, at 30 m): image 1 is 20 m from it, the same place
    assert rerank_evidence(table, [2, 3, 1, 0], [90, 50, 85, 20], radius_m=25.0)["place_margin"] == pytest.approx(
        np.log(91 / 51)
    )
    # no rival place among the candidates: the margin over a rival with no inliers
    assert rerank_evidence(table, [0, 1], [120, 110], radius_m=25.0)["place_margin"] == pytest.approx(np.log(121))
    with pytest.raises(InvalidInput, match="2 candidates and 1 inlier"):
        rerank_evidence(table, [0, 1], [120], radius_m=25.0)


def test_a_look_alike_place_lowers_the_confidence_that_inliers_alone_would_give():
    """Answers with the same inlier count, one with a rival place almost as well verified (a
    repeated corridor), one with none: fit on evidence where look-alikes were wrong more often,
    the first is the less sure; an inlier-only curve cannot tell them apart."""
    rng = np.random.default_rng(0)
    inliers = rng.integers(30, 300, 400).astype(float)
    rival = inliers * rng.uniform(0.0, 1.0, 400)
    margin = np.log1p(inliers) - np.log1p(rival)
    right = rng.random(400) < 1 / (1 + np.exp(-(3.0 * margin - 0.5)))
    both = fit_rerank_calibration({"inliers": inliers, "place_margin": margin}, right)
    aliased, distinct = (both.probability(inliers=150.0, place_margin=m) for m in (0.05, 2.0))
    assert aliased < 0.6 < 0.9 < distinct
    alone = fit_inlier_calibration(inliers, right)
    assert alone.probability(inliers=150.0, place_margin=0.05) == alone.probability(inliers=150.0, place_margin=2.0)


def test_png_decodes_at_the_expected_size(shared_data):
    query = read_image_file(shared_data / "pairs" / "DSC_0410.JPG")
    database = read_image_file(shared_data / "pairs" / "sacre_coeur1.jpg")  # another aspect ratio
    reranker = Reranker("orb")
    verification = reranker.verify_pair(
        reranker.extract(query), reranker.extract(read_image_file(shared_data / "pairs" / "DSC_0411.JPG"))
    )[0]
    png = draw_verification_png(query, database, verification, height=300)
    decoded = Image.open(io.BytesIO(png))
    assert decoded.format == "PNG" and decoded.mode == "RGB"
    expected_width = round(query.shape[1] * 300 / query.shape[0]) + round(database.shape[1] * 300 / database.shape[0])
    assert decoded.size == (expected_width, 300)
    # the lines are drawn: the picture differs from the two images side by side
    pixels = np.asarray(decoded)
    assert pixels.std() > 0 and verification.inliers > 0
