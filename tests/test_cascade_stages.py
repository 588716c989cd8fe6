"""The whole cascade on the demo town (classify -> retrieve -> rerank -> refine) and on real
photos (re-ranking verifies true matches and rejects a photo from elsewhere)."""

from __future__ import annotations

import io
import json
import math
import threading

import numpy as np
import pytest

from index_builder.build import BuildOptions, build_map
from index_builder.demo import QUERY_POSES_FILE
from index_builder.sfm import SCENE_DEPTH
from services.common.calibration import Calibration
from services.common.datasets import read_vpr_folder
from services.common.errors import InvalidOption
from services.common.geo import haversine_m
from services.common.geometry import Camera, Pose, pose_errors
from services.common.images import read_image_file
from services.common.registry import MapRegistry
from services.contracts.options import LocalizeOptions
from services.embedded import in_process_stages
from services.gateway.cascade import Cascade, _confidence_after_pnp
from services.pose.mcloc import PRESETS
from services.pose.pnp import ACCURACY_LEVEL, DATABASE_CAMERA_CALIBRATION
from services.rerank.config import get_preset

# what MCLoc from a PnP pose resolves on the town (scale 1): a quarter of cpu-near's last 12 cm noise
MCLOC_RESOLVES_M = 0.03


@pytest.fixture(scope="module")
def town_cascade(town):
    artifact, queries = town
    registry = MapRegistry(artifact.dir.parent.parent)
    return Cascade(registry, in_process_stages(registry)), artifact, read_vpr_folder(queries)


def stage(result, name):
    return next(s for s in result.stages if s.stage == name)


def test_town_map_declares_every_stage(town):
    artifact, _ = town
    m = artifact.manifest
    assert all(m.stages[s].available for s in ("classify", "retrieve", "rerank", "refine"))
    assert m.dnc.report["trained_cells"] > 10 and m.rerank.preset == "xfeat-mnn"
    assert m.scene.geo["lat"] == pytest.approx(45.0628) and m.scene.posed_images == len(artifact.images)
    assert m.calibration["rerank"]["samples"] > 0
    # the renders' SIFT lifted by the town's depth, in the scene frame, its accuracy calibrated on
    # held-out renders with and without their intrinsics
    assert m.sfm.source == SCENE_DEPTH and m.sfm.registered and m.sfm.registered_images == len(artifact.images)
    accuracy = m.sfm.localization["accuracy"]
    assert accuracy["position"]["factor"] is not None and accuracy["with_intrinsics"]["position"]["factor"] is not None
    # ... and without them each way PnP poses such a query has its factor: with the focal length
    # estimated, and at the database's (a fixed focal length puts the same renders nearer their
    # truth against the same focal-marginal sigma: 0.81 against 1.28 when measured)
    at_database = accuracy[DATABASE_CAMERA_CALIBRATION]["position"]
    assert at_database["n"] >= 15 and at_database["factor"] < accuracy["position"]["factor"], accuracy
    # ... and each held-out render localized against the renders most like it beyond 25 m too (a
    # wrong retrieval's candidates: on the town another street): PnP takes few such poses
    # (measured 1 of 20 estimated, 0 with their intrinsics, 3 at the database's focal length,
    # whose fixed focal length lets RANSAC fit a few more; docs/sfm.md), far fewer than from the
    # right ones (19 of 20 each)
    for calibration in (accuracy, accuracy["with_intrinsics"], accuracy[DATABASE_CAMERA_CALIBRATION]):
        wrong, held_out = calibration["wrong_candidates"], calibration["held_out"]
        right_accepted = sum("reason" not in h for h in held_out)
        assert wrong["of"] == len(held_out) and wrong["radius_m"] == m.retrieval_radius_m
        assert wrong["accepted"] <= 4 < right_accepted - 10, (wrong["accepted"], right_accepted)


