"""Readers for COLMAP text models (``cameras.txt``, ``images.txt``, ``points3D.txt``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.errors import MapFormatError
from services.common.geometry import Camera, Pose


@dataclass
class ColmapImage:
    image_id: int
    name: str
    camera_id: int
    pose: Pose
    keypoints: np.ndarray  # (K, 2) pixel coordinates of the 2D observations
    point_ids: np.ndarray  # (K,) id of the 3D point each one observes, -1 for none


def _data_lines(path: Path):
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            if line.startswith("#"):
                continue
            yield number, line.rstrip("\n")


def read_colmap_cameras(path: str | Path) -> dict[int, Camera]:
    cameras = {}
    for number, line in _data_lines(Path(path)):
        if line.strip():
            try:
                cameras[int(line.split()[0])] = Camera.from_colmap_line(line)
            except Exception as exc:
                raise MapFormatError(f"{path}:{number}: {exc}") from exc
    return cameras


def read_colmap_images(path: str | Path) -> dict[int, ColmapImage]:
    """Two lines per image: the pose line, then ``X Y POINT3D_ID`` triples."""
    images = {}
    lines = list(_data_lines(Path(path)))
    index = 0
    while index < len(lines):
        number, line = lines[index]
        if not line.strip():
            index += 1
            continue
        try:
            image_id, pose, camera_id, name = Pose.from_colmap_line(line)
            values = lines[index + 1][1].split() if index + 1 < len(lines) else []
            triples = np.array(values, dtype=np.float64).reshape(-1, 3)
        except Exception as exc:
            raise MapFormatError(f"{path}:{number}: not a COLMAP image entry ({exc})") from exc
        images[image_id] = ColmapImage(image_id, name, camera_id, pose, triples[:, :2], triples[:, 2].astype(np.int64))
        index += 2
    return images


def read_colmap_points(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a COLMAP ``points3D.txt``: (ids (N,) int, xyz (N, 3) float, rgb (N, 3) uint8)."""
    ids, xyz, rgb = [], [], []
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            if not line.strip() or line.startswith("#"):
                continue
            fields = line.split()
            try:
                ids.append(int(fields[0]))
                xyz.append([float(v) for v in fields[1:4]])
                rgb.append([int(v) for v in fields[4:7]])
            except (ValueError, IndexError):
                raise MapFormatError(f"{path}:{number}: not a COLMAP points3D line") from None
    if not ids:
        raise MapFormatError(f"{path} holds no 3D points")
    return np.array(ids), np.array(xyz, dtype=np.float64), np.clip(np.array(rgb), 0, 255).astype(np.uint8)
