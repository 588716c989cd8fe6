"""Lifting keypoints by rendered depth (``index_builder/sfm.py`` ``lift_by_depth``), the demo
town's SfM route: on a depth map worked out by hand (a wall 5 m ahead, a farther one 10 m ahead
on the right half, sky above), keypoints on either wall land on it and reproject onto themselves
through ``Pose.project``; those straddling the step or on the sky are not lifted."""

from __future__ import annotations

import numpy as np

from index_builder.sfm import lift_by_depth
from services.common.geometry import Camera, Pose

CAMERA = Camera.pinhole(320, 240, 240.0)


def test_keypoints_on_smooth_depth_lift_onto_their_surface_and_edges_are_dropped():
    pose = Pose.look_at(eye=(3.0, -2.0, 1.6), target=(3.0, 10.0, 1.6))  # looking north
    depth = np.zeros((240, 320), dtype=np.float32)
    depth[80:, :160] = 5.0  # rows 80.. are walls; the rows above are sky (nothing drawn)
    depth[80:, 160:] = 10.0
    rng = np.random.default_rng(0)
    near = np.c_[rng.uniform(2, 157, 200), rng.uniform(83, 238, 200)]  # pixel coordinates, centres at +0.5
    far = np.c_[rng.uniform(163, 318, 200), rng.uniform(83, 238, 200)]
    step = np.c_[rng.uniform(159.6, 160.4, 20), rng.uniform(100, 200, 20)]  # on the 5 m / 10 m edge
    sky = np.c_[rng.uniform(0, 320, 20), rng.uniform(0, 78, 20)]
    keypoints = np.concatenate([near, far, step, sky])

    xyz, keep = lift_by_depth(keypoints, depth, CAMERA, pose)

    assert keep[:400].all() and not keep[400:].any()
    # camera z is the wall's depth; the walls face the camera, so world y is 2 m behind it plus that
    assert np.allclose(xyz[:200, 1], -2.0 + 5.0) and np.allclose(xyz[200:, 1], -2.0 + 10.0)
    pixels, z = pose.project(CAMERA, xyz)
    assert np.allclose(pixels, keypoints[:400], atol=1e-6) and (z > 0).all()


def test_the_build_judges_wrong_candidates_by_the_support_the_server_reads():
    """The server refuses a pose whose sigma is above every held-out one as the map stores them
    (rounded to 5 decimals); the build's count of wrong candidates PnP would accept must use that
    same number, not the unrounded one: a sigma between the two is accepted by both."""
    from index_builder.sfm import HeldOut, _factors
    from services.pose.pnp import PnPResult
    from services.pose.sfm_map import sigma_support

    camera = Camera.pinhole(320, 240, 300.0)

    def held_out(row: int, sigma: float, error: float = 0.01) -> HeldOut:
        result = PnPResult(Pose((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), camera, "request", 100, 80)
        result.position_sigma, result.orientation_sigma_deg = sigma, 0.1
        return HeldOut(row, result, position_error=error, angle_deg=0.05)

    held = [held_out(0, 0.0123456789), held_out(1, 0.01)]
    between = held_out(2, 0.012348)  # above the unrounded 0.0123457, under the stored 0.01235
    beyond = held_out(3, 0.0124)
    factors = _factors(held, [between, beyond])
    stored = sigma_support(factors["held_out"])
    assert stored == 0.01235
    accepted = [image["accepted"] for image in factors["wrong_candidates"]["images"]]
    assert accepted == [0.012348 <= stored, 0.0124 <= stored] == [True, False]


def test_a_map_serves_the_pnp_sigma_its_accuracy_factor_was_calibrated_on(town):
    """The town's build records that its factor knows the focal-marginal sigma; a map built
    before (no ``sigma`` in its accuracy) gets the sigma at a fixed focal it was calibrated on,
    not a larger one its held-out support would refuse."""
    import copy

    from services.pose.pnp import SIGMA_WITH_FOCAL
    from services.pose.sfm_map import SfmLocalizer

    artifact, _ = town
    assert artifact.manifest.sfm.localization["accuracy"]["sigma"] == SIGMA_WITH_FOCAL
    assert SfmLocalizer(artifact).focal_in_sigma
    older = copy.copy(artifact)
    older.manifest = artifact.manifest.model_copy(deep=True)
    del older.manifest.sfm.localization["accuracy"]["sigma"]
    assert not SfmLocalizer(older).focal_in_sigma
