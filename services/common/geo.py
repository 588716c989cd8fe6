"""Geography: WGS84 <-> UTM with the maintained ``utm`` package, and distances that stay right
when a map spans several UTM zones.

Within one zone the place-recognition literature measures distance on UTM east/north, and so do
we (it is what "within 25 m" means in every published recall). Across zones UTM coordinates are
not comparable, so we fall back to the great-circle distance, which agrees with the UTM distance
to well under a metre at the scales that matter (tens of metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import utm as _utm

EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius (IUGG)


@dataclass(frozen=True)
class UTMCoord:
    east: float
    north: float
    zone: int
    letter: str

    def to_dict(self) -> dict:
        return {"east": self.east, "north": self.north, "zone": self.zone, "letter": self.letter}


def latlon_to_utm(lat: float, lon: float, zone: int | None = None) -> UTMCoord:
    """UTM coordinates of a point; ``zone`` forces a zone (to keep a map in one frame)."""
    if not (-80.0 <= lat <= 84.0):
        raise ValueError(f"latitude {lat} is outside the UTM range [-80, 84]")
    if not (-180.0 <= lon <= 180.0):
        raise ValueError(f"longitude {lon} is outside [-180, 180]")
    east, north, zone_num, letter = _utm.from_latlon(lat, lon, force_zone_number=zone)
    return UTMCoord(float(east), float(north), int(zone_num), str(letter))


def utm_to_latlon(east: float, north: float, zone: int, letter: str) -> tuple[float, float]:
    lat, lon = _utm.to_latlon(east, north, zone, letter, strict=False)
    return float(lat), float(lon)


def format_metres(value: float) -> str:
    """A distance for people to read, at the precision it has: a refined pose's centimetres
    printed as "0.0 m" says nothing (1.5 cm, 3.25 m, 42.4 m)."""
    if not np.isfinite(value):
        return "unbounded"
    if abs(value) < 0.995:
        return f"{100 * value:.1f} cm"
    return f"{value:.2f} m" if abs(value) < 10 else f"{value:.1f} m"


def haversine_m(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Great-circle distance in metres; broadcasts over numpy arrays."""
    lat1, lon1, lat2, lon2 = (np.radians(np.asarray(v, dtype=np.float64)) for v in (lat1, lon1, lat2, lon2))
    a = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def distances_m(
    lat: float,
    lon: float,
    east: float,
    north: float,
    zone: int,
    db_lat: np.ndarray,
    db_lon: np.ndarray,
    db_east: np.ndarray,
    db_north: np.ndarray,
    db_zone: np.ndarray,
) -> np.ndarray:
    """Distance from one point to many: UTM Euclidean where the frame is shared, great circle
    elsewhere. A frame is a zone and a hemisphere: south of the equator the northing carries a
    false origin of 10,000 km, so one zone number either side of it is two frames (two photos
    22 m apart across the equator were 10,000 km apart)."""
    same = (np.asarray(db_zone) == zone) & ((np.asarray(db_lat) < 0) == (lat < 0))
    out = haversine_m(lat, lon, db_lat, db_lon)
    out[same] = np.hypot(np.asarray(db_east)[same] - east, np.asarray(db_north)[same] - north)
    return out
