"""Structure-from-motion maps and the PnP refine method on real photos: the geo-registration's
similarity fit, the Sacre-Coeur map (built with ``--sfm`` from the nine database photos, its
held-out calibration a leave-one-out over them, the tenth photo localized through the cascade),
a query the model cannot see, maupertuis against its given poses, the DSC_0410/0411 pair's
relative pose against a direct two-view estimate, and a reconstruction that registers nothing
(sacre_coeur1/2, day and night)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.geometry import Pose, axis_angle_to_matrix, rotation_angle_deg
from services.common.georegistration import Similarity, fit_similarity_ransac

SACRE_COEUR = "sacre_coeur"


# --------------------------------------------------------------------------- geo-registration


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    scale=st.floats(0.05, 50.0),
    outliers=st.integers(0, 6),
)
def test_similarity_fit_recovers_a_known_transform_under_outliers(seed, scale, outliers):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    truth = Similarity(scale, axis_angle_to_matrix(axis, rng.uniform(0, math.pi)), rng.normal(0, 100, 3))
    # camera centres spread over a 200 m town in ENU, 1 m GPS noise, some GPS positions far off
    targets = np.column_stack([rng.uniform(-100, 100, (20, 2)), rng.uniform(-2, 2, 20)])
    source = truth.inverse().apply(targets)
    noisy = targets + rng.normal(0, 1.0, targets.shape)
    bad = rng.choice(20, outliers, replace=False)
    noisy[bad] += rng.uniform(60, 200, (outliers, 3)) * rng.choice([-1, 1], (outliers, 3))
    fit = fit_similarity_ransac(source, noisy, threshold_m=10.0)
    assert fit.similarity is not None, fit.reason
    assert set(np.flatnonzero(~fit.inliers)) == set(bad.tolist())
    mapped = fit.similarity.apply(source)
    assert np.abs(mapped - targets).max() < 3.0  # 20 points with 1 m noise
    assert abs(fit.similarity.scale / scale - 1) < 0.02
    assert rotation_angle_deg(fit.similarity.rotation, truth.rotation) < 1.0
    report = fit.report()
    assert report["registered"] and report["inliers"] == 20 - outliers and len(report["residuals_m"]) == 20


def test_similarity_transforms_poses_consistently():
    rng = np.random.default_rng(1)
    similarity = Similarity(3.0, axis_angle_to_matrix(np.array([0.2, 1.0, -0.3]), 0.7), np.array([5.0, -2.0, 1.0]))
    pose = Pose.look_at(eye=[1.0, 2.0, 0.5], target=[0.0, 0.0, 0.0])
    points = rng.normal(size=(10, 3))
    moved = similarity.transform_pose(pose)
    # the same pixels from the moved camera of the moved points, and its centre is the moved centre
    np.testing.assert_allclose(moved.center, similarity.apply(pose.center[None])[0], atol=1e-9)
    a, b = pose.transform(points), moved.transform(similarity.apply(points))
    np.testing.assert_allclose(a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:], atol=1e-9)


@pytest.mark.parametrize(
    ("targets", "reason"),
    [
        (np.zeros((9, 3)), "1 distinct position"),
        (np.column_stack([np.linspace(0, 80, 9), np.linspace(0, 40, 9), np.zeros(9)]), "lie on a line"),
    ],
)
def test_an_unregistrable_model_says_why(targets, reason):
    source = np.random.default_rng(0).normal(size=(9, 3))
    fit = fit_similarity_ransac(source, targets, threshold_m=10.0)
    assert fit.similarity is None and reason in fit.reason
    assert fit.report() == {"registered": False, "reason": fit.reason}


# --------------------------------------------------------------------------- Sacre-Coeur


@pytest.fixture(scope="module")
def sacre_coeur_map(shared_data, tmp_path_factory):
    """The nine Sacre-Coeur database photos built with ``--sfm`` (no re-ranking: retrieval's
    candidates go straight to PnP). Every photo carries the landmark's one GPS position."""
    from index_builder.build import BuildOptions, build_map

    folder = tmp_path_factory.mktemp("sacre_coeur") / "database"
    folder.mkdir()
    for photo in sorted((shared_data / "landmarks" / "database").glob(f"*{SACRE_COEUR}*")):
        (folder / photo.name).symlink_to(photo)
    maps = tmp_path_factory.mktemp("maps")
    result = build_map(folder, maps, "sc", BuildOptions(sfm=True, progress=False))
    return result, maps


