"""Geo-registration of a local scene frame: the east-north-up tangent frame anchored at a
WGS84 point, and the pose block of a response in it. numpy only: the gateway geo-references
poses without loading any stage's code."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from services.common.geometry import Pose, matrix_to_quat

WGS84_A = 6_378_137.0
WGS84_E2 = 6.69437999014e-3


# the fixed point lat = atan2(z + e^2 N sin lat, p) shrinks the latitude's error by about e^2
# (0.0067) per pass: five passes are exact to a nanoradian anywhere on the ellipsoid
GEODETIC_PASSES = 5
# how a map's ENU frame converts to WGS84, as its geo section records it: the ellipsoid's
# tangent plane through ECEF; maps built before vloc recorded it (2026-12-23) used a flat-earth
# approximation, and keep it, so that their stored coordinates and fits stay what they were
ECEF_TANGENT = "ecef-tangent"
LEGACY_FLAT = "flat"
CONVERSIONS = (ECEF_TANGENT, LEGACY_FLAT)

log = logging.getLogger("vloc.geo")


def geodetic_to_ecef(lat, lon, height) -> np.ndarray:
    """(N, 3) Earth-centred, Earth-fixed coordinates (metres) of WGS84 points (degrees, metres
    above the ellipsoid)."""
    lat, lon = np.radians(np.asarray(lat, np.float64)), np.radians(np.asarray(lon, np.float64))
    height = np.asarray(height, np.float64)
    normal = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack(
        [
            (normal + height) * np.cos(lat) * np.cos(lon),
            (normal + height) * np.cos(lat) * np.sin(lon),
            (normal * (1.0 - WGS84_E2) + height) * np.sin(lat),
        ],
        axis=-1,
    )


def ecef_to_geodetic(xyz) -> np.ndarray:
    """Inverse of :func:`geodetic_to_ecef`: (N, 3) rows of (lat, lon, height); the longitude
    in [-180, 180], the height from the form that stays exact at the poles."""
    x, y, z = np.moveaxis(np.atleast_2d(np.asarray(xyz, np.float64)), -1, 0)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(GEODETIC_PASSES):
        normal = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        lat = np.arctan2(z + WGS84_E2 * normal * np.sin(lat), p)
    height = p * np.cos(lat) + z * np.sin(lat) - WGS84_A * np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([np.degrees(lat), np.degrees(np.arctan2(y, x)), height], axis=1)


@dataclass(frozen=True)
class GeoRegistration:
    """Local east-north-up frame anchored at (``lat``, ``lon``, ``height``): x east, y north,
    z up, metres: the tangent plane of the WGS84 ellipsoid at the anchor, through ECEF, so
    positions are exact at any distance (the Earth curves away below it: a point on the
    ellipsoid 1 km off is 8 cm below the plane), across the antimeridian and near the poles.
    The flat-earth approximation vloc used before (``conversion`` :data:`LEGACY_FLAT`, what a
    map built then reads as) was 1.7 cm off at 300 m and 1.1 m at 3 km (at 45 deg N)."""

    lat: float
    lon: float
    height: float = 0.0
    conversion: str = ECEF_TANGENT

    @classmethod
    def from_dict(cls, geo: dict) -> GeoRegistration:
        """A map's geo section (:meth:`to_dict`); one without ``conversion`` was written before it
        was recorded, with the flat conversion, and is read with it."""
        conversion = geo.get("conversion", LEGACY_FLAT)
        if conversion not in CONVERSIONS:
            raise ValueError(f"unknown geo conversion {conversion!r}; this vloc reads {', '.join(CONVERSIONS)}")
        return cls(float(geo["lat"]), float(geo["lon"]), float(geo["height"]), conversion)

    def warn_if_legacy(self, map_name: str) -> None:
        """Once per map loaded: what the flat conversion of an older build costs, and the cure."""
        if self.conversion == LEGACY_FLAT:
            log.warning(
                "map %s was geo-registered by a vloc before 2026-12-23 and is read with its flat-earth conversion "
                "(positions 1.7 cm off at 300 m from its anchor, 1.1 m at 3 km): rebuild it for the exact one",
                map_name,
            )

    def _axes(self) -> np.ndarray:
        """Rows: the east, north and up unit vectors at the anchor, in ECEF."""
        lat, lon = math.radians(self.lat), math.radians(self.lon)
        return np.array(
            [
                [-math.sin(lon), math.cos(lon), 0.0],
                [-math.sin(lat) * math.cos(lon), -math.sin(lat) * math.sin(lon), math.cos(lat)],
                [math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)],
            ]
        )

    def _flat_radii(self) -> tuple[float, float]:
        """The legacy conversion's metres per radian north and east at the anchor."""
        sin = math.sin(math.radians(self.lat))
        denominator = 1.0 - WGS84_E2 * sin * sin
        meridional = WGS84_A * (1.0 - WGS84_E2) / denominator**1.5
        normal = WGS84_A / math.sqrt(denominator)
        return meridional, normal * math.cos(math.radians(self.lat))

    def to_latlon(self, points) -> np.ndarray:
        """(N, 3) local points -> (N, 3) rows of (lat, lon, height)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        if self.conversion == LEGACY_FLAT:
            north_radius, east_radius = self._flat_radii()
            return np.stack(
                [
                    self.lat + np.degrees(p[:, 1] / north_radius),
                    self.lon + np.degrees(p[:, 0] / east_radius),
                    self.height + p[:, 2],
                ],
                axis=1,
            )
        origin = geodetic_to_ecef(self.lat, self.lon, self.height)
        return ecef_to_geodetic(origin + p @ self._axes())

    def from_latlon(self, lat, lon, height) -> np.ndarray:
        """Inverse of :meth:`to_latlon`: (N, 3) local points."""
        lat, lon, height = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (lat, lon, height))
        if self.conversion == LEGACY_FLAT:
            north_radius, east_radius = self._flat_radii()
            return np.stack(
                [
                    np.radians(lon - self.lon) * east_radius,
                    np.radians(lat - self.lat) * north_radius,
                    height - self.height,
                ],
                axis=1,
            )
        origin = geodetic_to_ecef(self.lat, self.lon, self.height)
        return (geodetic_to_ecef(lat, lon, height) - origin) @ self._axes().T

    def to_local_enu(self, lat: float, lon: float) -> np.ndarray:
        """The rotation from this frame's axes to east-north-up at (``lat``, ``lon``): north
        turns with the meridians away from the anchor (0.009 deg per km at 45 deg N; GeoPose's
        and a compass's frame is the one at the camera). The flat conversion's frame is a grid
        whose north is north everywhere: identity."""
        if self.conversion == LEGACY_FLAT:
            return np.eye(3)
        return replace(self, lat=lat, lon=lon)._axes() @ self._axes().T

    def pose_to_geo(self, pose: Pose) -> dict:
        """Latitude, longitude, height of the camera and its compass heading (degrees clockwise
        from the north at the camera of the viewing direction)."""
        lat, lon, height = self.to_latlon(pose.center[None])[0]
        forward = self.to_local_enu(lat, lon) @ pose.R[2]
        heading = math.degrees(math.atan2(forward[0], forward[1])) % 360.0
        return {"lat": float(lat), "lon": float(lon), "height": float(height), "heading": heading}

    def to_dict(self) -> dict:
        return {
            "lat": self.lat,
            "lon": self.lon,
            "height": self.height,
            "axes": "x east, y north, z up (metres)",
            "conversion": self.conversion,
        }


def geo_pose(geo_section: dict, qvec, tvec) -> dict:
    """The pose block of a response: centre and camera-to-world rotation in the scene frame,
    and lat/lon/height/heading. The scene frame is east-north-up, so the camera-to-world
    quaternion is the rotation from the camera frame (x right, y down, z forward) to ENU at
    the map's anchor; ``enu_quaternion_wxyz`` is the one to ENU at the camera, which GeoPose
    uses (they differ by the angle between the two verticals: 0.009 deg per km)."""
    pose = Pose(tuple(qvec), tuple(tvec))
    registration = GeoRegistration.from_dict(geo_section)
    geo = registration.pose_to_geo(pose)
    camera_to_enu = registration.to_local_enu(geo["lat"], geo["lon"]) @ pose.R.T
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
        "enu_quaternion_wxyz": [float(v) for v in matrix_to_quat(camera_to_enu)],
    }


# --------------------------------------------------------------------------- similarity fits
# A structure-from-motion model lives in its own frame (arbitrary origin, rotation and scale).
# Its camera centres against the images' GPS positions fix a similarity to the map's ENU frame,
# if those positions spread in more than one direction and agree with the model.

MIN_GEO_IMAGES = 3
DISTINCT_POSITION_M = 1.0  # GPS positions closer than this count as one place
# smallest/largest spread of the positions: below it they lie on a line (or a point) and the
# rotation about that line is free
MIN_PLANARITY = 0.05


@dataclass(frozen=True)
class Similarity:
    """``x_target = scale * rotation @ x_source + translation``."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        return self.scale * p @ self.rotation.T + self.translation

    def transform_pose(self, pose: Pose) -> Pose:
        """A world-to-camera pose of the source frame, in the target frame (the camera frame is
        rescaled with the world, so it projects the same pixels)."""
        rotation = pose.R @ self.rotation.T
        return Pose.from_rt(rotation, self.scale * pose.t - rotation @ self.translation)

    def inverse(self) -> Similarity:
        rotation = self.rotation.T
        return Similarity(1.0 / self.scale, rotation, -rotation @ self.translation / self.scale)

    def to_dict(self) -> dict:
        return {
            "scale": float(self.scale),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }

    @classmethod
    def from_dict(cls, values: dict) -> Similarity:
        return cls(
            float(values["scale"]), np.asarray(values["rotation"], float), np.asarray(values["translation"], float)
        )


def umeyama(source, target) -> Similarity:
    """Least-squares similarity mapping ``source`` (N, 3) onto ``target`` (N, 3), N >= 3
    (Umeyama 1991)."""
    src, dst = np.asarray(source, np.float64), np.asarray(target, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, singular, vt = np.linalg.svd(b.T @ a / len(src))
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = (a**2).sum() / len(src)
    scale = float(np.trace(np.diag(singular) @ sign) / variance) if variance > 0 else 0.0
    return Similarity(scale, rotation, mu_d - scale * rotation @ mu_s)


@dataclass
class SimilarityFit:
    """A robust fit, or why there is none (``similarity`` is None and ``reason`` says why)."""

    similarity: Similarity | None
    reason: str = ""
    inliers: np.ndarray | None = None  # (N,) bool
    residuals_m: np.ndarray | None = None  # (N,) distance of each mapped source to its target

    def report(self) -> dict:
        if self.similarity is None:
            return {"registered": False, "reason": self.reason}
        residuals = self.residuals_m[self.inliers]
        return {
            "registered": True,
            "similarity": self.similarity.to_dict(),
            "inliers": int(self.inliers.sum()),
            "positions": len(self.inliers),
            "residual_median_m": float(np.median(residuals)),
            "residual_max_m": float(residuals.max()),
            "residuals_m": [round(float(r), 3) for r in self.residuals_m],
        }


def fit_similarity_ransac(source, target, threshold_m: float, iterations: int = 500, seed: int = 0) -> SimilarityFit:
    """Similarity from ``source`` (model-frame camera centres) to ``target`` (their GPS positions
    in metres) by RANSAC over 3-point samples, refit on the largest consensus. No fit when the
    targets cannot fix one: fewer than :data:`MIN_GEO_IMAGES` distinct positions, or positions
    on a line; nor when fewer than three positions agree within ``threshold_m``."""
    src, dst = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if len(src) != len(dst):
        raise ValueError(f"{len(src)} source points but {len(dst)} targets")
    distinct = _distinct_count(dst)
    if distinct < MIN_GEO_IMAGES:
        return SimilarityFit(
            None,
            f"the images' GPS gives {distinct} distinct position(s) (positions closer than "
            f"{DISTINCT_POSITION_M:g} m count as one); at least {MIN_GEO_IMAGES} are needed",
        )
    spread = np.linalg.svd(dst - dst.mean(0), compute_uv=False)
    if spread[1] < MIN_PLANARITY * spread[0]:
        return SimilarityFit(None, "the images' GPS positions lie on a line: the rotation about it is not fixed")
    rng = np.random.default_rng(seed)
    best_inliers = np.zeros(len(src), dtype=bool)
    for _ in range(iterations):
        sample = rng.choice(len(src), 3, replace=False)
        if np.linalg.matrix_rank(dst[sample] - dst[sample].mean(0), tol=DISTINCT_POSITION_M) < 2:
            continue
        candidate = umeyama(src[sample], dst[sample])
        if candidate.scale <= 0:
            continue
        inliers = np.linalg.norm(candidate.apply(src) - dst, axis=1) < threshold_m
        if inliers.sum() > best_inliers.sum():
            best_inliers = inliers
    if best_inliers.sum() < MIN_GEO_IMAGES:
        return SimilarityFit(
            None, f"no similarity puts {MIN_GEO_IMAGES} camera centres within {threshold_m:g} m of their GPS"
        )
    for _ in range(3):  # refit on the consensus, which may grow
        similarity = umeyama(src[best_inliers], dst[best_inliers])
        residuals = np.linalg.norm(similarity.apply(src) - dst, axis=1)
        inliers = residuals < threshold_m
        if inliers.sum() < MIN_GEO_IMAGES or (inliers == best_inliers).all():
            break
        best_inliers = inliers
    return SimilarityFit(similarity, inliers=best_inliers, residuals_m=residuals)


def _distinct_count(points: np.ndarray) -> int:
    kept: list[np.ndarray] = []
    for p in points:
        if all(np.linalg.norm(p - q) >= DISTINCT_POSITION_M for q in kept):
            kept.append(p)
    return len(kept)


def model_frame_pose(qvec, tvec) -> dict:
    """The pose block of a response in an SfM model's own frame (not geo-registered: arbitrary
    origin, orientation and scale), so no lat/lon."""
    pose = Pose(tuple(qvec), tuple(tvec))
    w, x, y, z = pose.inverse().qvec
    return {
        "frame": "model (the SfM model's own frame: not geo-registered, arbitrary scale)",
        "position": [float(v) for v in pose.center],
        "quaternion_wxyz": [float(w), float(x), float(y), float(z)],
        "world_to_camera": {"qvec": [float(v) for v in qvec], "tvec": [float(v) for v in tvec]},
        "lat": None,
        "lon": None,
        "height": None,
        "heading_deg": None,
        "enu_quaternion_wxyz": None,
    }