def test_town_queries_refine_to_decimetres(town_cascade):
    """Each demo query through the whole cascade as the server answers an upload (no
    intrinsics): PnP on the depth-lifted renders, then MCLoc from the PnP pose; errors against
    the poses the queries were rendered at."""
    cascade, artifact, queries = town_cascade
    truth = json.loads((queries.root.parent / QUERY_POSES_FILE).read_text())
    by_method, errors, wrong_and_sure, missed, pnp_radii, skipped = {}, [], [], [], [], 0
    for record in queries.records:
        result = cascade.localize(
            read_image_file(queries.root / record.path), LocalizeOptions(map=artifact.name, budget_ms=120_000)
        )
        loc = result.location
        error = haversine_m(record.lat, record.lon, loc.lat, loc.lon)
        if loc.stage == "refine":
            assert result.pose["status"] == "ok" and len(result.pose["quaternion_wxyz"]) == 4
            assert loc.height == pytest.approx(241.6, abs=1.0)  # 1.6 m camera above the 240 m origin
            estimate = result.pose["world_to_camera"]
            true_pose = Pose(tuple(truth[record.path]["qvec"]), tuple(truth[record.path]["tvec"]))
            estimated_pose = Pose(tuple(estimate["qvec"]), tuple(estimate["tvec"]))
            metres, degrees = pose_errors(estimated_pose, true_pose)
            by_method.setdefault(result.pose["method"], []).append((metres, degrees))
            # against a centimetre radius the file name's coordinates (7 decimals of a degree, up to
            # ~7 mm off) are no truth: the horizontal error in the scene's east-north frame
            error = float(np.hypot(*(estimated_pose.center - true_pose.center)[:2]))
            refine = stage(result, "refine").detail
            assert refine["method"] == result.pose["method"]
            # MCLoc runs from PnP's pose only where PnP's radius is coarser than MCLoc resolves, and
            # answers only where it scored better than that pose, both scored at its last stage
            if refine["method"] == "pnp+mcloc":
                assert refine["pnp"]["accuracy_m"] >= MCLOC_RESOLVES_M
                assert result.pose["score"] < refine["initial_score"], refine
            elif refine["method"] == "pnp" and refine["accuracy_m"] < MCLOC_RESOLVES_M:
                assert "finer than MCLoc resolves" in refine["mcloc"]["skipped"], refine
                skipped += 1
            elif refine["method"] == "pnp":
                assert refine["mcloc"]["score"] >= refine["mcloc"]["initial_score"], refine
            if result.pose["method"] != "mcloc":
                # a PnP pose states PnP's own calibrated radius, plus what MCLoc moved it, at the
                # start's confidence raised by PnP accepting it, times that radius's coverage
                # (Cascade's _refine_accuracy): the town's PnP accepts wrong candidates rarely
                pnp = refine.get("pnp", refine)
                assert loc.accuracy_m == pytest.approx(pnp["accuracy_m"] + refine.get("moved_m", 0.0))
                start = stage(result, "rerank").confidence
                assert loc.confidence == pytest.approx(
                    _confidence_after_pnp(start, True, pnp["acceptance"]) * pnp["accuracy_coverage"]
                )
                assert loc.confidence > start * pnp["accuracy_coverage"] or start > 0.99, (start, pnp["acceptance"])
                pnp_radii.append(loc.accuracy_m)
                # the demo's queries carry no intrinsics and come from the map's camera: PnP kept
                # the database images' focal length over the one it estimated (which fit no better),
                # and MCLoc from its pose says so too (it ran on PnP's camera), not that a request gave them
                assert pnp["intrinsics_source"] == refine["intrinsics_source"] == "database camera", refine
                assert pnp["camera"]["params"][0] == pytest.approx(truth[record.path]["camera"]["params"][0])
                assert pnp["other_intrinsics"]["source"] == "estimated", pnp
        errors.append(error)
        if error > loc.accuracy_m and loc.confidence >= 0.5:
            answer = (record.note, error, loc.accuracy_m, loc.confidence)
            # a wrong answer (beyond the map's radius) that says it is likely within less than its
            # error is what must never happen (the wrong-street query once came back 42.5 m off
            # stating 8.86 m at 0.61); a right one may miss PnP's 90 %-coverage radius, as 1 in 10 do
            (wrong_and_sure if error > artifact.manifest.retrieval_radius_m else missed).append(answer)
    assert not wrong_and_sure, wrong_and_sure
    assert len(missed) <= math.ceil((1 - ACCURACY_LEVEL) * len(errors)), missed
    # PnP's radii are centimetres where MCLoc's calibration (runs from a neighbouring view) says metres
    refine_calibration = artifact.manifest.calibration["refine"]
    mcloc_radii = refine_calibration["accuracy"]["radii_m"]
    # ... fit on the map's own MCLoc schedule, which the cascade checks before using its radii
    assert refine_calibration["schedule"] == PRESETS[artifact.manifest.scene.refine.preset].schedule_key
    assert len(pnp_radii) >= 5 and max(pnp_radii) < 0.2 < min(mcloc_radii), (pnp_radii, mcloc_radii)
    # measured (docs/sfm.md): 5 of 6 by PnP (3 of them improved by MCLoc), each within 1.6 cm / 0.06 deg
    by_pnp = np.array(by_method.get("pnp", []) + by_method.get("pnp+mcloc", []))
    assert len(by_pnp) >= 5 and skipped >= 1, (by_method, skipped)
    assert (by_pnp[:, 0] < 0.2).all() and (by_pnp[:, 1] < 1.0).all(), by_pnp
    assert (np.array(errors) < 0.5).sum() >= 5, errors


