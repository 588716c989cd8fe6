"""`Calibration.updated`: a map's curve re-fit on geotagged queries with itself as the prior.
The oracle is the curve the examples are drawn from, not the code: outcomes are Bernoulli draws
of a known logistic, and the updated curve is judged on fresh draws it was not fit on."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.calibration import UPDATE_STRENGTHS, Calibration
from services.common.errors import InvalidInput


def draws(rng, n: int, bias: float, slope: float = 3.0):
    """``n`` evidences and outcomes of P(right) = sigmoid(bias + slope * x), x ~ N(0, 1)."""
    x = rng.normal(size=n)
    return x, rng.random(n) < 1 / (1 + np.exp(-(bias + slope * x)))


@pytest.fixture(scope="module")
def map_curve():
    """The build's curve: fit on 2000 draws of a stage right 73 % of the time at zero evidence."""
    x, right = draws(np.random.default_rng(0), 2000, bias=1.0)
    return Calibration.fit({"margin": x}, right)


def test_ten_queries_that_agree_with_the_map_keep_its_curve(map_curve):
    rng = np.random.default_rng(1)
    fresh_x, fresh_right = draws(rng, 5000, bias=1.0)
    truth = float(fresh_right.mean())
    gaps_alone, gaps_updated, strengths = [], [], []
    for _ in range(20):
        x, right = draws(rng, 10, bias=1.0)
        alone = Calibration.fit({"margin": x}, right)
        updated, strength = map_curve.updated({"margin": x}, right)
        assert (updated.n, updated.positives) == (10, int(right.sum()))  # the prior's pseudo-examples are not data
        gaps_alone.append(abs(float(np.mean(alone.probability(margin=fresh_x))) - truth))
        gaps_updated.append(abs(float(np.mean(updated.probability(margin=fresh_x))) - truth))
        strengths.append(strength)
    # ten outcomes alone swing the curve; with the map's as prior it stays within a few points
    assert np.median(strengths) >= 50
    assert np.mean(gaps_updated) < 0.03 < np.mean(gaps_alone)


def test_many_queries_that_disagree_with_the_map_are_followed(map_curve):
    """A map whose queries are harder than its pseudo-queries (another season): right 27 % at
    zero evidence where the map's curve says 73 %."""
    rng = np.random.default_rng(2)
    fresh_x, fresh_right = draws(rng, 5000, bias=-1.0)
    x, right = draws(rng, 300, bias=-1.0)
    updated, strength = map_curve.updated({"margin": x}, right)
    # the one-standard-error rule keeps what 300 outcomes cannot reject: the map's curve as 50 of them
    assert strength <= 50
    truth = fresh_right.mean()
    stated = {
        name: float(np.mean(curve.probability(margin=fresh_x)))
        for name, curve in [("map", map_curve), ("updated", updated)]
    }
    assert stated["map"] - truth > 0.2  # the map says 0.62 where 0.39 are right
    assert (
        abs(stated["updated"] - truth) < abs(stated["map"] - truth) / 3
    )  # two thirds of the way to the truth, or more


def test_a_rare_success_over_stated_never_outweighs_the_queries():
    """Nordland's case: right 5 % of the time where the map's curve says 10 %. Each query says
    little (an over-confidence of 0.05 at that rate costs a hundredth of a nat), so
    cross-validation cannot reject even a curve weighed as 500 queries; capped at as many as the
    queries, the fit moves at least half-way from the map's curve to the queries' own."""
    x, right = draws(np.random.default_rng(0), 4000, bias=-2.6, slope=1.0)
    map_curve = Calibration.fit({"margin": x}, right)
    rng = np.random.default_rng(5)
    fresh_x, _ = draws(rng, 20000, bias=-3.2, slope=1.0)
    for _ in range(8):
        x, right = draws(rng, 300, bias=-3.2, slope=1.0)
        updated, strength = map_curve.updated({"margin": x}, right)
        assert strength <= 300
        stated = [
            float(np.mean(c.probability(margin=fresh_x)))
            for c in (map_curve, updated, Calibration.fit({"margin": x}, right))
        ]
        assert stated[0] > 0.1 > stated[2]
        assert abs(stated[1] - stated[2]) <= 0.5 * abs(stated[0] - stated[2]), stated


def test_the_chosen_strength_is_one_of_the_grid_and_the_curve_stays_monotone(map_curve):
    x, right = draws(np.random.default_rng(3), 40, bias=0.0, slope=-1.0)  # evidence that predicts failure
    updated, strength = map_curve.updated({"margin": x}, right)
    assert strength in UPDATE_STRENGTHS
    assert all(w >= 0 for w in updated.weights)


def test_new_evidence_beside_the_curves_own_is_fit_too():
    """A re-ranking curve built on inliers alone, updated on queries whose evidence also has the
    place margin (a newer vloc): the new curve reads both."""
    rng = np.random.default_rng(4)
    inliers = rng.integers(5, 200, size=400)
    place_margin = rng.normal(size=400)
    right = rng.random(400) < 1 / (1 + np.exp(-(2.5 * place_margin)))
    old = Calibration.fit({"inliers": inliers}, right, {"inliers": "log1p"})
    updated, _ = old.updated({"inliers": inliers, "place_margin": place_margin}, right, {"inliers": "log1p"})
    assert updated.features == ("inliers", "place_margin") and updated.transforms == ("log1p", "identity")
    assert updated.weights[1] > 1.0


def test_an_update_without_the_curves_own_evidence_says_which_is_missing(map_curve):
    with pytest.raises(InvalidInput, match="margin"):
        map_curve.updated({"inliers": np.arange(10)}, np.ones(10, dtype=bool))
