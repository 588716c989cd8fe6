"""Build step for the refine stage: the scene model (mesh or point cloud) copied into the map,
with the geo-registration of its frame, so a refined pose also comes out as lat/lon/height."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from services.common.errors import DatasetError
from services.common.georegistration import GeoRegistration
from services.common.manifest import SceneSection
from services.common.mapstore import ImageTable

# files a mesh may reference beside it (materials, textures)
COMPANION_SUFFIXES = {".mtl", ".png", ".jpg", ".jpeg"}


def write_scene(
    directory: Path, scene: Path, geo: tuple[float, float, float] | None, table: ImageTable, preset: str = "cpu"
) -> dict:
    if not scene.is_file():
        raise DatasetError(f"scene model {scene} does not exist")
    posed = int(np.isfinite(table.qvec).all(axis=1).sum())
    if posed == 0:
        raise DatasetError(
            "a scene model needs database poses to start refinement from: give the CSV "
            "qw,qx,qy,qz,tx,ty,tz and camera_model,width,height,params columns"
        )
    if geo is None:
        raise DatasetError(
            "a scene model needs its geo-registration (--scene-geo LAT,LON,HEIGHT of the frame's "
            "origin; axes x east, y north, z up) so refined poses can be given as lat/lon"
        )
    target = directory / SceneSection.SCENE_DIR
    target.mkdir()
    shutil.copy2(scene, target / scene.name)
    if scene.suffix.lower() == ".obj":
        for companion in scene.parent.iterdir():
            if companion.suffix.lower() in COMPANION_SUFFIXES:
                shutil.copy2(companion, target / companion.name)
    lat, lon, height = geo
    return {
        "file": f"{SceneSection.SCENE_DIR}/{scene.name}",
        "up": [0.0, 0.0, 1.0],
        "posed_images": posed,
        "geo": {"type": "enu", **GeoRegistration(lat, lon, height).to_dict()},
        "refine": {"preset": preset, "scale": 1.0},
    }