def test_concurrent_queries_get_the_answers_they_get_alone(town_cascade):
    """Re-ranking and refinement of concurrent queries run side by side (each thread its own
    detectors, the GL context current per call): the six demo queries at once answer as each
    does alone, pose for pose."""
    from concurrent.futures import ThreadPoolExecutor

    cascade, artifact, queries = town_cascade
    photos = [read_image_file(queries.root / record.path) for record in queries.records]

    def answer(rgb):
        result = cascade.localize(rgb, LocalizeOptions(map=artifact.name, budget_ms=120_000))
        pose = result.pose or {}
        return (
            result.status,
            result.location.stage,
            pose.get("method"),
            np.round(pose["position"], 4).tolist() if pose else None,
            [c.image_id for c in result.candidates],
        )

    alone = [answer(rgb) for rgb in photos]
    with ThreadPoolExecutor(len(photos)) as pool:
        together = list(pool.map(answer, photos))
    assert together == alone
    assert sum(a[1] == "refine" for a in alone) >= 5, alone


def test_the_answer_comes_with_the_picture_of_its_own_pose(town_cascade):
    """A PnP answer that MCLoc did not run on (its radius finer than MCLoc resolves) still shows
    the scene from its pose: a picture that matches a render at the answer's pose, not one from
    a pose a metre off."""
    from PIL import Image

    from services.pose.render import load_scene

    cascade, artifact, queries = town_cascade
    record = next(r for r in queries.records if r.note == "query0")  # a right re-ranking
    rgb = read_image_file(queries.root / record.path)
    result = cascade.localize(rgb, LocalizeOptions(map=artifact.name, budget_ms=120_000, matches_png=True))
    refine = stage(result, "refine").detail
    assert result.pose["method"] == "pnp" and "skipped" in refine["mcloc"], refine
    picture = np.asarray(Image.open(io.BytesIO(result.images["render"])).convert("RGB")).astype(float)
    scene = load_scene(artifact.path(artifact.manifest.scene.file), up=artifact.manifest.scene.up)
    # PnP's camera (its estimated intrinsics, at the query's size), at the picture's size
    query_camera = Camera.from_dict({**refine["camera"], "width": rgb.shape[1], "height": rgb.shape[0]})
    camera = query_camera.resized(picture.shape[1], picture.shape[0])
    answer = Pose(tuple(result.pose["world_to_camera"]["qvec"]), tuple(result.pose["world_to_camera"]["tvec"]))
    a_metre_off = Pose.from_center(answer.R, answer.center + np.array([1.0, 0.0, 0.0]))
    at_answer, off = (scene.render(camera, [pose]).color[0].astype(float) for pose in (answer, a_metre_off))
    assert np.abs(picture - at_answer).mean() < 1.0 < np.abs(picture - off).mean() / 5


def true_pose(truth, record) -> Pose:
    return Pose(tuple(truth[record.path]["qvec"]), tuple(truth[record.path]["tvec"]))


def answered_pose(result) -> Pose:
    estimate = result.pose["world_to_camera"]
    return Pose(tuple(estimate["qvec"]), tuple(estimate["tvec"]))


def test_an_init_pose_from_tracking_does_not_turn_pnp_off(town_cascade):
    """An AR app sends the pose its tracking believes (1 m and 5 deg off here) as ``init_pose``.
    PnP's pose does not depend on it and its radius is calibrated: it answers as without one
    (it had been skipped, and MCLoc from the request's pose stated 25.7 m for a pose 1 cm off).
    Errors against the poses the queries were rendered at."""
    cascade, artifact, queries = town_cascade
    truth = json.loads((queries.root.parent / QUERY_POSES_FILE).read_text())
    rng = np.random.default_rng(0)
    by_pnp = []
    for record in queries.records:
        tracked = true_pose(truth, record).offset(rng, 1.0, 5.0)
        result = cascade.localize(
            read_image_file(queries.root / record.path),
            LocalizeOptions(map=artifact.name, budget_ms=120_000, init_pose=[*tracked.qvec, *tracked.tvec]),
        )
        if result.pose is not None and result.pose["method"] in ("pnp", "pnp+mcloc"):
            metres, degrees = pose_errors(answered_pose(result), true_pose(truth, record))
            by_pnp.append((metres, degrees, result.location.accuracy_m))
    # as without an init pose (test_town_queries_refine_to_decimetres): 5 of the 6 by PnP
    assert len(by_pnp) >= 5, by_pnp
    assert all(m < 0.2 and d < 1.0 and r < 0.2 for m, d, r in by_pnp), by_pnp


