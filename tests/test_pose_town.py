"""The procedural demo town: deterministic, geo-registered, and refinable at street level."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from PIL import Image, ImageFilter

from services.common.geometry import axis_angle_to_matrix, pose_errors, random_unit_vectors
from services.common.georegistration import GeoRegistration
from services.pose.mcloc import refine
from services.pose.render import load_scene
from services.pose.town import (
    STREET_CAMERA,
    generate_town,
    render_street_database,
    street_pose,
    write_town,
)


@pytest.fixture(scope="module")
def town():
    return generate_town(seed=0)


@pytest.fixture(scope="module")
def town_scene(town):
    return town.scene()


def digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_same_seed_same_bytes_other_seed_other_town(tmp_path, town):
    write_town(town, tmp_path / "a")
    write_town(generate_town(seed=0), tmp_path / "b")
    write_town(generate_town(seed=1), tmp_path / "c")
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    assert set(digest(tmp_path / "a")) == {"town.obj", "town.mtl", "ground.png", "facades.png"}
    assert digest(tmp_path / "a")["town.obj"] != digest(tmp_path / "c")["town.obj"]


def test_written_obj_renders_like_the_in_memory_town(tmp_path, town, town_scene):
    loaded = load_scene(write_town(town, tmp_path), up=(0, 0, 1))
    pose = street_pose(*town.streets[0][0], heading_deg=0.0)
    a = town_scene.render(STREET_CAMERA, pose).color[0].astype(int)
    b = loaded.render(STREET_CAMERA, pose).color[0].astype(int)
    assert np.median(np.abs(a - b)) <= 1 and np.mean(np.abs(a - b) > 10) < 0.01


def test_street_database_poses_headings_and_geo(town, town_scene):
    database = render_street_database(town, town_scene, spacing=20.0, headings=(0.0, 90.0))
    assert database.images.shape == (len(database.poses), 240, 320, 3)
    records = database.geo_records()
    for record, pose, heading in zip(records, database.poses, database.headings):
        # the compass heading at the camera: the scene's north is the anchor's, which turns from
        # the camera's by the meridians' convergence (at most ~0.001 deg across the town)
        assert abs((record["heading"] - heading + 180.0) % 360.0 - 180.0) <= 1e-3
        assert record["height"] == pytest.approx(town.geo.height + 1.6)
        back = town.geo.from_latlon(record["lat"], record["lon"], record["height"])[0]
        assert np.allclose(back, pose.center, atol=1e-6)
    # street views see facades and street, not the void: few black (sky) pixels in the lower half
    lower = database.images[:, 120:]
    assert (lower.max(-1) == 0).mean() < 0.05
    # distinct places look different
    assert np.abs(database.images[0].astype(int) - database.images[-1].astype(int)).mean() > 20


def test_geo_registration_axes_are_east_north_up():
    geo = GeoRegistration(45.0, 7.0, 100.0)
    lat, lon, height = geo.to_latlon([[0.0, 1000.0, 5.0]])[0]
    # the ellipsoid curves away below the tangent plane: d^2 / 2R for the Earth's radii of curvature
    assert lat > 45.0 and lon == pytest.approx(7.0) and 1000.0**2 / 12.8e6 < height - 105.0 < 1000.0**2 / 12.7e6
    assert 111_000 < 1000.0 / (lat - 45.0) < 111_300  # metres per degree of latitude near 45 N
    lat, lon, _ = geo.to_latlon([[1000.0, 0.0, 0.0]])[0]
    assert lon > 7.0 and lat == pytest.approx(45.0)


@pytest.mark.slow
def test_street_level_refinement_from_1_2_m_and_5_10_degrees(town, town_scene):
    rng = np.random.default_rng(7)
    errors = []
    for k, (distance, degrees) in enumerate([(1.0, 5.0), (2.0, 10.0), (1.0, 10.0), (2.0, 5.0)]):
        start, end = town.streets[k % 4]
        x, y = start + (end - start) * rng.uniform(0.1, 0.9)
        heading = (0.0 if k % 2 == 0 else 90.0) + rng.choice([0.0, 180.0]) + rng.uniform(-30, 30)
        truth = street_pose(x, y, heading, 1.6 + rng.uniform(-0.1, 0.2), rng.uniform(-3, 3))
        rendered = town_scene.render(STREET_CAMERA, truth).color[0]
        query = np.clip(rendered * 1.15 * np.array([1.0, 0.95, 0.85]) + 10 + rng.normal(0, 6, rendered.shape), 0, 255)
        query = np.asarray(Image.fromarray(query.astype(np.uint8)).filter(ImageFilter.GaussianBlur(0.8)))
        # a street-level prior (GPS, retrieval) is off horizontally; its height is about right
        angle = rng.uniform(0, 2 * np.pi)
        offset = np.array([np.cos(angle), np.sin(angle), 0.0]) * distance
        turn = axis_angle_to_matrix(random_unit_vectors(rng, 1), np.radians([degrees]))[0]
        init = truth.moved(offset, turn)
        result = refine(query, STREET_CAMERA, init, town_scene, preset="cpu", seed=k)
        assert result.status == "ok"
        errors.append(pose_errors(result.pose, truth))
    median_translation, median_rotation = np.median(errors, axis=0)
    assert median_translation < 0.25, errors
    assert median_rotation < 2.0, errors


def test_the_demo_renders_as_many_queries_as_asked_each_near_a_database_view(tmp_path):
    """``vloc demo``'s generator: the count is a parameter (the demo keeps its six), each query's
    true pose (beside the folder) within 2 m of a database camera but at none; none is refused
    before any rendering."""
    import json

    from index_builder.demo import QUERIES, QUERY_POSES_FILE, generate_dataset
    from services.common.datasets import load_dataset
    from services.common.geometry import Pose

    assert QUERIES == 6
    csv_path, _, queries = generate_dataset(tmp_path, queries=9)
    truth = json.loads((tmp_path / QUERY_POSES_FILE).read_text())
    assert len(list(queries.glob("*.jpg"))) == len(truth) == 9
    database = load_dataset(csv_path).records
    centres = np.array([Pose(tuple(r.qvec), tuple(r.tvec)).center for r in database])
    for pose in truth.values():
        distance = np.linalg.norm(centres - Pose(tuple(pose["qvec"]), tuple(pose["tvec"])).center, axis=1)
        assert 0.0 < distance.min() <= 2.0 + 1e-6, distance.min()
    with pytest.raises(ValueError, match="at least one query, not 0"):
        generate_dataset(tmp_path / "none", queries=0)
