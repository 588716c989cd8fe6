"""Geo-registration of a local scene frame: the east-north-up tangent frame anchored at a
WGS84 point, and the pose block of a response in it. numpy only: the gateway geo-references
poses without loading any stage's code."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.geometry import Pose

WGS84_A = 6_378_137.0
WGS84_E2 = 6.69437999014e-3


@dataclass(frozen=True)
class GeoRegistration:
    """Local east-north-up frame anchored at (``lat``, ``lon``, ``height``): x east, y north,
    z up, metres. Conversions use the WGS84 tangent plane at the origin, exact to well under a
    centimetre over a town of a few hundred metres."""

    lat: float
    lon: float
    height: float = 0.0

    def _radii(self) -> tuple[float, float]:
        sin = math.sin(math.radians(self.lat))
        denominator = 1.0 - WGS84_E2 * sin * sin
        meridional = WGS84_A * (1.0 - WGS84_E2) / denominator**1.5
        normal = WGS84_A / math.sqrt(denominator)
        return meridional, normal * math.cos(math.radians(self.lat))

    def to_latlon(self, points) -> np.ndarray:
        """(N, 3) local points -> (N, 3) rows of (lat, lon, height)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        north_radius, east_radius = self._radii()
        return np.stack(
            [
                self.lat + np.degrees(p[:, 1] / north_radius),
                self.lon + np.degrees(p[:, 0] / east_radius),
                self.height + p[:, 2],
            ],
            axis=1,
        )

    def from_latlon(self, lat, lon, height) -> np.ndarray:
        """Inverse of :meth:`to_latlon`: (N, 3) local points."""
        north_radius, east_radius = self._radii()
        lat, lon, height = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (lat, lon, height))
        return np.stack(
            [np.radians(lon - self.lon) * east_radius, np.radians(lat - self.lat) * north_radius, height - self.height],
            axis=1,
        )

    def pose_to_geo(self, pose: Pose) -> dict:
        """Latitude, longitude, height of the camera and its compass heading (degrees clockwise
        from north of the viewing direction)."""
        lat, lon, height = self.to_latlon(pose.center[None])[0]
        forward = pose.R[2]
        heading = math.degrees(math.atan2(forward[0], forward[1])) % 360.0
        return {"lat": float(lat), "lon": float(lon), "height": float(height), "heading": heading}

    def to_dict(self) -> dict:
        return {"lat": self.lat, "lon": self.lon, "height": self.height, "axes": "x east, y north, z up (metres)"}


def geo_pose(geo_section: dict, qvec, tvec) -> dict:
    """The pose block of a response: centre and camera-to-world rotation in the scene frame,
    and lat/lon/height/heading. The scene frame is east-north-up, so the camera-to-world
    quaternion is also the rotation from the camera frame (x right, y down, z forward) to the
    local ENU tangent frame that GeoPose uses."""
    pose = Pose(tuple(qvec), tuple(tvec))
    geo = GeoRegistration(geo_section["lat"], geo_section["lon"], geo_section["height"]).pose_to_geo(pose)
    w, x, y, z = pose.inverse().qvec
    return {
        "frame": "scene (x east, y north, z up, metres)",
        "position": [float(v) for v in pose.center],
        "quaternion_wxyz": [float(w), float(x), float(y), float(z)],
        "world_to_camera": {"qvec": [float(v) for v in qvec], "tvec": [float(v) for v in tvec]},
        "lat": geo["lat"],
        "lon": geo["lon"],
        "height": geo["height"],
        "heading_deg": round(geo["heading"], 2),
    }
