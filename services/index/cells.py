"""Geographic cells and groups for Divide&Classify (thesis ch. 6.3.1).

A cell is a square of side ``M`` metres on the UTM east/north grid of one zone:
``cell = (floor(east / M), floor(north / M))``, centre = corner + M/2. Cells are dealt into
``N x N`` groups by ``(cx mod N, cy mod N)``, which is the thesis's
``((east mod M*N) div M, (north mod M*N) div M)``; two distinct cells of one group are at least
``N`` cells apart on either axis, so with ``N >= 2`` they never share an edge or a corner.

A map may span several UTM zones (and both hemispheres). East/north of different zones live in
different frames, so a cell key is ``(zone, hemisphere, cx, cy)``: the hemisphere, not the
latitude band letter, because every band of a hemisphere shares one frame (a cell straddling the
48 degree N band edge is one cell). The grids of two zones are not aligned, so "never touch"
holds within a zone; at a zone edge two grids meet. A builder that wants one frame for a map
straddling an edge forces the zone when converting (``latlon_to_utm(..., zone=...)``).

Cell ids are dense, ``0..C-1``, given by sorting the keys: the same images give the same ids
whatever order they are read in. Every cell that holds an image gets an id (retrieval needs all
of them); ``min_images`` only decides which cells a classifier is trained on
(:func:`select_training_cells`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import utm as _utm

from services.common.errors import InvalidOption
from services.common.geo import haversine_m
from services.common.manifest import DEFAULT_RADIUS_M

DEFAULT_CELL_SIZE_M = 20.0
DEFAULT_GROUP_SIDE = 2  # N: N*N groups
DEFAULT_MIN_IMAGES = 10

# the arrays a cell table is saved as, in this order (the npz layout of a D&C model)
_TABLE_ARRAYS = ("zone", "northern", "cx", "cy", "image_count")


def is_northern(letter) -> np.ndarray:
    """UTM latitude bands N..X are north of the equator, C..M south."""
    return np.char.upper(np.asarray(letter, dtype="U1")) >= "N"


def _check_grid(cell_size_m: float, group_side: int) -> None:
    if not (np.isfinite(cell_size_m) and cell_size_m > 0):
        raise InvalidOption(f"cell size must be a positive number of metres, got {cell_size_m}")
    if int(group_side) != group_side or group_side < 1:
        raise InvalidOption(f"group side N must be a positive integer, got {group_side}")


def cell_xy(east, north, cell_size_m: float = DEFAULT_CELL_SIZE_M) -> tuple[np.ndarray, np.ndarray]:
    """Integer cell coordinates ``(floor(e/M), floor(n/M))``."""
    cx = np.floor(np.asarray(east, dtype=np.float64) / cell_size_m).astype(np.int64)
    cy = np.floor(np.asarray(north, dtype=np.float64) / cell_size_m).astype(np.int64)
    return cx, cy


def group_of(cx, cy, group_side: int = DEFAULT_GROUP_SIDE) -> np.ndarray:
    """Group index ``(cx mod N) * N + (cy mod N)`` in ``0..N*N-1`` (numpy's mod is non-negative)."""
    cx, cy = np.asarray(cx, dtype=np.int64), np.asarray(cy, dtype=np.int64)
    return ((cx % group_side) * group_side + (cy % group_side)).astype(np.int64)


@dataclass
class CellTable:
    """Every cell of a map that holds at least one image, in id order (sorted by key).

    Centres are derived from the keys, so only the keys and counts are stored."""

    cell_size_m: float
    group_side: int
    zone: np.ndarray  # (C,) int32
    northern: np.ndarray  # (C,) bool
    cx: np.ndarray  # (C,) int64
    cy: np.ndarray  # (C,) int64
    image_count: np.ndarray  # (C,) int64, all images of the cell (trained on or not)

    def __post_init__(self) -> None:
        _check_grid(self.cell_size_m, self.group_side)
        self.zone = np.asarray(self.zone, dtype=np.int32)
        self.northern = np.asarray(self.northern, dtype=bool)
        self.cx = np.asarray(self.cx, dtype=np.int64)
        self.cy = np.asarray(self.cy, dtype=np.int64)
        self.image_count = np.asarray(self.image_count, dtype=np.int64)
        keys = np.lexsort((self.cy, self.cx, self.northern, self.zone))
        if not np.array_equal(keys, np.arange(len(keys))):
            raise ValueError("cells must be sorted by (zone, hemisphere, cx, cy): ids depend on it")
        # derived once: distances index them per query, and a property would recompute every cell
        self.centre_east = (self.cx + 0.5) * self.cell_size_m
        self.centre_north = (self.cy + 0.5) * self.cell_size_m
        self._latlon: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.cx)

    @property
    def n_groups(self) -> int:
        return self.group_side * self.group_side

    @property
    def group(self) -> np.ndarray:
        return group_of(self.cx, self.cy, self.group_side)

    @property
    def centre_latlon(self) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 lat/lon of each centre, converted once per (zone, hemisphere) and cached."""
        if self._latlon is None:
            lat = np.empty(len(self), dtype=np.float64)
            lon = np.empty(len(self), dtype=np.float64)
            frames = np.stack([self.zone, self.northern.astype(np.int32)], axis=1)
            for zone, northern in np.unique(frames, axis=0):
                rows = (self.zone == zone) & (self.northern == bool(northern))
                lat[rows], lon[rows] = _utm.to_latlon(
                    self.centre_east[rows],
                    self.centre_north[rows],
                    int(zone),
                    northern=bool(northern),
                    strict=False,
                )
            self._latlon = (lat, lon)
        return self._latlon

    @property
    def centre_letter(self) -> np.ndarray:
        """Latitude band letter of each centre (informative: keys use the hemisphere)."""
        lat, _ = self.centre_latlon
        return np.array([_utm.latitude_to_zone_letter(float(v)) or "" for v in lat], dtype="U1")

    def ids_of(self, zone, northern, cx, cy) -> np.ndarray:
        """Cell id of each key, -1 where the map has no such cell."""
        zone = np.asarray(zone, dtype=np.int32)
        northern = np.asarray(northern, dtype=bool)
        cx, cy = np.asarray(cx, dtype=np.int64), np.asarray(cy, dtype=np.int64)
        table = self._packed(self.zone, self.northern, self.cx, self.cy)
        query = self._packed(zone, northern, cx, cy)
        pos = np.searchsorted(table, query)
        pos_clipped = np.minimum(pos, max(len(table) - 1, 0))
        found = (pos < len(table)) & (table[pos_clipped] == query) if len(table) else np.zeros(len(query), bool)
        return np.where(found, pos_clipped, -1).astype(np.int64)

    @staticmethod
    def _packed(zone, northern, cx, cy) -> np.ndarray:
        """Keys as one structured array that sorts like the tuple (zone, hemisphere, cx, cy)."""
        packed = np.empty(len(cx), dtype=[("zone", "<i4"), ("northern", "?"), ("cx", "<i8"), ("cy", "<i8")])
        packed["zone"], packed["northern"], packed["cx"], packed["cy"] = zone, northern, cx, cy
        return packed

    def describe(self, cell_id: int) -> dict:
        """One cell as a plain dict (what a response or a manifest shows)."""
        lat, lon = self.centre_latlon
        return {
            "id": int(cell_id),
            "key": [
                int(self.zone[cell_id]),
                "N" if self.northern[cell_id] else "S",
                int(self.cx[cell_id]),
                int(self.cy[cell_id]),
            ],
            "centre": {
                "east": float(self.centre_east[cell_id]),
                "north": float(self.centre_north[cell_id]),
                "zone": int(self.zone[cell_id]),
                "letter": str(self.centre_letter[cell_id]),
            },
            "lat": float(lat[cell_id]),
            "lon": float(lon[cell_id]),
            "group": int(self.group[cell_id]),
            "image_count": int(self.image_count[cell_id]),
        }

    def to_arrays(self, prefix: str = "cells_") -> dict[str, np.ndarray]:
        out = {prefix + name: getattr(self, name) for name in _TABLE_ARRAYS}
        out[prefix + "grid"] = np.array([self.cell_size_m, self.group_side], dtype=np.float64)
        return out

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "cells_") -> CellTable:
        cell_size_m, group_side = arrays[prefix + "grid"]
        return cls(float(cell_size_m), int(group_side), *(arrays[prefix + name] for name in _TABLE_ARRAYS))


@dataclass
class CellAssignment:
    """The cells of a set of images: ``table`` lists the cells, ``image_cell[i]`` is image i's."""

    table: CellTable
    image_cell: np.ndarray  # (n_images,) int64 cell ids


