"""The shared calibration's shrinkage, split-conformal accuracy radius and reliability report,
checked against distributions whose answer is known in closed form (not against the code's own
output): a radius fit on some draws must hold for its stated share of fresh draws."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.calibration import (
    AccuracyRadius,
    Calibration,
    conformal_quantile,
    min_conformal_samples,
    radius_coverage,
    reliability,
)
from services.common.errors import InvalidInput


def test_conformal_radius_holds_for_its_share_of_fresh_errors():
    rng = np.random.default_rng(1)
    scale = 7.0
    radius = AccuracyRadius.fit(rng.exponential(scale, 200), coverage=0.9)
    # the exponential's 90% quantile is scale * ln 10; a conformal radius from 200 draws is near it
    assert radius.radius() == pytest.approx(scale * np.log(10), rel=0.25)
    fresh = rng.exponential(scale, 20000)
    covered = (fresh <= radius.radius()).mean()
    assert 0.87 <= covered <= 0.97
    # averaged over many calibration draws the guarantee is >= 90% (split conformal is exact in mean)
    shares = [(fresh <= conformal_quantile(rng.exponential(scale, 30), 0.9)).mean() for _ in range(300)]
    assert np.mean(shares) >= 0.895


def test_radius_per_score_bin_is_tighter_where_the_evidence_is_strong():
    rng = np.random.default_rng(2)

    def draw(n):
        score = rng.uniform(0, 1, n)
        # errors shrink tenfold from the weakest to the strongest score
        return score, np.abs(rng.normal(0, 1, n)) * (20.0 - 18.0 * score)

    score, errors = draw(600)
    radius = AccuracyRadius.fit(errors, 0.9, scores=score, feature="margin", bins=3)
    assert len(radius.radii_m) == 3 and radius.counts == (200, 200, 200)
    assert radius.radius(0.95) < radius.radius(0.5) < radius.radius(0.05)
    fresh_score, fresh_errors = draw(30000)
    stated = radius.radius(fresh_score)
    for lo, hi in ((0, 1 / 3), (1 / 3, 2 / 3), (2 / 3, 1)):  # the coverage holds within each bin
        inside = (fresh_score >= lo) & (fresh_score < hi)
        assert (fresh_errors[inside] <= stated[inside]).mean() >= 0.86
    # a residual-like score (lower is better) is read the other way round
    flipped = AccuracyRadius.fit(errors, 0.9, scores=-score, feature="residual", higher_is_better=False)
    assert flipped.radius(-0.95) == pytest.approx(radius.radius(0.95))
    assert AccuracyRadius.from_dict(radius.to_dict()) == radius


def test_radius_refuses_too_few_errors_and_merges_bins_it_cannot_fill():
    assert min_conformal_samples(0.9) == 9 and min_conformal_samples(0.68) == 3
    with pytest.raises(InvalidInput, match="at least 9"):
        AccuracyRadius.fit(np.ones(8), 0.9)
    # 20 errors at 90%: room for two bins of 10, not three
    merged = AccuracyRadius.fit(np.arange(20.0), 0.9, scores=np.arange(20.0), feature="s", bins=3)
    assert len(merged.radii_m) == 2
    with pytest.raises(InvalidInput, match="no finite radius"):
        AccuracyRadius.fit(np.r_[np.ones(9), np.inf], 0.9, scores=np.arange(10.0), feature="s")
    with pytest.raises(InvalidInput, match="needs the score"):
        merged.radius()


def test_shrinkage_keeps_a_one_outcome_split_off_0_and_1():
    rng = np.random.default_rng(3)
    margin = rng.uniform(0.0, 0.3, 17)
    all_right = Calibration.fit({"margin": margin}, np.ones(17, bool))
    all_wrong = Calibration.fit({"margin": margin}, np.zeros(17, bool))
    p_right = all_right.probability(margin=margin)
    p_wrong = all_wrong.probability(margin=margin)
    # Laplace's rule at the mean evidence: (17 + 1) / (17 + 2) and 1 / 19
    assert all_right.probability(margin=margin.mean()) == pytest.approx(18 / 19, abs=0.02)
    assert all_wrong.probability(margin=margin.mean()) == pytest.approx(1 / 19, abs=0.02)
    assert 0.5 < p_right.min() and p_right.max() < 0.99
    assert 0.01 < p_wrong.min() and p_wrong.max() < 0.5
    unshrunk = Calibration.fit({"margin": margin}, np.ones(17, bool), prior_strength=0)
    assert unshrunk.probability(margin=margin).min() > 0.999  # what the prior prevents
    assert Calibration.from_dict(all_right.to_dict()) == all_right


def test_reliability_report_by_hand():
    confidence = [0.05, 0.15, 0.85, 0.95, 0.95]
    correct = [False, True, True, True, False]
    report = reliability(confidence, correct, bins=10)
    assert report["n"] == 5 and report["fraction_right"] == pytest.approx(0.6)
    assert report["gap"] == pytest.approx(abs(0.59 - 0.6))
    # bins: [0.0,0.1) 0.05 vs 0; [0.1,0.2) 0.15 vs 1; [0.8,0.9) 0.85 vs 1; [0.9,1.0] 0.95 vs 0.5
    assert report["ece"] == pytest.approx((0.05 + 0.85 + 0.15 + 2 * 0.45) / 5)
    assert [b["n"] for b in report["bins"]] == [1, 1, 1, 2]
    assert radius_coverage([1.0, 5.0, np.inf], [2.0, 4.0, 10.0]) == {
        "n": 3,
        "held": 1,
        "coverage": pytest.approx(1 / 3),
        "median_radius_m": 4.0,
    }


def test_draws_of_one_image_weighed_as_one_count_as_that_image():
    """Each example drawn twice at weight 1/2 is the same evidence as drawn once: the same fit,
    and the prior keeps the pull it has against 17 images (18/19 at the mean), not against 34
    draws (35/36)."""
    rng = np.random.default_rng(5)
    margin = rng.uniform(0.0, 0.3, 17)
    right = rng.uniform(size=17) < 0.3 + 2 * margin
    once = Calibration.fit({"margin": margin}, right)
    twice = Calibration.fit({"margin": np.r_[margin, margin]}, np.r_[right, right], sample_weight=np.full(34, 0.5))
    grid = np.linspace(0.0, 0.3, 7)
    assert twice.probability(margin=grid) == pytest.approx(once.probability(margin=grid), abs=1e-6)
    all_right = Calibration.fit({"margin": np.r_[margin, margin]}, np.ones(34, bool), sample_weight=np.full(34, 0.5))
    assert all_right.probability(margin=margin.mean()) == pytest.approx(18 / 19, abs=0.02)
    with pytest.raises(InvalidInput):
        Calibration.fit({"margin": margin}, right, sample_weight=np.zeros(17))
