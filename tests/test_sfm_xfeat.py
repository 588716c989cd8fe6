"""SfM maps built from XFeat (``vloc build --sfm --sfm-features xfeat``): the re-ranking's
extractor and matcher imported into COLMAP's database, verified and mapped by COLMAP; PnP
extracts the query's XFeat and matches it the same way. Also the refusals: a map whose SfM
features this code does not know, and XFeat where the model is triangulated, not reconstructed."""

from __future__ import annotations

import re

import numpy as np
import pytest

from services.common.errors import DatasetError, InvalidOption, MapFormatError

SACRE_COEUR = "sacre_coeur"


@pytest.fixture(scope="module")
def xfeat_model(shared_data, tmp_path_factory):
    """The ten Sacre-Coeur photos (nine database + the query) reconstructed from XFeat
    (xfeat-mnn's configuration, the default without an XFeat re-ranking preset), and the
    model re-mapped without the query: (model, names, folder, query row, fold)."""
    from index_builder.sfm import incremental_model
    from services.pose.sfm_features import build_feature_config, sfm_features

    folder = tmp_path_factory.mktemp("sacre_coeur_xfeat")
    photos = sorted((shared_data / "landmarks").glob(f"*/*{SACRE_COEUR}*"))
    for photo in photos:
        (folder / photo.name).symlink_to(photo)
    names = sorted(p.name for p in photos)
    kind = sfm_features("xfeat", build_feature_config("xfeat", None))
    model = incremental_model(folder, names, tmp_path_factory.mktemp("work"), progress=False, kind=kind)
    query = next(i for i, name in enumerate(names) if name in {p.name for p in photos if p.parent.name == "queries"})
    return model, names, folder, query, kind, model.fold(query)


@pytest.mark.slow
def test_an_xfeat_reconstruction_registers_the_photos_with_xfeat_descriptors(xfeat_model):
    model, names, *_ = xfeat_model
    assert len(model.poses) >= 8 and len(model.features.point_ids) > 300, (len(model.poses), model.features)
    features = model.features
    assert features.descriptors.dtype == np.float16 and features.descriptors.shape[1] == 64
    # XFeat descriptors are unit vectors (a SIFT layout would not be), and LighterGlue's sizes come along
    assert np.allclose(np.linalg.norm(features.descriptors.astype(np.float32), axis=1), 1.0, atol=0.01)
    assert [tuple(s) for s in features.image_sizes] == [
        (model.cameras[r].width, model.cameras[r].height) for r in features.image_ids
    ]


@pytest.mark.slow
def test_the_held_out_query_photo_is_localized_by_pnp_with_xfeat(xfeat_model):
    """The query photo against the model re-mapped without it (extracted and matched with
    XFeat, as the pose stage does), against its pose in the model of all ten."""
    from index_builder.sfm import localize_held_out, scene_distance
    from services.common.images import read_image_file

    model, names, folder, query, kind, fold = xfeat_model
    others = [i for i in range(len(names)) if i != query]
    held = localize_held_out(model, query, read_image_file(folder / names[query]), others, 5, kind, fold=fold)
    assert not held.reason, held.reason
    distance = scene_distance(model)
    assert held.position_error < 0.05 * distance and held.angle_deg < 2.0, held.report()
    assert held.result.inliers >= 100 and "xfeat" in held.result.seconds


@pytest.mark.slow
def test_the_pose_stage_localizes_with_a_maps_xfeat_model(xfeat_model, tmp_path):
    """What the pose stage loads from a map built with XFeat: the query's XFeat matched to the
    candidates' stored XFeat keypoints, the answer timed by its extraction."""
    from services.common.images import read_image_file
    from services.pose.sfm_map import SfmLocalizer

    model, names, folder, query, kind, (features, _) = xfeat_model
    artifact = _sfm_map(tmp_path, "xfeat", kind.config(), features, names)
    out, pose = SfmLocalizer(artifact).localize(read_image_file(folder / names[query]), list(features.image_ids), None)
    assert out.status == "ok" and pose is not None, out.detail
    assert out.detail["inliers"] >= 100 and out.detail["reprojection_error_px"] < 4.0, out.detail
    assert "xfeat" in out.detail["seconds"] and "sift" not in out.detail["seconds"]


def test_xfeat_keypoints_come_back_in_the_original_pixels(shared_data):
    """XFeat runs on the image downscaled to the preset's 1024 px long side; the SfM and PnP
    keypoints are in the photo's own pixels (COLMAP's convention), or they would not meet its
    cameras: the photo enlarged twice gives its keypoints at twice the coordinates."""
    import cv2

    from services.common.images import read_image_file
    from services.pose.sfm_features import build_feature_config, sfm_features

    rgb = read_image_file(shared_data / "pairs" / "DSC_0410.JPG")  # 1024 x 682: not downscaled
    enlarged = cv2.resize(rgb, (2 * rgb.shape[1], 2 * rgb.shape[0]), interpolation=cv2.INTER_LINEAR)
    kind = sfm_features("xfeat", build_feature_config("xfeat", None))
    original, twice = kind.extract(rgb), kind.extract(enlarged)
    assert twice.size == (2048, 1364) and len(original.keypoints) > 500
    matches = kind.match(twice, original)
    assert len(matches) > 300
    offsets = np.linalg.norm(twice.keypoints[matches[:, 0]] / 2 - original.keypoints[matches[:, 1]], axis=1)
    assert np.median(offsets) < 1.0, np.median(offsets)