def assign_cells(
    east, north, zone, letter, cell_size_m: float = DEFAULT_CELL_SIZE_M, group_side: int = DEFAULT_GROUP_SIDE
) -> CellAssignment:
    """Put database images into cells; ids come from the sorted keys, not from input order."""
    _check_grid(cell_size_m, group_side)
    east = np.asarray(east, dtype=np.float64)
    north = np.asarray(north, dtype=np.float64)
    if not (np.isfinite(east).all() and np.isfinite(north).all()):
        raise InvalidOption("every database image needs finite UTM east/north to be put in a cell")
    cx, cy = cell_xy(east, north, cell_size_m)
    packed = CellTable._packed(np.asarray(zone, dtype=np.int32), is_northern(letter), cx, cy)
    keys, image_cell, counts = np.unique(packed, return_inverse=True, return_counts=True)
    table = CellTable(cell_size_m, group_side, keys["zone"], keys["northern"], keys["cx"], keys["cy"], counts)
    return CellAssignment(table, image_cell.reshape(-1).astype(np.int64))


@dataclass
class TrainingSelection:
    """Which cells a classifier learns. Images of dropped cells stay in the map and are found by
    retrieval; the classifier simply has no class for their cell."""

    min_images: int
    trained: np.ndarray  # (C,) bool, per cell id
    image_trained: np.ndarray  # (n_images,) bool
    dropped_cells: int
    dropped_images: int

    def report(self) -> dict:
        return {
            "min_images": self.min_images,
            "trained_cells": int(self.trained.sum()),
            "dropped_cells": self.dropped_cells,
            "dropped_images": self.dropped_images,
        }


