"""Pose and camera conventions (COLMAP world-to-camera, centre = -R^T t) as property tests."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.errors import InvalidInput, InvalidOption
from services.common.geometry import (
    Camera,
    Pose,
    axis_angle_to_matrix,
    horizontal_basis,
    matrix_to_quat,
    pose_errors,
    quat_to_matrix,
    rotation_angle_deg,
)

unit = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1)
translations = st.tuples(*(st.floats(-100.0, 100.0, allow_nan=False),) * 3)
poses = st.builds(Pose, quaternions, translations)


@given(quaternions)
def test_quaternion_matrix_round_trip(q):
    rot = quat_to_matrix(q)
    assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(rot), 1.0)
    back = matrix_to_quat(rot)
    expected = np.asarray(q) / np.linalg.norm(q)
    expected *= np.sign(expected[0]) if expected[0] != 0 else 1.0
    # q and -q are the same rotation: compare up to sign
    assert min(np.abs(back - expected).max(), np.abs(back + expected).max()) < 1e-7
    assert np.allclose(quat_to_matrix(back), rot, atol=1e-9)


@given(poses)
def test_centre_is_minus_rt_t_and_maps_to_the_camera_origin(pose):
    assert np.allclose(pose.center, -pose.R.T @ pose.t)
    assert np.allclose(pose.transform(pose.center[None])[0], 0.0, atol=1e-8)
    assert np.allclose(Pose.from_center(pose.R, pose.center).tvec, pose.tvec, atol=1e-8)


@given(poses, poses)
def test_compose_and_inverse(a, b):
    points = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(a.compose(b).transform(points), a.transform(b.transform(points)), atol=1e-7)
    identity = a.compose(a.inverse())
    assert np.allclose(identity.R, np.eye(3), atol=1e-8) and np.allclose(identity.t, 0.0, atol=1e-6)


@given(poses, st.floats(0.0, 10.0), st.floats(0.0, 170.0), st.integers(0, 2**31))
def test_offset_has_exactly_the_requested_errors(pose, distance, angle, seed):
    moved = pose.offset(np.random.default_rng(seed), distance, angle)
    translation, rotation = pose_errors(moved, pose)
    assert translation == pytest.approx(distance, abs=1e-6)
    assert rotation == pytest.approx(angle, abs=1e-4)


@given(st.integers(0, 2**31))
def test_look_at_puts_the_target_on_the_principal_point_upright(seed):
    rng = np.random.default_rng(seed)
    eye, target = rng.normal(size=3) * 10, rng.normal(size=3)
    camera = Camera.pinhole(640, 480, 500.0)
    pose = Pose.look_at(eye, target, up=(0, 0, 1))
    pixel, depth = pose.project(camera, target[None])
    assert np.allclose(pixel[0], [320.0, 240.0], atol=1e-6) and depth[0] > 0
    # a point above the target appears higher in the image (smaller v), x stays
    above, _ = pose.project(camera, (target + [0, 0, 0.1])[None])
    assert above[0, 1] < 240.0


@given(st.floats(0.05, 4.0))
def test_scaling_a_camera_scales_the_projection(factor):
    camera = Camera("SIMPLE_PINHOLE", 1919, 1079, (1847.53, 959.5, 539.5))
    small = camera.resized(round(1919 * factor), round(1079 * factor))
    points = np.array([[0.3, -0.2, 4.0], [-1.0, 0.5, 9.0]])
    sx, sy = small.width / camera.width, small.height / camera.height
    assert np.allclose(small.project(points), camera.project(points) * [sx, sy], atol=1e-9)


@pytest.mark.parametrize(
    "model, params, opencv_distortion",
    [
        ("OPENCV", (2800, 2790, 2010, 1490, -0.12, 0.05, 0.001, -0.002), (-0.12, 0.05, 0.001, -0.002)),
        ("SIMPLE_RADIAL", (2800, 2000, 1500, -0.1), (-0.1, 0, 0, 0)),
        ("RADIAL", (2800, 2000, 1500, -0.1, 0.03), (-0.1, 0.03, 0, 0)),
    ],
)
def test_a_resized_camera_keeps_its_distortion(model, params, opencv_distortion):
    """OpenCV's projection (not vloc's code) through the full-size camera, halved, is its
    projection through the half-size camera: the distortion terms survive the resize (they were
    dropped, 74 px off at a corner for the OPENCV case)."""
    import cv2

    def opencv_pixels(K, distortion, points):
        pixels, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, np.asarray(distortion, np.float64))
        return pixels[:, 0]

    full = Camera(model, 4000, 3000, params)
    half = full.resized(2000, 1500)
    points = np.array([[0.7, 0.5, 1.0], [-0.6, 0.4, 1.0], [0.1, -0.2, 2.0]])
    assert half.model == "OPENCV"
    expected = opencv_pixels(full.K, opencv_distortion, points) / 2
    assert np.allclose(opencv_pixels(half.K, half.params[4:], points), expected, atol=1e-9)
    assert full.resized(4000, 3000) == Camera(
        "OPENCV", 4000, 3000, (*full.K[[0, 1, 0, 1], [0, 1, 2, 2]], *opencv_distortion)
    )


def test_intrinsics_of_another_aspect_ratio_are_refused():
    landscape = Camera.pinhole(4000, 3000, 3000)
    landscape.check_describes(1000, 750)
    landscape.check_describes(1001, 750)  # a side rounded on its own
    Camera.pinhole(4000, 3000, 3000).check_describes(101, 75)  # floored to 100 px: 101 x 75, 1.0 % off
    Camera.pinhole(1920, 1080, 1500).check_describes(1920, 1088)  # a codec's padded frame
    with pytest.raises(InvalidOption, match=r"describe a 4000x3000 image and the photo is 1500x2000 \(turned"):
        landscape.check_describes(1500, 2000)
    with pytest.raises(InvalidOption, match="the aspect ratios differ"):
        landscape.check_describes(1600, 900)


def test_camera_models_and_validation():
    assert Camera.from_colmap_line("1 SIMPLE_PINHOLE 1919 1079 1847.53 959.5 539.5").fx == 1847.53
    pinhole = Camera("PINHOLE", 100, 80, (90, 95, 49, 41))
    assert (pinhole.fx, pinhole.fy, pinhole.cx, pinhole.cy) == (90, 95, 49, 41)
    assert Camera("SIMPLE_RADIAL", 100, 80, (90, 50, 40, 0.01)).ignores_distortion
    assert Camera.pinhole(100, 80, 90).scaled_to(50).width == 50
    with pytest.raises(InvalidInput, match="takes 3 parameters"):
        Camera("SIMPLE_PINHOLE", 100, 80, (1.0, 2.0))
    with pytest.raises(InvalidInput, match="not supported"):
        Camera("FISHEYE_42", 100, 80, (1.0,))
    with pytest.raises(InvalidInput):
        Pose((0, 0, 0, 0), (0, 0, 0))


@given(st.tuples(*(st.floats(-1, 1),) * 3).filter(lambda v: np.linalg.norm(v) > 0.1))
def test_horizontal_basis_is_orthonormal_with_up_last(up):
    basis = horizontal_basis(up)
    assert np.allclose(basis @ basis.T, np.eye(3), atol=1e-9)
    assert np.allclose(basis[2], np.asarray(up) / np.linalg.norm(up))


@settings(max_examples=50)
@given(st.floats(0.0, 179.0), st.integers(0, 2**31))
def test_axis_angle_rotation_angle(angle, seed):
    axis = np.random.default_rng(seed).normal(size=(1, 3))
    rot = axis_angle_to_matrix(axis, np.radians([angle]))[0]
    assert rotation_angle_deg(rot, np.eye(3)) == pytest.approx(angle, abs=1e-5)


def test_a_principal_point_far_outside_the_image_is_refused():
    """cx, cy = 5000, -3000 for a 320x240 photo (another image's numbers, or swapped params) was
    taken and cost the pose with a reason about PnP's sigma; now refine says the intrinsics are not
    this photo's camera (as for another aspect ratio: the request is answered, refine skipped with
    the reason, since a JSON schema cannot bound the point by the image's size). A lens-shifted
    camera's point off the centre, even a little outside the image, is still taken."""
    for cx, cy in ((160, 120), (0, 0), (320, 240), (-150, 100), (470, 350)):
        Camera("PINHOLE", 320, 240, (300, 300, cx, cy)).check_describes(640, 480)
    for cx, cy in ((5000, -3000), (161, -121), (481, 120), (-161, 120)):
        with pytest.raises(InvalidOption, match="is more than half the image outside their 320x240 image"):
            Camera("PINHOLE", 320, 240, (300, 300, cx, cy)).check_describes(320, 240)
