"""The moderngl renderer against the PyTorch z-buffer oracle, and against the projection
conventions of services.common.geometry."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.errors import MapFormatError
from services.common.geometry import Camera, Pose
from services.pose import render as render_module
from services.pose.render import MeshPart, MeshScene, PointCloudScene, RendererUnavailable, load_scene
from tests.zbuffer_oracle import rasterize


@pytest.fixture(scope="module")
def cow(shared_data):
    return load_scene(shared_data / "meshes" / "cow" / "cow.obj", up=(0, 1, 0))


def view_of(scene, direction=(0.5, 0.4, 1.0), distance_factor=0.8):
    direction = np.asarray(direction) / np.linalg.norm(direction)
    return Pose.look_at(scene.origin + direction * distance_factor * scene.extent, scene.origin, scene.up)


def test_mesh_render_matches_the_zbuffer_oracle(cow):
    camera = Camera.pinhole(80, 60, 80.0, cx=39.0, cy=31.5)  # off-centre principal point on purpose
    pose = view_of(cow)
    oracle_color, oracle_depth = rasterize(cow.parts[0], camera, pose)
    batch = cow.render(camera, pose, depth=True)
    gl_color, gl_depth = batch.color[0], batch.depth[0]
    covered_gl, covered_oracle = gl_depth > 0, oracle_depth > 0
    assert covered_oracle.sum() > 500  # the cow fills a good part of the view
    # coverage may differ only on edge pixels (different tie rules)
    assert (covered_gl ^ covered_oracle).sum() <= 0.01 * covered_oracle.sum()
    both = covered_gl & covered_oracle
    relative = np.abs(gl_depth[both] - oracle_depth[both]) / oracle_depth[both]
    assert np.median(relative) < 1e-5 and np.percentile(relative, 99) < 1e-3
    # colours: GL filters the texture (mipmaps), the oracle takes the nearest texel
    difference = np.abs(gl_color.astype(int) - oracle_color.astype(int)).max(-1)
    assert np.median(difference[both]) <= 8


def test_vertex_coloured_triangle_agrees_with_the_oracle():
    part = MeshPart(
        np.array([[-1.0, -1.0, 5.0], [1.5, -1.0, 5.0], [-1.0, 1.5, 6.0]]),
        np.array([[0, 1, 2]]),
        vertex_colors=np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
    )
    scene = MeshScene([part])
    camera = Camera.pinhole(64, 48, 40.0)
    pose = Pose((1, 0, 0, 0), (0, 0, 0))
    gl = scene.render(camera, pose, depth=True)
    color, depth = rasterize(part, camera, pose)
    both = (gl.depth[0] > 0) & (depth > 0)
    assert both.sum() > 150
    assert np.abs(gl.depth[0][both] - depth[both]).max() < 1e-4
    assert np.abs(gl.color[0][both].astype(int) - color[both].astype(int)).max() <= 3


def test_batched_tiles_equal_single_renders(cow):
    camera = Camera.pinhole(96, 72, 90.0)
    rng = np.random.default_rng(0)
    poses = [view_of(cow).offset(rng, 0.1 * cow.extent, 5.0) for _ in range(7)]
    batch = cow.render(camera, poses, depth=True)
    for index, pose in enumerate(poses):
        single = cow.render(camera, pose, depth=True)
        differing = (np.abs(single.color[0].astype(int) - batch.color[index].astype(int)).max(-1) > 0).mean()
        # tiles are rasterised at other window offsets: a few z-fighting/edge pixels may flip
        assert differing < 0.005
        assert np.allclose(single.depth[0], batch.depth[index], atol=1e-3 * cow.extent)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31))
def test_rendered_points_land_where_the_projection_says(seed):
    rng = np.random.default_rng(seed)
    camera = Camera("PINHOLE", 120, 90, (100.0, 110.0, 58.0, 47.0))
    pose = Pose.look_at(rng.normal(size=3) * 3 + [0, 0, 10], rng.normal(size=3) * 0.5, up=(0, 0, 1))
    point = rng.normal(size=(1, 3)) * 0.8
    pixel, depth = pose.project(camera, point)
    if depth[0] <= 0.5 or not (2 <= pixel[0, 0] < camera.width - 2 and 2 <= pixel[0, 1] < camera.height - 2):
        return  # behind the camera or outside the image: nothing to compare
    # a splat of ~1 pixel, coloured white, beside a far bright anchor point (keeps bounds sane)
    scene = PointCloudScene(
        np.vstack([point, [[50.0, 50.0, 50.0]]]),
        np.array([[255, 255, 255], [9, 9, 9]], np.uint8),
        radius=0.5 * depth[0] / camera.fx,
    )
    batch = scene.render(camera, pose, depth=True)
    drawn = np.argwhere(batch.color[0, :, :, 0] == 255)
    assert len(drawn) >= 1
    v, u = drawn.mean(0) + 0.5  # pixel centre of the drawn splat
    assert abs(u - pixel[0, 0]) <= 1.0 and abs(v - pixel[0, 1]) <= 1.0
    assert batch.depth[0][tuple(drawn[0])] == pytest.approx(depth[0], rel=1e-5)


@pytest.mark.parametrize(
    "relpath, up",
    [("Duck.glb", None), ("BoxTextured.glb", None), ("fuze/fuze.obj", (0, 0, 1)), ("CesiumMilkTruck.glb", None)],
)
def test_meshes_load_with_their_textures(shared_data, relpath, up):
    scene = load_scene(shared_data / "meshes" / relpath, up=up)
    batch = scene.render(Camera.pinhole(96, 72, 90.0), view_of(scene), depth=True)
    covered = batch.depth[0] > 0
    assert covered.mean() > 0.05
    # textured surfaces are not one flat colour
    assert batch.color[0][covered].std(0).max() > 5.0


def test_gltf_defaults_to_y_up(shared_data):
    assert load_scene(shared_data / "meshes" / "Duck.glb").up == (0.0, 1.0, 0.0)


def test_bad_scene_files_raise_map_format_errors(tmp_path):
    with pytest.raises(MapFormatError, match="does not exist"):
        load_scene(tmp_path / "missing.obj")
    (tmp_path / "model.stl").write_text("solid x")
    with pytest.raises(MapFormatError, match="unsupported"):
        load_scene(tmp_path / "model.stl")
    (tmp_path / "points3D.txt").write_text("# empty\n")
    with pytest.raises(MapFormatError, match="no 3D points"):
        load_scene(tmp_path / "points3D.txt")


def test_missing_egl_names_the_debian_packages(monkeypatch):
    import moderngl

    def no_egl(*args, **kwargs):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(render_module, "_context", None)
    monkeypatch.setattr(moderngl, "create_context", no_egl)
    with pytest.raises(RendererUnavailable, match="libegl1 libgl1-mesa-dri libegl-mesa0"):
        render_module.gl_context()


def test_a_gpu_asked_for_refuses_the_software_renderer(monkeypatch):
    """VLOC_DEVICE=cuda must not render on llvmpipe without saying so; this machine has only
    llvmpipe, so asking for the GPU names it and the way out."""
    if not render_module.is_software_renderer(render_module.gl_renderer()):
        pytest.skip("this machine's EGL device is a GPU")
    monkeypatch.setattr(render_module, "_context", None)
    monkeypatch.setenv("VLOC_DEVICE", "cuda")
    with pytest.raises(RendererUnavailable, match="llvmpipe.*GLCONTEXT_DEVICE_INDEX"):
        render_module.gl_context()
    monkeypatch.setenv("VLOC_DEVICE", "cpu")  # the CPU asked for: llvmpipe is what it means
    assert "llvmpipe" in render_module.gl_context().info["GL_RENDERER"]


def test_software_renderers_are_told_from_gpus():
    assert render_module.is_software_renderer("llvmpipe (LLVM 15.0.6, 256 bits)")
    assert render_module.is_software_renderer("Software Rasterizer")
    assert not render_module.is_software_renderer("NVIDIA H100 80GB HBM3/PCIe/SSE2")
