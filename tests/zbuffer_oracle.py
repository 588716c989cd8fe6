"""A plain PyTorch z-buffer rasterizer: slow (every pixel against every triangle) but short
enough to check by reading, so it serves as the oracle the OpenGL renderer is tested against.

It samples each pixel at its centre, interpolates depth and UVs perspective-correctly, and
looks textures up with nearest-texel sampling. Triangles with a corner behind the near plane
are skipped (the oracle is for views that see the whole object).
"""

from __future__ import annotations

import numpy as np
import torch

from services.common.geometry import Camera, Pose
from services.pose.render import MeshPart


def rasterize(
    part: MeshPart, camera: Camera, pose: Pose, near: float = 1e-6, tile: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """Render one mesh part: (colour (H, W, 3) uint8, depth (H, W) float32, 0 where empty)."""
    cam_points = torch.from_numpy(pose.transform(part.vertices))
    faces = torch.from_numpy(np.asarray(part.faces, dtype=np.int64))
    z = cam_points[:, 2]
    pixels = torch.from_numpy(camera.project(cam_points.numpy()))
    keep = (z[faces] > near).all(dim=1)
    faces = faces[keep]
    corners = pixels[faces]  # (F, 3, 2)
    inv_z = 1.0 / z[faces]  # (F, 3)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    valid = area.abs() > 1e-12
    faces, corners, inv_z, area = faces[valid], corners[valid], inv_z[valid], area[valid]
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]

    lo, hi = corners.min(dim=1).values, corners.max(dim=1).values  # triangle bounding boxes
    pixel_count = camera.width * camera.height
    best_depth = torch.full((pixel_count,), float("inf"), dtype=torch.float64)
    best_face = torch.full((pixel_count,), -1, dtype=torch.int64)
    best_weights = torch.zeros((pixel_count, 3), dtype=torch.float64)

    def edge(p, q, r):  # twice the signed area of (p, q, r), r broadcast over pixels
        return (q[None, :, 0] - p[None, :, 0]) * (r[:, None, 1] - p[None, :, 1]) - (q[None, :, 1] - p[None, :, 1]) * (
            r[:, None, 0] - p[None, :, 0]
        )

    # tiles of pixels, each tested only against the triangles whose bounding box touches it
    for top in range(0, camera.height, tile):
        for left in range(0, camera.width, tile):
            vs, us = torch.meshgrid(
                torch.arange(top, min(top + tile, camera.height), dtype=torch.float64) + 0.5,
                torch.arange(left, min(left + tile, camera.width), dtype=torch.float64) + 0.5,
                indexing="ij",
            )
            p = torch.stack([us.reshape(-1), vs.reshape(-1)], dim=1)
            near_tile = (
                ((hi[:, 0] >= p[0, 0]) & (lo[:, 0] <= p[-1, 0]) & (hi[:, 1] >= p[0, 1]) & (lo[:, 1] <= p[-1, 1]))
                .nonzero()
                .reshape(-1)
            )
            if len(near_tile) == 0:
                continue
            ta, tb, tc = a[near_tile], b[near_tile], c[near_tile]
            t_area, t_inv_z = area[near_tile], inv_z[near_tile]
            w0 = edge(tb, tc, p) / t_area  # screen-space barycentrics, (P, F)
            w1 = edge(tc, ta, p) / t_area
            w2 = 1.0 - w0 - w1
            inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
            inv_depth = w0 * t_inv_z[None, :, 0] + w1 * t_inv_z[None, :, 1] + w2 * t_inv_z[None, :, 2]
            depth = torch.where(inside, 1.0 / inv_depth, torch.full_like(inv_depth, float("inf")))
            nearest, local = depth.min(dim=1)
            rows = torch.arange(len(p))
            screen = torch.stack([w0[rows, local], w1[rows, local], w2[rows, local]], dim=1)
            perspective = screen * t_inv_z[local] / inv_depth[rows, local][:, None]
            index = ((vs.long() * camera.width) + us.long()).reshape(-1)
            best_depth[index] = nearest
            best_face[index] = torch.where(torch.isfinite(nearest), near_tile[local], -1)
            best_weights[index] = perspective

    hit = best_face >= 0
    color = torch.zeros((pixel_count, 3), dtype=torch.float64)
    corner_ids = faces[best_face[hit]]  # (hits, 3) vertex indices
    weights = best_weights[hit]
    base = torch.tensor(part.base_color[:3], dtype=torch.float64)
    if part.texture is not None and part.uv is not None:
        uv = (torch.from_numpy(np.asarray(part.uv, dtype=np.float64))[corner_ids] * weights[..., None]).sum(1)
        texture = torch.from_numpy(np.asarray(part.texture)[..., :3].astype(np.float64) / 255.0)
        th, tw = texture.shape[:2]
        # OpenGL convention: v = 0 is the bottom row of the image; wrap like GL_REPEAT
        col = (torch.floor(uv[:, 0] * tw).long()) % tw
        row = (torch.floor((1.0 - uv[:, 1]) * th).long()) % th
        color[hit] = texture[row, col] * base
    elif part.vertex_colors is not None:
        vc = torch.from_numpy(np.asarray(part.vertex_colors, dtype=np.float64)[:, :3])
        color[hit] = (vc[corner_ids] * weights[..., None]).sum(1) * base
    else:
        color[hit] = base
    depth = torch.where(hit, best_depth, torch.zeros_like(best_depth))
    color_image = (color.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).reshape(camera.height, camera.width, 3)
    return color_image.numpy(), depth.reshape(camera.height, camera.width).to(torch.float32).numpy()