def test_a_wrong_exif_focal_length_is_estimated_instead(town_cascade, monkeypatch):
    """A photo whose EXIF focal length is 2.5 times its true one (digital zoom, an edit keeping
    the tags): PnP with it finds no trusted pose, so PnP tries again as for the photo without EXIF
    (on the features it extracted once: the focal length estimated, and the database's, kept) and
    says what it refused (it had lost the pose)."""
    from services.common.images import ExifFocal

    cascade, artifact, queries = town_cascade
    kind = cascade.stages.pose._scenes.get(artifact.name, artifact.version).sfm.kind
    extractions = []
    monkeypatch.setattr(kind, "extract", lambda rgb, extract=kind.extract: extractions.append(1) or extract(rgb))
    truth = json.loads((queries.root.parent / QUERY_POSES_FILE).read_text())
    record = next(r for r in queries.records if r.note == "query0")
    focal = Camera.from_dict(truth[record.path]["camera"]).fx
    result = cascade.localize(
        read_image_file(queries.root / record.path),
        LocalizeOptions(map=artifact.name, budget_ms=120_000),
        exif_focal=ExifFocal(2.5 * focal, "a test's FocalLengthIn35mmFilm"),
    )
    refine = stage(result, "refine").detail
    pnp = refine.get("pnp", refine)
    assert result.pose["method"] in ("pnp", "pnp+mcloc") and pnp["intrinsics_source"] == "database camera", refine
    assert f"with the EXIF focal length {2.5 * focal:.0f} px" in pnp["exif_refused"]
    assert len(extractions) == 1  # the second try reused the query's features
    metres, degrees = pose_errors(answered_pose(result), true_pose(truth, record))
    assert metres < 0.2 and degrees < 1.0 and result.location.accuracy_m < 0.2, (metres, degrees, result.location)


def test_a_photo_from_another_camera_is_posed_at_its_estimated_focal_length_and_scaled_by_that_calibration(
    town_cascade,
):
    """A demo query as a camera of 1.25 times the map's focal length took it (its central 80 %,
    resized back: the same centre and orientation): the database images' focal length explains
    its correspondences worse than the one PnP estimates, so the answer is the estimated one's,
    near the true 300 px, and its radius is that way's factor times its sigma, not the database
    camera's smaller factor (one factor for both had such queries within their radius 104 times
    of 180, docs/sfm.md)."""
    import cv2

    cascade, artifact, queries = town_cascade
    localizer = cascade.stages.pose._scenes.get(artifact.name, artifact.version).sfm
    truth = json.loads((queries.root.parent / QUERY_POSES_FILE).read_text())
    record = next(r for r in queries.records if r.note == "query1")
    rgb = read_image_file(queries.root / record.path)
    height, width = rgb.shape[:2]
    crop = rgb[round(height * 0.1) : round(height * 0.9), round(width * 0.1) : round(width * 0.9)]
    zoomed = cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA)
    result = cascade.localize(zoomed, LocalizeOptions(map=artifact.name, budget_ms=120_000))
    refine = stage(result, "refine").detail
    pnp = refine.get("pnp", refine)
    true_focal = 1.25 * Camera.from_dict(truth[record.path]["camera"]).fx
    assert pnp["intrinsics_source"] == "estimated", pnp
    assert pnp["camera"]["params"][0] == pytest.approx(true_focal, rel=0.03)
    assert pnp["other_intrinsics"]["source"] == "database camera", pnp
    factor = localizer.factors["estimated"][0]
    assert factor != localizer.factors["database camera"][0]
    assert pnp["accuracy_m"] == pytest.approx(factor * pnp["position_sigma"])
    metres, degrees = pose_errors(answered_pose(result), true_pose(truth, record))
    assert metres < 0.2 and degrees < 1.0, (metres, degrees)


