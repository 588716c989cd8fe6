"""D&C heads: they learn on a structured synthetic map, AAMC is compared with CE, confidence is
calibrated and monotone, and a model survives save/load bit for bit."""

from __future__ import annotations

import json

import numpy as np
import pytest
import utm
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.calibration import Calibration
from services.common.errors import InvalidOption, MapFormatError
from services.index.cells import centre_distances_m, localization_recall
from services.index.dnc import DnCConfig, DnCModel, agreement_fraction
from services.index.dnc_train import fit_confidence, train_dnc

ZONE, LETTER = 33, "S"


def structured_map(seed=0, side=40, spacing=6.0, views=10, dim=64, view_noise=1.3, nuisance=4.0):
    """Places on a grid; a place's descriptor is a smooth random field of its position (so
    neighbouring places look alike) plus a per-place offset; views add isotropic noise and a
    strong nuisance in a few directions shared by the whole map (light, season), which a
    nearest-class-mean classifier cannot ignore and a trained head can. Queries are drawn like
    the held-out views so the calibration is tested on its own distribution."""
    rng = np.random.default_rng(seed)
    gx, gy = (v.ravel() * spacing for v in np.meshgrid(np.arange(side), np.arange(side)))
    freqs, phases = rng.normal(0, 1 / 40.0, (32, 2)), rng.uniform(0, 2 * np.pi, 32)
    mixing = rng.standard_normal((32, dim)) / 4
    centres = np.cos(np.outer(gx, freqs[:, 0]) + np.outer(gy, freqs[:, 1]) + phases) @ mixing
    centres += 0.5 * rng.standard_normal(centres.shape)
    nuisance_directions = np.linalg.qr(rng.standard_normal((dim, 4)))[0].T

    def views_of(per_place):
        place = np.repeat(np.arange(len(gx)), per_place)
        east = 500_000 + gx[place] + rng.uniform(-2, 2, len(place))
        north = 4_100_000 + gy[place] + rng.uniform(-2, 2, len(place))
        x = centres[place] + view_noise * rng.standard_normal((len(place), dim))
        x += nuisance * rng.standard_normal((len(place), len(nuisance_directions))) @ nuisance_directions
        lat, lon = utm.to_latlon(east, north, ZONE, LETTER)
        return x.astype(np.float32), east, north, lat, lon

    return views_of(views), views_of(1)


@pytest.fixture(scope="module")
def data():
    return structured_map()


def query_lr(model, queries, n=(1, 5)):
    x, east, north, lat, lon = queries
    cells = model.predict(x, top_n=max(n)).cells
    d = centre_distances_m(model.cells, cells, east, north, np.full(len(x), ZONE), np.full(len(x), LETTER), lat, lon)
    return localization_recall(d, n)


def train(database, **options):
    x, east, north, lat, lon = database
    return train_dnc(x, east, north, np.full(len(x), ZONE), np.full(len(x), LETTER), lat, lon, DnCConfig(**options))


@pytest.fixture(scope="module")
def aamc(data):
    return train(data[0])


def test_aamc_learns_far_above_chance_and_beats_cross_entropy(data, aamc):
    ce = train(data[0], head="ce", lr=1e-2)
    untrained = train(data[0], epochs=0)  # nearest class mean: the prototypes' starting point
    chance = 9 / len(aamc.class_cell)  # a random cell is within 25 m of ~9 of the cells around
    lr_aamc, lr_ce, lr_means = query_lr(aamc, data[1]), query_lr(ce, data[1]), query_lr(untrained, data[1])
    # measured: AAMC 0.83, class means 0.76, CE 0.72 (LR@1; chance 0.05)
    assert lr_aamc[1] > 0.7 and lr_aamc[1] > 10 * chance
    assert lr_aamc[1] > lr_ce[1] + 0.03, (lr_aamc, lr_ce)
    assert lr_aamc[1] > lr_means[1] + 0.03, (lr_aamc, lr_means)  # training helps beyond the class means
    assert all(losses[-1] < losses[0] for losses in aamc.report["loss_per_epoch_per_group"])


