"""The build's calibration on pseudo-queries, judged on queries drawn differently from what it
was fit on: the corridor's second traversal (real photos, not perturbed database frames), a map
of one photo per place (toy_sf with coordinates of our own), and refined poses pushed far from
the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from index_builder.build import BuildOptions, build_map
from index_builder.evaluate import evaluate
from index_builder.pseudo_queries import MAX_STRENGTH, apply_perturbation, draw_perturbation, pseudo_query
from services.common.geo import haversine_m
from services.common.images import read_image_file
from services.common.mapstore import MapArtifact
from services.common.registry import MapRegistry
from services.contracts.options import LocalizeOptions
from services.contracts.stages import Stage
from services.embedded import in_process_stages
from services.gateway.cascade import Cascade


def test_perturbation_strength_zero_is_the_image_itself(shared_data):
    rgb = read_image_file(sorted((shared_data / "corridor" / "database").glob("*.jpg"))[0])
    rng = np.random.default_rng(0)
    assert np.array_equal(pseudo_query(rgb, rng, 0.0), rgb)
    changes = []
    for strength in (0.1, MAX_STRENGTH, 1.0):
        p = draw_perturbation(rgb.shape, np.random.default_rng(1), strength)
        out = apply_perturbation(rgb, p, np.random.default_rng(1))
        assert out.dtype == np.uint8 and out.ndim == 3 and min(out.shape[:2]) >= 16
        x0, y0, w, h = p.crop
        assert 0 <= x0 and x0 + w <= rgb.shape[1] and 0 <= y0 and y0 + h <= rgb.shape[0]
        changes.append(p)
    # the same draws at a larger strength go further from the identity
    assert changes[0].crop[2] * changes[0].crop[3] >= changes[2].crop[2] * changes[2].crop[3]
    assert abs(np.log(changes[0].gamma)) <= abs(np.log(changes[2].gamma))


@pytest.mark.slow
def test_corridor_build_calibration_is_honest_on_the_other_traversal(corridor_map, shared_data, maps_dir):
    """Fit on perturbed database frames (200 draws of its 111 frames), judged on the second
    traversal's photos, which no fit saw. Measured (docs/calibration.md): 0.78 against 95 of 111 right (0.86), a gap of 0.07,
    where the leave-one-out fit it replaced said 0.99; within the 0.1 aimed at, and the 25 m
    radius held for at least the share it promised."""
    artifact = MapArtifact.open(maps_dir, "corridor")
    calibration = artifact.manifest.calibration["retrieve"]
    assert calibration["method"].startswith("pseudo-queries") and 0 < calibration["positives"] < calibration["n"]
    assert calibration["n"] == 200 and calibration["images"] == 111
    report = evaluate(artifact, shared_data / "corridor" / "queries", progress=False)
    retrieve = report["reliability"]["stages"]["retrieve"]
    assert retrieve["n"] == 111
    assert retrieve["gap"] < 0.1, retrieve
    # the stated radius held for at least its stated share, up to the sampling error of 111
    assert retrieve["accuracy"]["holds"], retrieve["accuracy"]


@pytest.mark.slow
def test_landmarks_build_calibration_within_the_interval_of_other_photographers(landmarks_map, shared_data, maps_dir):
    """Five photos by other photographers than the map's 18, judged against the build's fit on
    perturbed map photos. Five answers cannot show a gap of 0.1 (2 of 5 right: 95 % interval
    0.12-0.77), so what is pinned is what they can show: the promise is inside that interval.
    Measured (docs/calibration.md): 0.71 against 2 of 5 (one draw per photo said 0.78,
    outside the interval)."""
    artifact = MapArtifact.open(maps_dir, "landmarks")
    calibration = artifact.manifest.calibration["retrieve"]
    assert calibration["n"] == 200 and calibration["images"] == 18
    report = evaluate(artifact, shared_data / "landmarks" / "queries", progress=False)
    retrieve = report["reliability"]["stages"]["retrieve"]
    assert retrieve["n"] == 5
    lo, hi = retrieve["right_interval"]
    assert lo <= retrieve["mean_confidence"] <= hi, retrieve
    assert retrieve["accuracy"]["holds"], retrieve["accuracy"]


@pytest.mark.slow
def test_landmarks_classify_confidence_within_the_interval_of_other_photographers(shared_data, tmp_path):
    """D&C's confidence on landmarks: its split holds out 3 of the 18 photos, and one draw of
    each (all three localized) said 0.80 for the five queries, 2 of them right, outside their
    interval (0.12-0.77). Drawn in passes as retrieval's pseudo-queries are (200 draws, weighed
    as the 3 photos they are), it states 0.71 (docs/calibration.md): inside it."""
    from services.index.dnc import DnCConfig

    options = BuildOptions(progress=False, dnc=DnCConfig(min_images=2, heldout_fraction=0.25))
    build_map(shared_data / "landmarks" / "database", tmp_path / "maps", "landmarks-dnc", options)
    artifact = MapArtifact.open(tmp_path / "maps", "landmarks-dnc")
    fit = artifact.manifest.dnc.report
    assert fit["heldout_images"] == 3 and fit["confidence_fit_queries"] == 200, fit
    report = evaluate(artifact, shared_data / "landmarks" / "queries", progress=False)
    classify = report["reliability"]["stages"]["classify"]
    assert classify["n"] == 5
    lo, hi = classify["right_interval"]
    assert lo <= classify["mean_confidence"] <= hi, classify


@pytest.mark.slow
def test_one_photo_per_place_gets_neither_constant_0_nor_1(shared_data, tmp_path):
    """toy_sf: 17 street photos, each its own place (coordinates 200 m apart, ours). Leave-one-out
    on it saw only wrong neighbours and said 0.00 for every query; the pseudo-queries keep each
    photo in the map (its place has no other) and the fit is shrunk toward a prior."""
    root = shared_data / "toy_sf" / "database"
    names = sorted(root.glob("*.jpg"), key=lambda p: int(p.stem[2:]))
    csv = tmp_path / "toy_sf.csv"
    csv.write_text(
        "path,lat,lon\n" + "".join(f"{p},37.7749,{-122.4194 + k * 0.00227:.6f}\n" for k, p in enumerate(names))
    )
    built = build_map(csv, tmp_path / "maps", "toy", BuildOptions(progress=False))
    calibration = built.manifest.calibration["retrieve"]
    # 200 draws of 17 photos, weighed as 17 photos: the prior pulls as against 17
    assert calibration["n"] == 200 and calibration["images"] == 17 and calibration["prior_strength"] > 0
    registry = MapRegistry(tmp_path / "maps")
    cascade = Cascade(registry, in_process_stages(registry))
    confidences = []
    for query in sorted((shared_data / "toy_sf" / "queries").glob("*.jpg")):
        result = cascade.localize(
            read_image_file(query), LocalizeOptions(map="toy", until=Stage.RETRIEVE, budget_ms=60_000)
        )
        confidences.append(result.location.confidence)
    confidences = np.array(confidences)
    assert len(confidences) == 5
    assert (confidences > 0.02).all() and (confidences < 0.98).all(), confidences


@pytest.mark.slow
def test_a_refined_pose_far_from_the_truth_never_states_a_small_radius_confidently(town, monkeypatch):
    """Refinement started from the far end of the town (a request's init pose) drifts wherever
    the renders look alike; whatever it lands on, an answer off by more than its radius must not
    be confident, and one off by metres must not state decimetres. MCLoc alone: the town's SfM
    model set aside (with it PnP answers first, whatever the init pose)."""
    artifact, queries_dir = town
    registry = MapRegistry(artifact.dir.parent.parent)
    cascade = Cascade(registry, in_process_stages(registry))
    monkeypatch.setattr(cascade.stages.pose._scenes.get(artifact.name, artifact.version), "sfm", None)
    table = artifact.images
    from services.common.datasets import read_vpr_folder

    queries = read_vpr_folder(queries_dir)
    checked = 0
    for record in queries.records[:3]:
        far = int(np.argmax(haversine_m(record.lat, record.lon, table.lat, table.lon)))
        init = [*table.qvec[far], *table.tvec[far]]
        result = cascade.localize(
            read_image_file(queries.root / record.path),
            LocalizeOptions(map=artifact.name, budget_ms=120_000, init_pose=init),
        )
        loc = result.location
        error = haversine_m(record.lat, record.lon, loc.lat, loc.lon)
        if loc.stage == "refine":
            checked += 1
        # from a request's pose the refined answer never claims less than its start's radius
        # (25 m) plus its drift; the start itself can be wrong at its stated confidence, so the
        # error is not bounded here (measured: 73.8 m off stating 60.8 m at 0.76)
        assert loc.stage != "refine" or loc.accuracy_m >= 25.0, (error, loc)
        assert not (error > 5.0 and loc.accuracy_m < 2.0), (error, loc)
    assert checked >= 1  # at least one answer was the refined pose itself


def test_refine_radius_never_claims_more_than_its_evidence():
    """The rule itself, on numbers worked by hand: a refined pose 42.5 m from a retrieval answer
    that stated 25 m with 0.9 states at least 67.5 m without a refine calibration; with one, the
    radius of its score bin with the start's confidence times the coverage; a PnP pose, PnP's own
    radius (plus what MCLoc moved it) at the start's confidence times PnP's coverage; a score
    calibration only for refinements by the schedule it was fit on."""
    from types import SimpleNamespace

    from services.common.calibration import AccuracyRadius
    from services.contracts.results import Location
    from services.contracts.stages import RefineMethod
    from services.gateway.cascade import _refine_accuracy
    from services.pose.mcloc import PRESETS

    mcloc = RefineMethod.MCLOC
    previous = Location(45.0628, 7.6624, {}, accuracy_m=25.0, confidence=0.9, stage=Stage.RETRIEVE)
    north_42_5_m = 45.0628 + 42.5 / 111_195.0  # metres per degree of latitude on the sphere
    bare = SimpleNamespace(calibration={}, retrieval_radius_m=25.0)
    radius, confidence = _refine_accuracy(bare, mcloc, {}, 0.3, previous, north_42_5_m, 7.6624, from_candidate=True)
    assert radius == pytest.approx(67.5, abs=0.1) and confidence == 0.9
    fitted = AccuracyRadius.fit(
        [0.1, 0.2, 0.2, 0.3, 3.0, 5.0, 8.0, 9.0],
        0.8,
        scores=[1, 1, 1, 1, 2, 2, 2, 2],
        feature="score",
        higher_is_better=False,
    )
    cpu, near = PRESETS["cpu"].schedule_key, PRESETS["cpu-near"].schedule_key
    calibrated = SimpleNamespace(
        calibration={"refine": {"accuracy": fitted.to_dict(), "schedule": cpu}}, retrieval_radius_m=25.0
    )
    by_cpu = {"schedule": cpu}
    good = _refine_accuracy(calibrated, mcloc, by_cpu, 1.0, previous, north_42_5_m, 7.6624, from_candidate=True)
    bad = _refine_accuracy(calibrated, mcloc, by_cpu, 2.0, previous, north_42_5_m, 7.6624, from_candidate=True)
    assert good == (pytest.approx(0.3), pytest.approx(0.72)) and bad[0] == pytest.approx(9.0)
    # a request's own initial pose is not where the calibration's runs started: the bound again
    assert (
        _refine_accuracy(calibrated, mcloc, by_cpu, 1.0, previous, north_42_5_m, 7.6624, from_candidate=False)[0] > 67
    )
    # scores of another schedule (cpu-near; a map fit by an older vloc's cpu, whose calibration
    # names no schedule) mean other radii: the bound again
    by_near = {"schedule": near}
    assert _refine_accuracy(calibrated, mcloc, by_near, 1.0, previous, north_42_5_m, 7.6624, True)[0] > 67
    old_map = SimpleNamespace(calibration={"refine": {"accuracy": fitted.to_dict()}}, retrieval_radius_m=25.0)
    assert _refine_accuracy(old_map, mcloc, by_cpu, 1.0, previous, north_42_5_m, 7.6624, True)[0] > 67
    assert _refine_accuracy(bare, mcloc, {}, 1.0, None, north_42_5_m, 7.6624, from_candidate=False) == (25.0, 0.0)
    # PnP's pose: its calibrated 0.05 m at 0.9 coverage, whatever MCLoc's calibration says of the score
    pnp = {"accuracy_m": 0.05, "accuracy_coverage": 0.9}
    alone = _refine_accuracy(calibrated, RefineMethod.PNP, pnp, 2.0, previous, north_42_5_m, 7.6624, True)
    assert alone == (pytest.approx(0.05), pytest.approx(0.81))
    # MCLoc then moved it 0.3 m: the truth is within 0.05 m of PnP's pose, so within 0.35 m of this one
    moved = {"pnp": pnp, "moved_m": 0.3}
    after = _refine_accuracy(calibrated, RefineMethod.PNP_MCLOC, moved, 2.0, previous, north_42_5_m, 7.6624, True)
    assert after == (pytest.approx(0.35), pytest.approx(0.81))
    # PnP's accuracy not calibrated on this map: MCLoc ran cpu-near from PnP's pose, whose scores
    # the cpu calibration does not cover: the previous radius plus the 42.5 m moved
    uncalibrated = {"pnp": {"accuracy_m": None}, "moved_m": 0.3, "schedule": near}
    assert _refine_accuracy(
        calibrated, RefineMethod.PNP_MCLOC, uncalibrated, 2.0, previous, north_42_5_m, 7.6624, True
    ) == (pytest.approx(67.5, abs=0.1), pytest.approx(0.9))


def test_a_pnp_refusal_lowers_the_answer_it_leaves_standing():
    """Bayes on numbers worked by hand, on a map built before the wrong candidates' acceptance
    was measured: a re-ranking answer at 0.76 whose candidates PnP refuses, on a map where PnP
    refused 0 of 20 held-out database images (a right answer's candidates are refused
    (0 + 1) / (20 + 2) of the time, wrong ones taken as always): 0.76/22 / (0.76/22 + 0.24) =
    0.126. Where PnP refused nearly every held-out image, its refusal says little. Such a map's
    acceptance says nothing."""
    from services.gateway.cascade import _confidence_after_pnp

    def old_map(refused):
        return {"right": {"accepted": 20 - refused, "of": 20}, "wrong": None}

    assert _confidence_after_pnp(0.76, False, old_map(0)) == pytest.approx(0.1259, abs=1e-4)
    assert _confidence_after_pnp(0.76, False, old_map(20)) == pytest.approx(0.7514, abs=1e-4)
    assert _confidence_after_pnp(0.0, False, old_map(0)) == 0.0 and _confidence_after_pnp(1.0, False, old_map(0)) == 1
    assert _confidence_after_pnp(0.76, True, old_map(0)) == 0.76


def test_pnp_accepting_a_pose_raises_its_start_by_the_measured_rates():
    """Bayes on numbers worked by hand, on a map that measured both rates: PnP accepted 19 of 20
    held-out images' poses from their own candidates (P(accept | right) = 20/22) and 1 of 20 from
    the images most like them beyond 25 m (P(accept | wrong) = 2/22). A start at 0.76:
    accepted, 0.76 * 20 / (0.76 * 20 + 0.24 * 2) = 0.9694; refused, 0.76 * 2 / (0.76 * 2 +
    0.24 * 20) = 0.2405. A map where PnP accepts wrong candidates as often as right ones learns
    nothing from it either way."""
    from services.gateway.cascade import _confidence_after_pnp

    measured = {"right": {"accepted": 19, "of": 20}, "wrong": {"accepted": 1, "of": 20}}
    assert _confidence_after_pnp(0.76, True, measured) == pytest.approx(0.9694, abs=1e-4)
    assert _confidence_after_pnp(0.76, False, measured) == pytest.approx(0.2405, abs=1e-4)
    blind = {"right": {"accepted": 12, "of": 20}, "wrong": {"accepted": 12, "of": 20}}
    assert _confidence_after_pnp(0.76, True, blind) == pytest.approx(0.76)
    assert _confidence_after_pnp(0.76, False, blind) == pytest.approx(0.76)
    # no held-out image at all: no evidence
    assert _confidence_after_pnp(0.76, True, {"right": {"accepted": 0, "of": 0}, "wrong": None}) == 0.76


def test_a_small_map_is_drawn_in_passes_and_a_large_one_once_per_image():
    from index_builder.pseudo_queries import calibration_sample

    large = calibration_sample(1800, 200)
    assert len(large) == len(set(large.tolist())) == 200  # one draw of each of 200 images
    # ... the very images the build drew before small maps got passes: large maps are unchanged
    assert np.array_equal(large, np.sort(np.random.default_rng(0).choice(1800, size=200, replace=False)))
    small = calibration_sample(18, 200)
    counts = np.bincount(small, minlength=18)
    assert len(small) == 200 and counts.min() == 11 and counts.max() == 12  # 200 = 11 x 18 + 2
    assert np.array_equal(small[:18], np.arange(18))  # the first pass is every image once
    from index_builder.pseudo_queries import PseudoQueries

    weights = PseudoQueries(small, [], np.empty((0, 1)), np.zeros(200, bool), np.zeros(200)).weights
    assert weights.sum() == pytest.approx(18) and weights[small == 0].sum() == pytest.approx(1)


@pytest.mark.parametrize("init_pose", [False, True])
def test_a_pnp_refusal_revises_the_answer_whatever_mcloc_then_does(init_pose):
    """PnP refused the candidates (9 of 10 held-out images accepted, 1 of 10 wrong candidates):
    the standing 0.8 answer becomes 0.8 (2/12) / (0.8 (2/12) + 0.2 (10/12)) = 0.444 by Laplace's
    rule, worked by hand; also when the request gave an init pose and MCLoc from it then scored
    nothing (it had kept 0.8 there, and the answer came back `ok`). The pose stage is a stand-in
    returning what MapPose returns in each case."""
    import math
    from types import SimpleNamespace

    from services.contracts.results import Candidate, LocalizeResult, Location
    from services.contracts.stages import AnswerStatus, MapRef, PoseOutput
    from services.gateway.cascade import Budget

    acceptance = {"right": {"accepted": 9, "of": 10}, "wrong": {"accepted": 1, "of": 10}}
    refused = {"method": "pnp", "message": "too few inliers", "acceptance": acceptance}
    if init_pose:
        detail = {"method": "mcloc", "init": "request", "message": "not in view", "pnp_refused": dict(refused)}
        out = PoseOutput((1, 0, 0, 0), (0, 0, 0), math.nan, 0, "failed", 0.0, detail)
    else:
        out = PoseOutput((1, 0, 0, 0), (0, 0, 0), math.nan, 0, "low_confidence", 0.0, dict(refused))
    pose = SimpleNamespace(refine=lambda *args, **kwargs: out)
    stages = SimpleNamespace(descriptor=None, index=None, rerank=None, pose=pose)
    cascade = Cascade(MapRegistry(Path("/nonexistent")), stages)
    location = Location(48.0, 2.0, {}, accuracy_m=25.0, confidence=0.8, stage=Stage.RERANK)
    candidates = [Candidate(0, "a.jpg", 48.0, 2.0, 0.9)]
    result = LocalizeResult("r", AnswerStatus.FAILED, MapRef("m", "v"), location, candidates, [], {})
    options = LocalizeOptions(map="m", init_pose=[1, 0, 0, 0, 0, 0, 0] if init_pose else None)
    request = SimpleNamespace(
        result=result, options=options, reports={}, budget=Budget(5000), map_ref=MapRef("m", "v"),
        rgb=np.zeros((4, 4, 3), np.uint8), exif_focal=None, manifest=None,
    )  # fmt: skip
    cascade._refine(request)
    assert result.location.confidence == pytest.approx(1.6 / 3.6)