def test_mcloc_from_the_request_pose_promises_no_orientation(town_cascade, monkeypatch):
    """On a dense model without an SfM model (the town's set aside), MCLoc from the request's
    pose: nothing measured how far such a start leaves the orientation, so the answer states no
    orientation accuracy (it stated 2 deg for poses 84-139 deg off); from a retrieved candidate's
    pose, the map's refine calibration states one, fit on its held-out runs' rotation errors."""
    from services.common.calibration import AccuracyRadius

    cascade, artifact, queries = town_cascade
    monkeypatch.setattr(cascade.stages.pose._scenes.get(artifact.name, artifact.version), "sfm", None)
    truth = json.loads((queries.root.parent / QUERY_POSES_FILE).read_text())
    record = next(r for r in queries.records if r.note == "query0")
    rgb = read_image_file(queries.root / record.path)
    far = true_pose(truth, record).offset(np.random.default_rng(1), 3.0, 120.0)
    result = cascade.localize(
        rgb, LocalizeOptions(map=artifact.name, budget_ms=120_000, init_pose=[*far.qvec, *far.tvec])
    )
    assert stage(result, "refine").detail["init"] == "request", stage(result, "refine")
    assert result.pose["method"] == "mcloc" and result.pose["orientation_accuracy_deg"] is None, result.pose
    # from a pose looking at nothing of the scene MCLoc scores nothing: no pose, and why (a NaN
    # score once reached the response as a 500)
    nowhere = LocalizeOptions(map=artifact.name, budget_ms=60_000, init_pose=[1, 0, 0, 0, 1e7, 1e7, 1e7])
    result = cascade.localize(rgb, nowhere)
    refine = stage(result, "refine")
    assert refine.status == "no_match" and "not visible" in refine.reason and result.pose is None, refine
    calibration = artifact.manifest.calibration["refine"]
    orientation = AccuracyRadius.from_dict(calibration["orientation_accuracy"])
    assert len(calibration["errors_deg"]) == calibration["runs"] and all(r > 0 for r in orientation.radii_m)
    result = cascade.localize(rgb, LocalizeOptions(map=artifact.name, budget_ms=120_000))
    if result.pose is not None and result.pose["status"] == "ok":
        assert result.pose["method"] == "mcloc" and stage(result, "refine").detail["init"].startswith("database image")
        assert result.pose["orientation_accuracy_deg"] == pytest.approx(orientation.radius(result.pose["score"]))


def test_a_refinement_under_way_stops_when_its_caller_goes(town_cascade, monkeypatch):
    """The cascade hands the pose stage its request's ``cancelled``: a client that goes while
    MCLoc runs (REST connection closed, gRPC call cancelled) stops it at its next step, where
    it had run to the end of a two-minute budget's schedule for nobody."""
    cascade, artifact, queries = town_cascade
    map_pose = cascade.stages.pose._scenes.get(artifact.name, artifact.version)
    monkeypatch.setattr(map_pose, "sfm", None)  # MCLoc alone, from the request's pose
    scene = map_pose.scene.scene
    render, renders, gone = scene.render, [], threading.Event()

    def render_then_leave(*args, **kwargs):
        renders.append(1)
        if len(renders) == 3:  # the coverage render, the start's scoring, one step
            gone.set()
        return render(*args, **kwargs)

    monkeypatch.setattr(scene, "render", render_then_leave)
    truth = json.loads((queries.root.parent / QUERY_POSES_FILE).read_text())
    record = next(r for r in queries.records if r.note == "query0")
    near = true_pose(truth, record).offset(np.random.default_rng(1), 1.0, 5.0)
    options = LocalizeOptions(map=artifact.name, budget_ms=120_000, init_pose=[*near.qvec, *near.tvec])
    result = cascade.localize(read_image_file(queries.root / record.path), options, cancelled=gone)
    refine = stage(result, "refine")
    assert refine.status == "timeout" and refine.detail["message"].startswith("the caller went away"), refine
    assert result.pose["steps"] == 1 and len(renders) == 3, (result.pose, len(renders))
    assert result.location.stage != "refine"  # an unfinished pose is no answer


def test_a_prior_elsewhere_leaves_no_cell_answer_standing(town_cascade):
    """A GPS prior 1.1 km from the town (50 m radius): retrieval keeps no candidate, and the
    classification's cell, which ignored the prior, must not stand as the answer (it came back
    `ok` 5,044 km from a prior at 0, 0)."""
    from services.contracts.options import Prior

    cascade, artifact, queries = town_cascade
    record = queries.records[0]
    elsewhere = Prior(lat=record.lat + 0.01, lon=record.lon, radius_m=50.0)
    result = cascade.localize(
        read_image_file(queries.root / record.path), LocalizeOptions(map=artifact.name, prior=elsewhere)
    )
    assert result.location is None and result.status == "no_match", result
    assert stage(result, "classify").status == "no_match" and "from the prior" in stage(result, "classify").reason
    assert stage(result, "retrieve").reason == "no database image inside the prior's radius"
    # a prior around the truth changes nothing of the classification
    around = Prior(lat=record.lat, lon=record.lon, radius_m=100.0)
    result = cascade.localize(
        read_image_file(queries.root / record.path),
        LocalizeOptions(map=artifact.name, prior=around, until="retrieve"),
    )
    assert stage(result, "classify").status in ("ok", "low_confidence") and result.location is not None