def test_prediction_is_well_formed(data, aamc):
    prediction = aamc.predict(data[1][0][:50], top_n=7)
    assert prediction.cells.shape == (50, 7) and np.isin(prediction.cells, aamc.class_cell).all()
    assert np.all(np.diff(prediction.scores, axis=1) <= 1e-6)  # best first
    assert np.all(prediction.probabilities > 0) and np.all(prediction.probabilities.sum(1) <= 1 + 1e-5)
    assert np.all((1 <= prediction.agreement) & (prediction.agreement <= 4))
    assert np.all(prediction.margin >= 0) and np.all((0 <= prediction.confidence) & (prediction.confidence <= 1))


def test_confidence_separates_right_from_wrong_answers(data, aamc):
    x, east, north, lat, lon = data[1]
    prediction = aamc.predict(x, top_n=1)
    d = centre_distances_m(
        aamc.cells, prediction.cells, east, north, np.full(len(x), ZONE), np.full(len(x), LETTER), lat, lon
    )[:, 0]
    right = d <= 25
    # calibrated: on average it says how often it is right; and it ranks right above wrong
    assert abs(prediction.confidence.mean() - right.mean()) < 0.05
    assert prediction.confidence[right].mean() > prediction.confidence[~right].mean() + 0.05
    brier = np.mean((prediction.confidence - right) ** 2)
    assert brier < right.mean() * (1 - right.mean())  # better than always saying the base rate
    assert aamc.calibration.n == aamc.report["heldout_images"] > 0


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-5, 5),
    st.floats(0, 20),
    st.floats(0, 20),
    st.integers(1, 4),
    st.integers(1, 4),
    st.floats(0, 2),
    st.floats(0, 2),
)
def test_calibration_is_monotone(intercept, wa, wm, a1, a2, m1, m2):
    calibration = Calibration(
        ("agreement_fraction", "margin"), (wa, wm), intercept, (0.0, 0.0), (1.0, 1.0), ("identity", "identity")
    )
    (lo_a, hi_a), (lo_m, hi_m) = sorted((a1, a2)), sorted((m1, m2))

    def p(a, m):
        return calibration.probability(agreement_fraction=agreement_fraction(a, 4), margin=m)

    assert p(hi_a, hi_m) >= p(lo_a, lo_m)


def test_fitted_calibration_keeps_weights_non_negative_even_on_anti_correlated_data():
    rng = np.random.default_rng(0)
    agreement = rng.integers(1, 5, 400)
    margin = rng.uniform(0, 0.3, 400)
    localized = agreement <= 2  # perversely, agreement predicts failure here
    calibration = fit_confidence(agreement, margin, localized, n_groups=4)
    assert calibration.weights[0] == 0.0 and calibration.weights[1] >= 0  # agreement held at 0: it predicts failure
    assert Calibration.from_dict(calibration.to_dict()) == calibration


def test_save_load_round_trip_and_determinism(tmp_path, data, aamc):
    meta = aamc.save(tmp_path / "dnc.npz")
    loaded = DnCModel.load(tmp_path / "dnc.npz")
    assert meta["classes"] == len(aamc.class_cell) and meta["calibration"] == aamc.calibration.to_dict()
    assert loaded.manifest_section() == aamc.manifest_section()
    a, b = aamc.predict(data[1][0], 10), loaded.predict(data[1][0], 10)
    for name in ("cells", "probabilities", "scores", "agreement", "margin", "confidence"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_training_is_deterministic_and_subsampling_caps_images_per_cell(data, aamc):
    first = train(data[0], max_train_images_per_cell=5, epochs=1)
    second = train(data[0], max_train_images_per_cell=5, epochs=1)
    assert np.array_equal(first.weights, second.weights) and first.calibration == second.calibration
    assert first.report["train_images"] <= 5 * len(first.class_cell) < aamc.report["train_images"]
    other_seed = train(data[0], max_train_images_per_cell=5, epochs=1, seed=1)
    assert not np.array_equal(other_seed.weights, first.weights)


def test_a_batch_gets_the_same_answer_as_single_queries(data, aamc):
    # the server classifies one query at a time, vloc eval in batches: both must agree
    x = data[1][0][:40]
    batch = aamc.predict(x, top_n=5)
    singles = [aamc.predict(row[None], top_n=5) for row in x]
    for name in ("cells", "probabilities", "scores", "agreement", "margin", "confidence"):
        assert np.allclose(getattr(batch, name), np.concatenate([getattr(p, name) for p in singles]), atol=1e-6), name


def dense_ranking(model, x):
    """Every class scored by a plain product: what the prototype index must reproduce."""
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    scores = x @ model.weights.T + (model.bias if model.bias is not None else 0)
    return np.argsort(-scores, axis=1, kind="stable"), np.sort(scores, axis=1)[:, ::-1]


@pytest.mark.parametrize("head", ["aamc", "ce"])
def test_the_hnsw_shortlist_matches_the_dense_ranking(data, head):
    model = train(data[0], head=head, lr=1e-2 if head == "ce" else 1e-3, epochs=1)
    assert model.config.prototype_index.startswith("HNSW")
    x = data[1][0]
    order, dense_scores = dense_ranking(model, x)
    prediction = model.predict(x, top_n=10)
    top1 = np.mean(prediction.cells[:, 0] == model.class_cell[order[:, 0]])
    top10 = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(prediction.cells, model.class_cell[order[:, :10]])])
    assert top1 >= 0.99 and top10 >= 0.98, (top1, top10)
    # scores are the true inner products (CE: bias included through the extra coordinate)
    same = prediction.cells[:, 0] == model.class_cell[order[:, 0]]
    assert np.allclose(prediction.scores[same, 0], dense_scores[same, 0], atol=1e-5)