def _sfm_map(maps_dir, features: str, config: dict | None = None, stored=None, names=("a.jpg", "b.jpg")):
    """A map whose SfM section records ``features`` (and ``config``), with ``stored`` as its
    sfm/features.npz (default: two images observing one point)."""
    from services.common.datasets import ImageRecord
    from services.common.mapstore import ImageTable, MapArtifact, MapWriter
    from services.pose.pnp import SfmFeatures

    stored = stored or SfmFeatures(
        image_ids=np.array([0, 1]),
        offsets=np.array([0, 1, 2]),
        keypoints=np.zeros((2, 2), np.float32),
        descriptors=np.zeros((2, 64), np.float16),
        observed_ids=np.array([0, 0]),
        point_ids=np.array([0]),
        xyz=np.zeros((1, 3)),
        image_sizes=np.array([[64, 48], [64, 48]]),
    )
    table = ImageTable.from_records([ImageRecord.from_latlon(n, 45.0, 9.0) for n in names])
    with MapWriter(maps_dir, "m", "v1") as writer:
        writer.save_images(table)
        np.save(writer.dir / "descriptors.npy", np.eye(len(names), 4, dtype=np.float32))
        (writer.dir / "sfm").mkdir()
        stored.save(writer.dir / "sfm" / "features.npz")
        sfm = {
            "features": features,
            "feature_config": config,
            "source": "test",
            "images": len(names),
            "registered_images": len(stored.image_ids),
            "points3d": len(stored.point_ids),
            "georegistration": {"registered": False, "reason": "test"},
        }
        writer.publish(
            {
                "model": {"name": "m", "config": {}},
                "descriptor": {"dim": 4, "raw_dim": 4, "preprocessing": {}},
                "index": {"factory": "Flat", "ntotal": len(names)},
                "counts": {"images": len(names)},
                "frame": {"type": "wgs84"},
                "stages": {"retrieve": {"available": True}, "refine": {"available": True}},
                "sfm": sfm,
            }
        )
    return MapArtifact.open(maps_dir, "m")


@pytest.mark.parametrize(
    ("features", "message"),
    [
        ("superpoint", "built from 'superpoint' features, which this vloc cannot match (it knows sift, xfeat)"),
        ("xfeat", "SfM feature configuration is not valid: XFeat SfM features need their configuration"),
    ],
)
def test_a_map_whose_sfm_features_cannot_be_matched_is_refused_with_the_reason(tmp_path, features, message):
    from services.pose.service import MapPose

    artifact = _sfm_map(tmp_path, features)  # the map itself opens: retrieval can still serve it
    with pytest.raises(MapFormatError, match=re.escape(message)):
        MapPose(artifact)


def test_xfeat_is_refused_before_the_build_where_the_model_is_triangulated(tmp_path):
    from index_builder.sfm import check_sfm_features
    from services.common.datasets import ImageRecord
    from services.common.mapstore import ImageTable

    camera = {"model": "PINHOLE", "width": 64, "height": 48, "params": [50.0, 50.0, 32.0, 24.0]}
    posed = ImageTable.from_records(
        [
            ImageRecord.from_latlon(n, 45.0, 9.0, qvec=(1.0, 0.0, 0.0, 0.0), tvec=(0.0, 0.0, 0.0), camera=camera)
            for n in ("a.jpg", "b.jpg")
        ]
    )
    with pytest.raises(DatasetError, match="a CSV with every pose is triangulated from sift features only"):
        check_sfm_features("xfeat", posed, None)
    with pytest.raises(DatasetError, match="--colmap-model is triangulated"):
        check_sfm_features("xfeat", posed, tmp_path)
    check_sfm_features("sift", posed, tmp_path)  # SIFT is what they are triangulated from
    with pytest.raises(InvalidOption, match="unknown SfM features 'superpoint'; use sift, xfeat"):
        check_sfm_features("superpoint", posed, None)


def test_the_cli_offers_the_map_formats_sfm_features(capsys):
    from index_builder.cli import build_parser
    from services.common.manifest import SFM_FEATURES

    parser = build_parser()
    assert parser.parse_args(["build", "photos", "--name", "m", "--sfm", "--sfm-features", "xfeat"]).sfm_features == (
        "xfeat"
    )
    with pytest.raises(SystemExit):
        parser.parse_args(["build", "photos", "--name", "m", "--sfm", "--sfm-features", "superpoint"])
    assert "choose from " + ", ".join(repr(name) for name in SFM_FEATURES) in capsys.readouterr().err