def test_a_map_whose_schedule_cannot_run_here_still_serves_pnp_and_says_why_mcloc_cannot(
    town_cascade, cpu_without_bf16
):
    """A map built with the bf16 schedule, served on a CPU without bf16: it loads, PnP answers
    (its MCLoc runs cpu-near, all f32), and MCLoc with the map's schedule is refused with the
    reason (an InvalidOption: the cascade reports the refine stage skipped, saying it)."""
    from services.common.mapstore import MapArtifact
    from services.pose.service import MapPose

    _, artifact, queries = town_cascade
    served = MapArtifact.open(artifact.dir.parent.parent, artifact.name, artifact.version)
    served.manifest.scene.refine.preset = "cpu-bf16"
    pose_map = MapPose(served)
    assert "refine schedule 'cpu-bf16' cannot run here" in pose_map.scene.preset_unavailable
    record = next(r for r in queries.records if r.note == "query0")
    rgb = read_image_file(queries.root / record.path)
    candidates = [
        c.image_id
        for c in town_cascade[0]
        .localize(rgb, LocalizeOptions(map=artifact.name, until="rerank", budget_ms=60_000))
        .candidates
    ]
    out = pose_map.refine(rgb, candidates[0], None, None, 30.0, False, candidates)
    assert out.status == "ok" and out.detail["method"] == "pnp", out.detail
    with pytest.raises(InvalidOption, match="cannot run here: bf16 features need a CPU"):
        pose_map.refine(rgb, candidates[0], None, None, 30.0, False, [])  # MCLoc from a candidate's pose


def test_a_pnp_pose_less_certain_than_every_held_out_image_is_refused(town_cascade):
    """PnP's accuracy factor was fit on held-out renders whose predicted sigma reached some
    maximum; a pose less certain than all of them (on the town, PnP on another street's
    candidates) is not covered by it: refused with both sigmas named. Real PnP on a demo query,
    first against the map's calibration, then against one whose held-out poses were all surer."""
    from services.pose.sfm_map import SfmLocalizer

    cascade, artifact, queries = town_cascade
    localizer = SfmLocalizer(artifact)
    for record in queries.records:
        rgb = read_image_file(queries.root / record.path)
        until_rerank = cascade.localize(rgb, LocalizeOptions(map=artifact.name, until="rerank", budget_ms=60_000))
        candidates = [c.image_id for c in until_rerank.candidates]
        out, pose = localizer.localize(rgb, candidates, None)
        if pose is not None:
            break
    assert pose is not None, "no demo query localized by PnP"
    sigma = out.detail["position_sigma"] / localizer.similarity.scale  # model units, as the held-out sigmas
    way = out.detail["intrinsics_source"]  # the demo's queries: posed at the database camera's focal length
    assert way == "database camera" and 0 < sigma <= localizer.sigma_support[way]
    localizer.sigma_support[way] = sigma / 2
    out, pose = localizer.localize(rgb, candidates, None)
    assert pose is None and out.status == "low_confidence", out.detail
    assert "above every held-out database image's" in out.detail["message"]
    held_out = artifact.manifest.sfm.localization["accuracy"][DATABASE_CAMERA_CALIBRATION]["held_out"]
    assert out.detail["acceptance"]["right"]["of"] == len(held_out)


def test_the_rerank_confidence_reads_the_place_margin_and_an_older_map_the_inliers_alone(town_cascade):
    """The build fit the re-ranking on its best candidate's inliers and its margin over the best
    rival place; the stage reports that evidence, and its confidence is the map's curve at it,
    worked here from the evidence by hand. A map fit before the margin (its curve names the
    inliers only) is served by that curve."""
    from services.rerank.service import MapReranker

    cascade, artifact, queries = town_cascade
    stored = artifact.manifest.calibration["rerank"]
    assert stored["features"] == ["inliers", "place_margin"] and stored["transforms"] == ["log1p", "identity"]
    record = next(r for r in queries.records if r.note == "query0")
    rgb = read_image_file(queries.root / record.path)
    result = cascade.localize(rgb, LocalizeOptions(map=artifact.name, until="rerank", budget_ms=60_000))
    rerank = stage(result, "rerank")
    evidence = rerank.detail["evidence"]
    assert evidence["inliers"] == result.candidates[0].inliers
    z = stored["bias"] + sum(
        w * (x - m) / sd
        for w, x, m, sd in zip(
            stored["weights"],
            (np.log1p(evidence["inliers"]), evidence["place_margin"]),
            stored["mean"],
            stored["std"],
        )
    )
    assert rerank.confidence == pytest.approx(1 / (1 + np.exp(-z)))
    older = MapReranker(artifact)
    older.calibration = Calibration.from_dict({"kind": "logistic-log1p-inliers", "intercept": -4.0, "slope": 1.5})
    out = older.verify(rgb, [c.image_id for c in result.candidates[:10]])
    assert out.confidence == pytest.approx(1 / (1 + np.exp(4.0 - 1.5 * np.log1p(evidence["inliers"]))))