def test_a_flat_prototype_index_is_the_exact_ranking(data):
    exact = train(data[0], epochs=1, prototype_index="Flat", prototype_search="")
    order, _ = dense_ranking(exact, data[1][0])
    assert np.array_equal(exact.predict(data[1][0], top_n=10).cells, exact.class_cell[order[:, :10]])


def test_bad_prototype_index_options_are_named(data):
    with pytest.raises(InvalidOption, match="prototype index 'HNSWx'"):
        train(data[0], epochs=0, prototype_index="HNSWx")
    with pytest.raises(InvalidOption, match="efSaerch"):
        train(data[0], epochs=0, prototype_search="efSaerch=64")


def test_an_older_model_file_asks_for_a_rebuild(tmp_path, aamc):
    aamc.save(tmp_path / "dnc.npz")
    with np.load(tmp_path / "dnc.npz") as arrays:
        old = {k: arrays[k] for k in arrays.files if k != "prototype_index"}
    meta = json.loads(str(old["meta_json"]))
    meta["format_version"] = 1
    old["meta_json"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v1.npz", **old)
    with pytest.raises(MapFormatError, match="rebuild the map with `vloc build --dnc`"):
        DnCModel.load(tmp_path / "v1.npz")


def test_a_held_out_split_too_small_to_calibrate_says_what_to_raise(data):
    x, east, north, lat, lon = data[0]
    # places 41, 51, 61 sit 6 m inside their cells, 60 m apart; two images each: 10% of two is none
    keep = np.r_[410:412, 510:512, 610:612]
    with pytest.raises(InvalidOption, match="raise heldout_fraction to at least 0.5"):
        train((x[keep], east[keep], north[keep], lat[keep], lon[keep]), min_images=2)


def test_a_held_out_image_drawn_several_times_weighs_as_one(data):
    """A small held-out split's pseudo-queries come in passes (the build's ``describe_draws``:
    landmarks holds out 3 images and draws 200), and an image's draws count as one image in the
    confidence's fit: three identical draws of each fit what one draw of each does (unweighted,
    the data would outweigh the prior three times as much)."""
    x, east, north, lat, lon = data[0]

    def fit(passes: int) -> DnCModel:
        def describe(rows):
            drawn = np.tile(np.arange(len(rows)), passes)
            return drawn, x[rows][drawn]

        zone, letter = np.full(len(x), ZONE), np.full(len(x), LETTER)
        return train_dnc(x, east, north, zone, letter, lat, lon, DnCConfig(epochs=1), describe)

    once, thrice = fit(1), fit(3)
    assert thrice.report["confidence_fit_queries"] == 3 * once.report["confidence_fit_queries"]
    assert once.report["confidence_fit_queries"] == once.report["heldout_images"]
    assert thrice.calibration.bias == pytest.approx(once.calibration.bias, abs=1e-6)
    assert thrice.calibration.weights == pytest.approx(once.calibration.weights, abs=1e-6)
