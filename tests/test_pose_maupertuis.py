"""Real drone photos with a COLMAP model (kapture maupertuis): our camera/pose conventions and
the splat renderer put the 3D points where COLMAP observed them."""

from __future__ import annotations

import numpy as np
import pytest

from services.pose.colmap import read_colmap_cameras, read_colmap_images, read_colmap_points
from services.pose.render import PointCloudScene, load_scene


@pytest.fixture(scope="module")
def model(shared_data):
    folder = shared_data / "maupertuis" / "reconstruction"
    ids, xyz, rgb = read_colmap_points(folder / "points3D.txt")
    return read_colmap_cameras(folder / "cameras.txt"), read_colmap_images(folder / "images.txt"), ids, xyz, rgb


def test_projecting_the_points_reproduces_the_colmap_observations(model):
    cameras, images, ids, xyz, _ = model
    row_of = {int(point_id): row for row, point_id in enumerate(ids)}
    for image in images.values():
        observed = image.point_ids >= 0
        points = xyz[[row_of[int(i)] for i in image.point_ids[observed]]]
        pixels, depth = image.pose.project(cameras[image.camera_id], points)
        errors = np.linalg.norm(pixels - image.keypoints[observed], axis=1)
        assert (depth > 0).all()
        assert np.median(errors) < 1.5 and np.percentile(errors, 95) < 4.0, (image.name, np.median(errors))


def test_rendered_splats_land_on_the_observed_keypoints(model):
    cameras, images, ids, xyz, _ = model
    # colour each point by its index (24-bit id) so the rendering says which point is where
    index_colors = np.stack([(np.arange(len(ids)) >> shift) & 255 for shift in (16, 8, 0)], axis=1).astype(np.uint8)
    index_colors[:, 0] += 1  # no point is black, the background
    scene = PointCloudScene(xyz, index_colors, radius=0.02)
    row_of = {int(point_id): row for row, point_id in enumerate(ids)}
    for image in images.values():
        camera = cameras[image.camera_id].scaled_to(960)
        scale = camera.width / cameras[image.camera_id].width
        rendered = scene.render(camera, image.pose).color[0].astype(np.int64)
        decoded = ((rendered[..., 0] - 1) << 16) | (rendered[..., 1] << 8) | rendered[..., 2]
        hits, total = 0, 0
        for keypoint, point_id in zip(image.keypoints, image.point_ids):
            if point_id < 0:
                continue
            u, v = (keypoint * scale).astype(int)
            window = decoded[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2]
            hits += int((window == row_of[int(point_id)]).any())
            total += 1
        # a point can hide behind a nearer splat: most, not all, observations are visible
        assert hits / total > 0.8, (image.name, hits, total)


def test_points3d_loads_as_a_splat_scene_with_a_density_based_radius(shared_data):
    scene = load_scene(shared_data / "maupertuis" / "reconstruction" / "points3D.txt")
    assert scene.kind == "points" and len(scene.points) == 1039
    assert 0 < scene.radius < 0.05 * scene.extent