def select_training_cells(assignment: CellAssignment, min_images: int = DEFAULT_MIN_IMAGES) -> TrainingSelection:
    """Cells with at least ``min_images`` images are trained on (thesis: 10)."""
    if min_images < 1:
        raise InvalidOption(f"min_images must be at least 1, got {min_images}")
    trained = assignment.table.image_count >= min_images
    image_trained = trained[assignment.image_cell]
    return TrainingSelection(
        min_images=int(min_images),
        trained=trained,
        image_trained=image_trained,
        dropped_cells=int((~trained).sum()),
        dropped_images=int((~image_trained).sum()),
    )


def centre_distances_m(table: CellTable, cell_ids, east, north, zone, letter, lat, lon) -> np.ndarray:
    """Distance from points to cell centres, broadcasting ``cell_ids`` (q, N) against points (q,).

    UTM Euclidean where the point and the centre share a frame (zone and hemisphere: the same
    zone number north and south of the equator is two frames), great circle elsewhere, as
    :func:`services.common.geo.distances_m` does for one zone. Ids of -1 give ``inf``."""
    cell_ids = np.atleast_2d(np.asarray(cell_ids, dtype=np.int64))
    point = [np.asarray(v, dtype=np.float64).reshape(-1, 1) for v in (east, north, lat, lon)]
    p_east, p_north, p_lat, p_lon = point
    p_zone = np.asarray(zone, dtype=np.int32).reshape(-1, 1)
    p_northern = is_northern(letter).reshape(-1, 1)
    valid = cell_ids >= 0
    ids = np.where(valid, cell_ids, 0)
    c_lat, c_lon = (v[ids] for v in table.centre_latlon)
    out = haversine_m(p_lat, p_lon, c_lat, c_lon)
    same_frame = (table.zone[ids] == p_zone) & (table.northern[ids] == p_northern)
    planar = np.hypot(table.centre_east[ids] - p_east, table.centre_north[ids] - p_north)
    out = np.where(same_frame, planar, out)
    return np.where(valid, out, np.inf)


def cell_to_cell_distances_m(table: CellTable, a_ids, b_ids) -> np.ndarray:
    """Distance between cell centres (broadcasting), with the same frame rule as above."""
    a_ids, b_ids = np.broadcast_arrays(np.asarray(a_ids, np.int64), np.asarray(b_ids, np.int64))
    same_frame = (table.zone[a_ids] == table.zone[b_ids]) & (table.northern[a_ids] == table.northern[b_ids])
    out = np.hypot(
        table.centre_east[a_ids] - table.centre_east[b_ids], table.centre_north[a_ids] - table.centre_north[b_ids]
    )
    if not same_frame.all():  # runs per query: the great circle only where it is needed
        lat, lon = table.centre_latlon
        a, b = a_ids[~same_frame], b_ids[~same_frame]
        out[~same_frame] = haversine_m(lat[a], lon[a], lat[b], lon[b])
    return out


def localization_recall(
    distances_m: np.ndarray, ns=(1, 5, 10, 20), threshold_m: float = DEFAULT_RADIUS_M
) -> dict[int, float]:
    """LR@N (thesis ch. 6): the fraction of queries with a prediction among their first N (columns
    of ``distances_m``, best first) within ``threshold_m``. Queries without a prediction count as
    misses; N beyond the number of predictions uses all of them."""
    distances_m = np.atleast_2d(distances_m)
    if len(distances_m) == 0:
        return {int(n): float("nan") for n in ns}
    hit_rank = np.where(distances_m <= threshold_m, np.arange(distances_m.shape[1]), np.iinfo(np.int64).max).min(axis=1)
    return {int(n): float((hit_rank < n).mean()) for n in ns}