@pytest.mark.slow
def test_sacre_coeur_sfm_map_registers_all_and_stays_in_its_frame(sacre_coeur_map):
    result, _ = sacre_coeur_map
    section = result.manifest.sfm
    assert section.registered_images == 9 and section.models == 1 and section.points3d > 500
    assert not section.registered and "1 distinct position" in section.georegistration["reason"]
    assert result.manifest.stages["refine"].available
    assert {"sfm/features.npz", "sfm/model/points3D.bin"} <= set(result.manifest.files)


@pytest.mark.slow
def test_sacre_coeur_held_out_database_photos_localize_within_2deg_and_5pct(sacre_coeur_map):
    """The map's calibration is a leave-one-out over its nine photos: each localized (unknown
    intrinsics) against the model re-mapped without it, against its pose in the model of all."""
    result, _ = sacre_coeur_map
    localization = result.manifest.sfm.localization
    held, distance = localization["accuracy"]["held_out"], localization["scene_distance"]
    good = [h for h in held if "error" in h and h["error"] < 0.05 * distance and h["angle_deg"] < 2.0]
    assert len(good) >= 8, (held, distance)
    # the accuracy is the pose's own sigma times a calibrated factor, not a constant
    accuracy = localization["accuracy"]
    assert accuracy["position"]["n"] >= 8 and accuracy["position"]["factor"] > 0


@pytest.mark.slow
def test_the_tenth_photo_is_localized_by_pnp_in_the_model_frame(sacre_coeur_map, shared_data):
    from services.common.images import read_image_file
    from services.common.registry import MapRegistry
    from services.contracts.options import LocalizeOptions
    from services.embedded import in_process_cascade

    _, maps = sacre_coeur_map
    cascade = in_process_cascade(MapRegistry(maps))
    query = next((shared_data / "landmarks" / "queries").glob(f"*{SACRE_COEUR}*"))
    result = cascade.localize(read_image_file(query), LocalizeOptions(map="sc", budget_ms=60_000))
    refine = result.stages[-1]
    assert refine.stage == "refine" and refine.status == "ok", refine
    assert refine.detail["method"] == "pnp" and refine.detail["inliers"] >= 100
    assert refine.detail["reprojection_error_px"] < 4.0
    assert "not geo-registered" in refine.reason
    assert result.pose["method"] == "pnp" and result.pose["lat"] is None and result.pose["frame"].startswith("model")
    assert result.location.stage == "retrieve"  # the location stays the previous stage's


@pytest.mark.slow
def test_an_exif_focal_length_is_the_query_camera_and_the_answer_says_which(sacre_coeur_map, shared_data, tmp_path):
    """The tenth photo (780 x 1063, no EXIF) uploaded over REST with FocalLengthIn35mmFilm 41 mm
    written into a copy: PnP keeps that focal length (not refined), and the refine report says
    ``intrinsics_source: exif`` with the tags. 41 mm on the 36 x 24 mm frame is 55.6 deg across
    the diagonal, so the photo's 1318.5 px diagonal is seen by a focal length of
    659.2 / tan(27.8 deg) = 1249 px; the cascade without EXIF estimates 1259 px (docs/sfm.md)."""
    from fastapi.testclient import TestClient
    from PIL import ExifTags, Image

    from services.common.config import Settings
    from services.embedded import build_embedded_app

    _, maps = sacre_coeur_map
    query = next((shared_data / "landmarks" / "queries").glob(f"*{SACRE_COEUR}*"))
    exif = Image.Exif()
    exif.get_ifd(ExifTags.IFD.Exif)[ExifTags.Base.FocalLengthIn35mmFilm] = 41
    upload = tmp_path / "query.jpg"
    Image.open(query).save(upload, quality=95, exif=exif)
    half_fov = math.atan(math.hypot(36, 24) / 2 / 41)
    expected_px = math.hypot(780, 1063) / 2 / math.tan(half_fov)
    with TestClient(build_embedded_app(Settings(maps_dir=maps, cache_ttl_s=0))) as client:
        response = client.post(
            "/localize", params={"map": "sc", "budget_ms": 60_000}, files={"image": upload.read_bytes()}
        )
    assert response.status_code == 200, response.text
    refine = response.json()["stages"][-1]
    assert refine["stage"] == "refine" and refine["status"] == "ok", refine
    detail = refine["detail"]
    assert detail["method"] == "pnp" and detail["intrinsics_source"] == "exif" and detail["inliers"] >= 100
    assert detail["exif_focal"]["from"] == "FocalLengthIn35mmFilm 41 mm"
    assert detail["exif_focal"]["focal_px"] == pytest.approx(expected_px, rel=1e-9)
    assert detail["camera"]["params"][0] == pytest.approx(expected_px, rel=1e-9)  # given, not re-estimated
    assert abs(expected_px / 1259 - 1) < 0.02


