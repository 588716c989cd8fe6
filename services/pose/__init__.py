"""Pose refinement (MCLoc, thesis ch. 7): render-and-compare with a particle filter over
pre-trained dense features. Plain importable code; the service/transport layer sits on top.

Conventions (COLMAP): a pose is world-to-camera ``x_cam = R x_world + t``, ``qvec = (qw, qx,
qy, qz)``, camera centre ``c = -R^T t``; camera axes x right, y down, z forward; pixel (0.5,
0.5) is the centre of the top-left pixel.

Public API::

    Camera(model, width, height, params)          # COLMAP SIMPLE_PINHOLE / PINHOLE / SIMPLE_RADIAL /
                                                  # RADIAL / OPENCV (distortion ignored when rendering)
        .from_colmap_line(line) .pinhole(w, h, fx, fy=None, cx=None, cy=None)
        .fx .fy .cx .cy .K .resized(w, h) .scaled_to(long_side) .project(points_cam)
    Pose(qvec, tvec)
        .from_rt(R, t) .from_center(R, c) .look_at(eye, target, up) .from_colmap_line(line)
        .R .t .center .matrix .inverse() .compose(other) .transform(X) .project(camera, X)
        .moved(center_offset, rotation_delta) .offset(rng, translation, rotation_deg)
    pose_errors(estimate, truth) -> (translation, rotation_deg)

    load_scene(path, up=None, splat_radius=None) -> Scene    # .obj/.glb/.gltf/.ply mesh, or
                                                             # points3D.txt / face-less .ply
    Scene.render(camera, poses, depth=False) -> RenderBatch(color (N,H,W,3) uint8, depth (N,H,W))
    MeshScene(parts: list[MeshPart], up), PointCloudScene(points, colors, radius=None, up)

    refine(query_rgb, camera, init_pose, scene, preset="cpu", seed=0, budget_s=None, scale=1.0,
           up=None, vertical_ratio=None, extractor=None, weights_path=None) -> RefineResult
        RefineResult: pose, score, initial_score, status ("ok" | "timeout" | "failed"),
                      converged, message, steps, renders, elapsed_s, stages (per-stage history:
                      steps, renders, scores, render/feature/scoring seconds)
    PRESETS: "cpu" (EfficientNet-Lite0, <= 784 renders) and "cambridge" (the thesis' published
             schedule, ResNet-18 from a local checkpoint); Preset / Stage are frozen dataclasses.
    DenseFeatures(backbone="efficientnet_lite0" | "resnet18", weights_path=None, runtime="openvino",
                  device="cpu", streams=None)(images, levels); refine's default extractor takes
                  runtime and device from VLOC_RUNTIME / VLOC_DEVICE

    read_colmap_cameras / read_colmap_images / read_colmap_points: COLMAP text model readers.
    services.pose.town: the procedural demo town (mesh + street-level database + geo-registration).

An environment without EGL raises :class:`RendererUnavailable` naming the Debian packages.
"""

from services.common.geometry import Camera, Pose, pose_errors
from services.pose.colmap import ColmapImage, read_colmap_cameras, read_colmap_images, read_colmap_points
from services.pose.features import DenseFeatures, feature_distance
from services.pose.mcloc import PRESETS, Preset, RefineResult, Stage, StageHistory, get_preset, refine
from services.pose.render import (
    MeshPart,
    MeshScene,
    PointCloudScene,
    RenderBatch,
    RendererUnavailable,
    Scene,
    load_scene,
)

__all__ = [
    "Camera",
    "Pose",
    "pose_errors",
    "Scene",
    "MeshScene",
    "MeshPart",
    "PointCloudScene",
    "RenderBatch",
    "RendererUnavailable",
    "load_scene",
    "read_colmap_points",
    "read_colmap_cameras",
    "read_colmap_images",
    "ColmapImage",
    "DenseFeatures",
    "feature_distance",
    "PRESETS",
    "Preset",
    "Stage",
    "StageHistory",
    "RefineResult",
    "get_preset",
    "refine",
]