def test_until_classify_answers_at_cell_level(town_cascade):
    cascade, artifact, queries = town_cascade
    record = queries.records[0]
    result = cascade.localize(
        read_image_file(queries.root / record.path), LocalizeOptions(map=artifact.name, until="classify")
    )
    assert result.location.stage == "classify"
    assert result.location.accuracy_m >= 20 * math.sqrt(2) / 2  # never finer than half a cell diagonal
    assert stage(result, "retrieve").status == "skipped" and "stop after 'classify'" in stage(result, "retrieve").reason
    assert len(stage(result, "classify").detail["top_cells"]) == 5


def test_restricted_retrieval_says_how_much_it_searched(town_cascade):
    cascade, artifact, queries = town_cascade
    record = queries.records[1]
    result = cascade.localize(
        read_image_file(queries.root / record.path), LocalizeOptions(map=artifact.name, until="retrieve")
    )
    detail = stage(result, "retrieve").detail
    # held-out LR@10 is 100% on the town: the map restricts its searches
    assert artifact.manifest.dnc.restrict_retrieval is True
    if stage(result, "classify").status == "ok":
        assert detail["scope"] == "cells" and detail["searched"] < len(artifact.images)
    else:
        assert detail["scope"] == "exhaustive" and "exhaustive retrieval" in detail["fallback"]


def test_a_tiny_budget_degrades_honestly(town_cascade):
    cascade, artifact, queries = town_cascade
    record = queries.records[0]
    result = cascade.localize(
        read_image_file(queries.root / record.path), LocalizeOptions(map=artifact.name, budget_ms=1)
    )
    assert result.location is None and result.status == "failed"
    assert all(s.status == "timeout" for s in result.stages), [(s.stage, s.status) for s in result.stages]
    assert "budget of 1 ms spent" in stage(result, "classify").reason
    # the budget counts from the photo's arrival: a decode that took longer leaves no stage any
    result = cascade.localize(
        read_image_file(queries.root / record.path),
        LocalizeOptions(map=artifact.name, budget_ms=200),
        decode_ms=250.0,
    )
    assert all(s.status == "timeout" for s in result.stages), [(s.stage, s.status) for s in result.stages]
    reason = stage(result, "classify").reason
    assert reason == "budget of 200 ms spent before this stage (the photo's decode took 250 ms of it)"


def test_rerank_verifies_true_matches_and_rejects_elsewhere(shared_data, tmp_path):
    maps = tmp_path / "maps"
    build_map(
        shared_data / "landmarks" / "database",
        maps,
        "lm",
        BuildOptions(progress=False, rerank=get_preset("sift", max_image_size=640), rerank_calibration_queries=18),
    )
    registry = MapRegistry(maps)
    cascade = Cascade(registry, in_process_stages(registry))
    sacre = next((shared_data / "landmarks" / "queries").glob("*sacre_coeur*"))
    result = cascade.localize(read_image_file(sacre), LocalizeOptions(map="lm", until="rerank", matches_png=True))
    report = stage(result, "rerank")
    assert report.status in ("ok", "low_confidence") and report.detail["verified"] >= 1
    assert result.location.stage == "rerank" and "sacre_coeur" in result.candidates[0].path
    assert result.candidates[0].inliers >= 20
    assert result.images["matches"].startswith(b"\x89PNG")
    # a San Francisco street photo matches none of the five landmarks
    elsewhere = sorted((shared_data / "toy_sf" / "queries").glob("*.jpg"))[0]
    result = cascade.localize(read_image_file(elsewhere), LocalizeOptions(map="lm", until="rerank"))
    report = stage(result, "rerank")
    assert report.status == "no_match" and "the retrieval answer stands" in report.reason
    assert result.location.stage == "retrieve"
    assert all(c.inliers is not None and c.inliers < 20 for c in result.candidates[:10])
    # vloc eval --rerank: recall before and after re-ranking the top 10
    from index_builder.evaluate import evaluate
    from services.common.mapstore import MapArtifact

    report = evaluate(MapArtifact.open(maps, "lm"), shared_data / "landmarks" / "queries", progress=False, rerank_k=10)
    before, after = report["retrieval"]["R@1"], report["extra_tables"]["re-ranked top-10 (sift)"]["R@1"]
    assert after >= before and after >= 60  # measured 40 -> 80 (docs/rerank.md)
    assert report["rerank"]["queries_with_verified_top1"] >= 3