@pytest.mark.slow
def test_a_pose_eval_draws_each_pnp_query_with_its_reprojected_inliers(sacre_coeur_map, tmp_path):
    """``vloc eval`` on a query CSV with poses: a database photo as the query, its pose in the
    map's own model as the truth (PnP against a model that contains it: near exact), so the pose
    report scores it and ``pose/000.png`` shows it beside the candidate that shares the most
    inliers, whose reprojections the PnP pose puts within RANSAC's error."""
    import csv

    import pycolmap
    from PIL import Image

    from index_builder.evaluate import evaluate
    from services.common.manifest import SfmSection
    from services.common.mapstore import MapArtifact

    _, maps = sacre_coeur_map
    artifact = MapArtifact.open(maps, "sc")
    photo = Path(artifact.manifest.source["path"]) / sorted(artifact.images.path)[1]
    model = pycolmap.Reconstruction(artifact.path(f"{SfmSection.MODEL_DIR}/images.bin").parent)
    truth = next(im for im in model.images.values() if Path(im.name).name == photo.name).cam_from_world()
    qvec = Pose.from_rt(truth.rotation.matrix(), truth.translation).qvec
    folder = tmp_path / "queries"
    folder.mkdir()
    (folder / photo.name).symlink_to(photo)
    with open(folder / "queries.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "lat", "lon", "qw", "qx", "qy", "qz", "tx", "ty", "tz"])
        writer.writerow([photo.name, 48.88671, 2.34310, *qvec, *truth.translation])
    report = evaluate(artifact, folder / "queries.csv", out_dir=tmp_path / "eval", progress=False)
    pose = report["pose"]
    assert pose["queries"] == 1 and pose["refined"] == 1, pose
    entry = pose["per_query"][0]
    assert entry["method"] == "pnp" and entry["error"] < 0.01 and entry["angle_deg"] < 0.5, entry
    # which camera the pose assumed, counted: a Flickr photo's own, estimated (its candidates are
    # other people's cameras)
    assert entry["intrinsics"] == "estimated" and pose["intrinsics"] == {"estimated": 1}, pose
    png = tmp_path / "eval" / "pose" / "000.png"
    assert entry["png"] == str(png) and png.is_file()
    with Image.open(png) as picture:
        assert picture.format == "PNG" and picture.size == (960, 440)
    drawn = entry["png_inliers"]
    assert drawn["shared"] >= 100 and drawn["reprojection_px"] < 4.0, drawn
    assert json.loads((tmp_path / "eval" / "eval.json").read_text())["pose"]["per_query"][0]["png"] == str(png)


@pytest.mark.slow
def test_a_photo_the_model_cannot_see_is_low_confidence_with_the_reason(sacre_coeur_map, shared_data):
    from services.common.images import read_image_file
    from services.common.mapstore import MapArtifact
    from services.pose.sfm_map import SfmLocalizer

    _, maps = sacre_coeur_map
    localizer = SfmLocalizer(MapArtifact.open(maps, "sc"))
    for name in ("st_pauls_cathedral", "united_states_capitol", "piazza_san_marco"):
        photo = next((shared_data / "landmarks" / "queries").glob(f"*{name}*"))
        out, pose = localizer.localize(read_image_file(photo), list(range(9)), None)
        assert pose is None and out.status == "low_confidence", (name, out.detail)
        assert out.detail["message"] and "accuracy_m" not in out.detail


# --------------------------------------------------------------------------- maupertuis


@pytest.mark.slow
def test_maupertuis_photos_localize_against_the_model_without_their_observations(shared_data):
    """Each of the four drone photos against points triangulated (from the given poses) by the
    other three only, with the given intrinsics, and without any as a map serves them (the other
    photos' cameras' focal ratios known): errors against the given poses."""
    from index_builder.sfm import KnownPoseTriangulation
    from services.common.images import read_image_file
    from services.pose.colmap import read_colmap_cameras, read_colmap_images
    from services.pose.pnp import ImageFeatures, localize

    folder = shared_data / "maupertuis"
    cameras = read_colmap_cameras(folder / "reconstruction" / "cameras.txt")
    images = read_colmap_images(folder / "reconstruction" / "images.txt")
    rows = sorted(images)
    triangulation = KnownPoseTriangulation(
        {i: cameras[images[i].camera_id] for i in rows},
        {i: images[i].pose for i in rows},
        {i: read_image_file(folder / "images" / images[i].name) for i in rows},
        progress=False,
    )
    baseline = max(np.linalg.norm(images[a].pose.center - images[b].pose.center) for a in rows for b in rows)
    errors, unknown, kept = {}, {}, {}
    by_row = {j: cameras[images[j].camera_id] for j in rows}
    for i in rows:
        camera = cameras[images[i].camera_id]
        query = ImageFeatures(triangulation.keypoints[i], triangulation.descriptors[i], (camera.width, camera.height))
        others, features = [j for j in rows if j != i], triangulation.features(without=i)
        for intrinsics, out in ((camera, errors), (None, unknown)):
            result = localize(query, intrinsics, "request", others, features.with_cameras(by_row))
            assert result.trusted, (images[i].name, intrinsics, result.reason)
            out[images[i].name] = (
                float(np.linalg.norm(result.pose.center - images[i].pose.center)),
                float(rotation_angle_deg(result.pose.R, images[i].pose.R)),
            )
        kept[images[i].name] = result.intrinsics  # the last: without intrinsics
    # measured: 0.07-0.49 units (baseline 14.2) and 0.2-1.8 deg on these 16 kB JPEGs
    assert all(t < 0.06 * baseline and r < 3.0 for t, r in errors.values()), errors
    # without intrinsics the photos' one drone camera is the database's: PnP keeps its focal length
    # for three of four, posed as with the given intrinsics (the focal length estimated alone had
    # one 2.9 units off and refused two), and 00.jpg's own estimate is as good (0.59 units, 0.8 deg)
    assert list(kept.values()).count("database camera") >= 3, kept
    assert all(t < 0.06 * baseline and r < 3.0 for t, r in unknown.values()), unknown


# --------------------------------------------------------------------------- pairs


# relative pose of the DSC_0410/0411 model against the OpenCV five-point estimate with the
# model's cameras (docs/sfm.md): measured 0.12 deg / 0.56 deg. The pair turns by only 0.48 deg,
# so the rotation bound stays under that (a model that lost the rotation fails); the direction
# bound is below the oracle's own spread (200 bootstraps of its matches: median 2.7 deg, 95th
# percentile 7.4 deg) and far from a reversed baseline (179 deg)
PAIR_ROTATION_TOLERANCE_DEG = 0.3
PAIR_DIRECTION_TOLERANCE_DEG = 5.0


@pytest.mark.slow
def test_the_dsc_pair_relative_pose_agrees_with_a_direct_two_view_estimate(shared_data, tmp_path):
    """A two-photo database (mostly forward motion, median triangulation angle 0.8 deg) that
    COLMAP's default initialization cannot start from: the relaxed one reconstructs it, and the
    pose between the two cameras agrees with OpenCV's essential matrix on its own SIFT matches
    given the model's refined cameras."""
    import cv2

    from index_builder.sfm import RELAXED_INITIALIZATION, incremental_model
    from tests.two_view_oracle import pose_errors, relative_pose

    names = ["DSC_0410.JPG", "DSC_0411.JPG"]
    model = incremental_model(shared_data / "pairs", names, tmp_path, progress=False)
    assert model.initialization == RELAXED_INITIALIZATION and sorted(model.poses) == [0, 1]
    first, second = model.poses[0], model.poses[1]
    rotation = second.R @ first.R.T
    direction = second.t - rotation @ first.t
    direction /= np.linalg.norm(direction)
    # COLMAP's filter keeps only points seen under >= 1.5 deg, the relaxed gate notwithstanding
    xyz = model.features.xyz
    assert len(xyz) >= 100
    rays = [(xyz - pose.center) / np.linalg.norm(xyz - pose.center, axis=1, keepdims=True) for pose in (first, second)]
    angles = np.degrees(np.arccos(np.clip(np.sum(rays[0] * rays[1], axis=1), -1, 1)))
    assert angles.min() >= 1.5 - 1e-6, angles.min()

    gray = [cv2.imread(str(shared_data / "pairs" / name), cv2.IMREAD_GRAYSCALE) for name in names]
    direct = relative_pose(gray[0], gray[1], model.cameras[0], model.cameras[1])
    assert direct.inliers >= 200
    rotation_error, direction_error = pose_errors(rotation, direction, direct)
    assert rotation_error < PAIR_ROTATION_TOLERANCE_DEG and direction_error < PAIR_DIRECTION_TOLERANCE_DEG, (
        rotation_error,
        direction_error,
    )


@pytest.mark.slow
def test_a_reconstruction_that_registers_nothing_is_reported(shared_data, tmp_path):
    """sacre_coeur1/2 show the same facade by day and by night from far apart: SIFT finds 21
    tentative matches and geometric verification keeps none, so neither the default nor the
    relaxed initialization has a pair to start from and the build stops and says so."""
    from index_builder.sfm import incremental_model
    from services.common.errors import DatasetError

    with pytest.raises(DatasetError, match="registered no images of 2 .*also with the initialization relaxed"):
        incremental_model(shared_data / "pairs", ["sacre_coeur1.jpg", "sacre_coeur2.jpg"], tmp_path, progress=False)


def test_sift_pixels_go_back_to_the_photos_on_each_axis():
    """Each side of the downscaled image is rounded on its own: one factor for both put the
    bottom row of a 4000x3001 photo a pixel off."""
    from services.pose.pnp import SIFT_MAX_SIDE, sift_input

    gray, scale = sift_input(np.zeros((3001, 4000, 3), np.uint8))
    assert max(gray.shape) == SIFT_MAX_SIDE
    assert np.allclose(np.array(gray.shape[::-1]) * scale, [4000, 3001])
    assert np.array_equal(sift_input(np.zeros((600, 800, 3), np.uint8))[1], [1.0, 1.0])


def test_a_map_too_small_to_calibrate_pnp_says_how_many_images_it_had_and_needs():
    """The four-photo maupertuis map (one held-out image localized): the answer said "no
    held-out image was localized" and the sentence stopped at "the location stays"."""
    from services.pose.sfm_map import uncalibrated_reason

    said = uncalibrated_reason({"factor": None, "n": 1, "coverage": 0.9, "needs": 9})
    assert said == (
        "the map's build localized 1 of its held-out images and a radius at 90% coverage needs at "
        "least 9: build it with more images to calibrate PnP's accuracy"
    )
    assert "could not calibrate" in uncalibrated_reason({})  # a map built before `needs` was written


@pytest.mark.parametrize("depths, widened", [((9.5, 10.5), (4.0, math.inf)), ((2.0, 40.0), (1.0, 1.5))])
def test_an_estimated_focal_length_widens_the_pose_sigma_where_depth_cannot_tell_it(depths, widened):
    """A dolly zoom: points all about one depth fit as well from a step back with a longer focal
    length, so with the focal estimated the camera centre's sigma must grow (query89 of the demo
    town, 1.69 m off, stated 4.4 cm with the focal held fixed); points over a wide range of depths
    pin the focal, and the sigma barely moves. The oracle: the ratio of the two covariances."""
    from services.common.geometry import Camera
    from services.pose.pnp import pose_uncertainty, project

    camera = Camera("SIMPLE_PINHOLE", 320, 240, (240.0, 160.0, 120.0))
    pose = Pose((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    z = rng.uniform(*depths, 200)
    points3d = np.stack([rng.uniform(-0.6, 0.6, 200) * z, rng.uniform(-0.45, 0.45, 200) * z, z], 1)
    points2d = project(camera, pose, points3d) + rng.normal(0, 0.5, (200, 2))
    fixed, _ = pose_uncertainty(pose, camera, points2d, points3d)
    free, _ = pose_uncertainty(pose, camera, points2d, points3d, focal_estimated=True)
    assert widened[0] <= free / fixed <= widened[1], (fixed, free)


def _street(focal: float, seed: int, database_focal: float | None, points: int = 150):
    """A street seen down its length (two facades 6 m either side, 25-45 m ahead: the geometry
    that barely tells the focal length) photographed by a 320 x 240 camera of ``focal`` px at a
    known pose, 0.5 px of noise on its pixels; one database image observes every point, its
    camera of ``database_focal`` px (None: a map built before it recorded its cameras). The
    identity matcher pairs each query keypoint with its point: PnP's geometry alone is tested."""
    from services.common.geometry import Camera
    from services.pose.pnp import ImageFeatures, SfmFeatures, project

    rng = np.random.default_rng(seed)
    side = rng.choice([-6.0, 6.0], points)
    xyz = np.stack([side, rng.uniform(-1.6, 6.0, points), rng.uniform(25.0, 45.0, points)], 1)
    camera = Camera("SIMPLE_PINHOLE", 320, 240, (focal, 160.0, 120.0))
    truth = Pose.from_rt(axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), math.radians(3.0)), np.array([0.3, 0.1, 0.5]))
    pixels = project(camera, truth, xyz) + rng.normal(0, 0.5, (points, 2))
    query = ImageFeatures(pixels, np.zeros((points, 1)), (320, 240))
    ratios = None if database_focal is None else np.array([database_focal / 320])
    features = SfmFeatures(
        image_ids=np.array([0]),
        offsets=np.array([0, points]),
        keypoints=pixels.astype(np.float32),
        descriptors=np.zeros((points, 1)),
        observed_ids=np.arange(points),
        point_ids=np.arange(points),
        xyz=xyz,
        focal_ratios=ratios,
    )
    return query, features, truth


def _identity_matches(query, database):
    return np.stack([np.arange(len(query.keypoints))] * 2, axis=1)


def test_a_query_without_intrinsics_from_the_maps_camera_is_posed_at_the_database_focal_length():
    """Ten noise draws of the street, the query's camera the database's (240 px): the pose at the
    database's focal length is kept each time, and it is nearer the truth than the estimated
    focal length's (which wanders with the noise along the street: the demo town's query89). The
    oracle: the known pose."""
    from services.pose.pnp import localize

    kept, estimated = [], []
    for seed in range(10):
        query, features, truth = _street(240.0, seed, database_focal=240.0)
        result = localize(query, None, "", [0], features, match=_identity_matches)
        assert result.trusted and result.intrinsics == "database camera", result.reason
        assert result.camera.fx == pytest.approx(240.0) and result.other_intrinsics["source"] == "estimated"
        kept.append(np.linalg.norm(result.pose.center - truth.center))
        query, features, _ = _street(240.0, seed, database_focal=None)
        alone = localize(query, None, "", [0], features, match=_identity_matches)
        assert alone.intrinsics == "estimated" and alone.other_intrinsics is None  # a map without its cameras
        estimated.append(np.linalg.norm(alone.pose.center - truth.center))
    assert np.median(kept) < 0.5 * np.median(estimated), (kept, estimated)


def test_a_query_from_another_camera_keeps_its_estimated_focal_length():
    """The same street photographed at 300 px against a map of 240 px cameras: the database's
    focal length explains its pixels worse, so the estimated one is kept, within 3 % of the true
    300 px, and the answer says which hypothesis lost and how it fit."""
    from services.pose.pnp import localize

    for seed in range(5):
        query, features, truth = _street(300.0, seed, database_focal=240.0)
        result = localize(query, None, "", [0], features, match=_identity_matches)
        assert result.trusted and result.intrinsics == "estimated", (result.intrinsics, result.other_intrinsics)
        assert result.camera.fx == pytest.approx(300.0, rel=0.03)
        other = result.other_intrinsics
        assert other["source"] == "database camera" and other["focal_px"] == pytest.approx(240.0)
        assert other["reprojection_error_px"] is None or other["reprojection_error_px"] > result.reprojection_error_px