def test_weak_classification_falls_back_to_exhaustive_retrieval(shared_data, tmp_path):
    """Coordinates that have nothing to do with what the photos show (each photo put in one of
    four cells at random): the classifier cannot learn them, the build notices on its held-out
    split, and the cascade searches the whole map and says why."""
    photos = sorted((shared_data / "landmarks" / "database").glob("*.jpg")) + sorted(
        (shared_data / "toy_sf" / "database").glob("*.jpg")
    )
    rng = np.random.default_rng(0)
    rows = ["path,lat,lon"]
    for photo in photos:
        cell = rng.integers(4)
        rows.append(
            f"{photo},{45.0 + 0.0005 * (cell // 2) + rng.uniform(0, 1e-4)},{9.0 + 0.0007 * (cell % 2) + rng.uniform(0, 1e-4)}"
        )
    (tmp_path / "random.csv").write_text("\n".join(rows) + "\n")
    from services.descriptor.preprocessing import Preprocess
    from services.index.dnc import DnCConfig

    maps = tmp_path / "maps"
    built = build_map(
        tmp_path / "random.csv",
        maps,
        "random",
        BuildOptions(
            progress=False,
            preprocess=Preprocess("shorter_side", 256),
            dnc=DnCConfig(min_images=5, heldout_fraction=0.3),
            dnc_top_n=1,
        ),
    )
    assert built.manifest.dnc.restrict_retrieval is False
    registry = MapRegistry(maps)
    cascade = Cascade(registry, in_process_stages(registry))
    result = cascade.localize(read_image_file(photos[0]), LocalizeOptions(map="random", until="retrieve"))
    retrieve = stage(result, "retrieve")
    assert retrieve.detail["scope"] == "exhaustive" and retrieve.detail["searched"] == len(photos)
    assert "classification is weak on this map" in retrieve.detail["fallback"]


def test_images_no_cell_search_can_reach_keep_retrieval_exhaustive(shared_data, tmp_path):
    """Landmarks: two of the five landmarks have one database photo each, too few to train a
    cell (min_images=2) and with no trained neighbour, so a restricted search can never return
    them. The held-out split cannot see that (it samples trained cells, all classified right);
    the build must, and keep this map's retrieval exhaustive."""
    from services.descriptor.preprocessing import Preprocess
    from services.index.dnc import DnCConfig

    maps = tmp_path / "maps"
    built = build_map(
        shared_data / "landmarks" / "database",
        maps,
        "lm",
        BuildOptions(
            progress=False,
            preprocess=Preprocess("shorter_side", 256),
            dnc=DnCConfig(min_images=2, heldout_fraction=0.5),
        ),
    )
    section = built.manifest.dnc
    assert section.unreachable_images == 2 and section.report["dropped_cells"] == 2
    assert section.restrict_basis["heldout_lr"] == 1.0
    assert section.restrict_basis["reachable_fraction"] == round(16 / 18, 4)
    assert section.restrict_retrieval is False
    registry = MapRegistry(maps)
    cascade = Cascade(registry, in_process_stages(registry))
    query = sorted((shared_data / "landmarks" / "queries").glob("*.jpg"))[0]
    retrieve = stage(cascade.localize(read_image_file(query), LocalizeOptions(map="lm", until="retrieve")), "retrieve")
    assert retrieve.detail["scope"] == "exhaustive" and retrieve.detail["searched"] == 18
    assert "89% of images reachable by cell" in retrieve.detail["fallback"]


def test_the_warm_up_refines_the_first_database_image_before_the_map_is_ready(town, caplog):
    """The re-ranking's features, the SfM model, its SIFT workers and MCLoc's graphs loaded in
    the first request's budget (its refine took 15.8 s after `/readyz` said ready); the warm-up
    now localizes the map's first database image to refine, and PnP finds it."""
    import logging

    from services.gateway.warmup import warm_localization

    artifact, _ = town
    registry = MapRegistry(artifact.dir.parent.parent)  # a new process's registry and stages
    cascade = Cascade(registry, in_process_stages(registry))
    with caplog.at_level(logging.INFO, logger="vloc.health"):
        warm_localization(cascade)(artifact.name, artifact.version)
    [line] = [r.getMessage() for r in caplog.records if "refine warmed up" in r.getMessage()]
    assert line.startswith(f"map {artifact.name}: refine warmed up in ") and line.endswith("(ok)"), line
