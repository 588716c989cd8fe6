"""Cells and groups of Divide&Classify: geometry, zone edges, stable ids, serialisation, LR@N."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.geo import haversine_m, latlon_to_utm
from services.index.cells import (
    CellTable,
    assign_cells,
    cell_to_cell_distances_m,
    centre_distances_m,
    group_of,
    localization_recall,
    select_training_cells,
)

# latitudes inside UTM, longitudes anywhere; includes points a hair from zone edges (every 6 deg)
# |lat| < 1e-9 is left out: there the utm package writes band letter N with a southern false
# northing (an inconsistency of the input, not of the cells)
latitudes = st.floats(-79.9, 83.9, allow_nan=False).filter(lambda lat: abs(lat) >= 1e-9)
edge_longitudes = st.builds(lambda k, eps: -180 + 6 * k + eps, st.integers(1, 59), st.floats(-1e-4, 1e-4))
longitudes = st.one_of(st.floats(-179.9, 179.9, allow_nan=False), edge_longitudes)
points = st.lists(st.tuples(latitudes, longitudes), min_size=1, max_size=40)


def utm_columns(latlon):
    coords = [latlon_to_utm(lat, lon) for lat, lon in latlon]
    return (
        np.array([c.east for c in coords]),
        np.array([c.north for c in coords]),
        np.array([c.zone for c in coords]),
        np.array([c.letter for c in coords]),
    )


@settings(max_examples=60, deadline=None)
@given(points, st.sampled_from([5.0, 20.0, 50.0]), st.integers(1, 3))
def test_every_point_lies_in_its_cell_and_the_centre_maps_back(latlon, size, side):
    east, north, zone, letter = utm_columns(latlon)
    assignment = assign_cells(east, north, zone, letter, size, side)
    table, cell = assignment.table, assignment.image_cell
    # the point is inside its square, in its own zone frame and hemisphere
    assert np.all(np.abs(east - table.centre_east[cell]) <= size / 2 + 1e-6)
    assert np.all(np.abs(north - table.centre_north[cell]) <= size / 2 + 1e-6)
    assert np.array_equal(table.zone[cell], zone)
    assert np.array_equal(table.northern[cell], np.array([lat >= 0 for lat, _ in latlon]))
    # the centre's lat/lon is within half a diagonal of the point (great circle), zone edges included
    lat, lon = (np.array(v) for v in zip(*latlon))
    gc = centre_distances_m(table, cell[:, None], east, north, zone + 1, letter, lat, lon)[:, 0]
    assert np.all(gc <= size * np.sqrt(2) / 2 * 1.01 + 0.01)
    assert table.image_count.sum() == len(latlon)
    assert np.all(table.group == group_of(table.cx, table.cy, side))
    assert np.all((0 <= table.group) & (table.group < side * side))


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0, 2e6), st.floats(0, 1e7)), min_size=2, max_size=60),
    st.sampled_from([10.0, 20.0]),
    st.integers(2, 3),
)
def test_cells_of_one_group_never_touch(en, size, side):
    east, north = (np.array(v) for v in zip(*en))
    table = assign_cells(east, north, np.full(len(en), 32), np.full(len(en), "U"), size, side).table
    # the thesis's definition of the group, written on metres
    expected = np.floor(np.mod(table.centre_east, size * side) / size) * side + np.floor(
        np.mod(table.centre_north, size * side) / size
    )
    assert np.array_equal(table.group, expected.astype(int))
    for g in np.unique(table.group):
        ids = np.flatnonzero(table.group == g)
        gap = np.maximum(np.abs(table.cx[ids, None] - table.cx[ids]), np.abs(table.cy[ids, None] - table.cy[ids]))
        off_diagonal = gap[~np.eye(len(ids), dtype=bool)]
        assert np.all(off_diagonal >= side)  # >= 2 cells apart: no shared edge or corner


@settings(max_examples=40, deadline=None)
@given(points, st.randoms(use_true_random=False))
def test_ids_are_stable_under_shuffled_input(latlon, random):
    east, north, zone, letter = utm_columns(latlon)
    first = assign_cells(east, north, zone, letter)
    order = list(range(len(latlon)))
    random.shuffle(order)
    second = assign_cells(east[order], north[order], zone[order], letter[order])
    for name in ("zone", "northern", "cx", "cy", "image_count"):
        assert np.array_equal(getattr(first.table, name), getattr(second.table, name))
    assert np.array_equal(first.image_cell[order], second.image_cell)


def test_same_easting_in_two_zones_and_hemispheres_are_four_cells():
    east = np.full(4, 500_005.0)
    north = np.full(4, 4_000_005.0)
    assignment = assign_cells(east, north, [31, 31, 32, 32], ["T", "G", "T", "G"])
    assert len(assignment.table) == 4
    assert [assignment.table.describe(i)["key"][:2] for i in range(4)] == [[31, "S"], [31, "N"], [32, "S"], [32, "N"]]


def test_band_letters_of_one_hemisphere_share_cells():
    # 48 deg N is the T/U band edge: one frame, so one cell
    assignment = assign_cells([500_001.0, 500_002.0], [5_316_001.0, 5_316_002.0], [32, 32], ["T", "U"])
    assert len(assignment.table) == 1


def test_table_round_trips_through_npz(tmp_path):
    rng = np.random.default_rng(1)
    assignment = assign_cells(
        rng.uniform(4e5, 4.01e5, 500),
        rng.uniform(5e6, 5.001e6, 500),
        rng.choice([32, 33], 500),
        rng.choice(["T", "H"], 500),
    )
    np.savez(tmp_path / "cells.npz", **assignment.table.to_arrays())
    with np.load(tmp_path / "cells.npz") as arrays:
        loaded = CellTable.from_arrays(arrays)
    assert [loaded.describe(i) for i in range(len(loaded))] == [
        assignment.table.describe(i) for i in range(len(loaded))
    ]


def test_unsorted_table_is_refused():
    with pytest.raises(ValueError):
        CellTable(20.0, 2, [33, 32], [True, True], [0, 0], [0, 0], [1, 1])


def test_min_images_threshold_reports_what_it_drops():
    east = np.r_[np.full(12, 5.0), np.full(3, 25.0), np.full(10, 45.0)] + 500_000
    assignment = assign_cells(east, np.full(25, 4e6 + 5), np.full(25, 33), np.full(25, "S"))
    selection = select_training_cells(assignment, min_images=10)
    assert selection.trained.tolist() == [True, False, True]
    assert selection.report() == {"min_images": 10, "trained_cells": 2, "dropped_cells": 1, "dropped_images": 3}
    assert selection.image_trained.sum() == 22
    assert select_training_cells(assignment, min_images=3).dropped_cells == 0


def test_localization_recall_counts_first_hit_within_n():
    distances = np.array([[30.0, 10.0, 99.0], [5.0, 80.0, 80.0], [40.0, 50.0, 60.0], [np.inf, np.inf, 20.0]])
    assert localization_recall(distances, (1, 2, 3)) == {1: 0.25, 2: 0.5, 3: 0.75}


def test_distances_across_zones_use_the_great_circle():
    # a cell just west of the 12 deg E edge (zone 32) and a query just east of it (zone 33)
    west, east_side = latlon_to_utm(48.0, 11.99995), latlon_to_utm(48.0, 12.00005)
    assignment = assign_cells([west.east], [west.north], [west.zone], [west.letter])
    d = centre_distances_m(
        assignment.table,
        [[0]],
        [east_side.east],
        [east_side.north],
        [east_side.zone],
        [east_side.letter],
        [48.0],
        [12.00005],
    )
    assert d[0, 0] < 25.0  # ~7.5 m apart in reality; UTM coordinates of the two zones differ by ~450 km
    assert cell_to_cell_distances_m(assignment.table, [0], [0])[0] == 0.0


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_cell_to_cell_distances_match_centres_in_either_frame(seed):
    # cells on both sides of a zone edge and of the equator: UTM within a frame, great circle across
    rng = np.random.default_rng(seed)
    lat, lon = rng.uniform(-0.01, 0.01, 60), 12.0 + rng.uniform(-0.01, 0.01, 60)
    points = [latlon_to_utm(a, b) for a, b in zip(lat, lon)]
    table = assign_cells(
        [p.east for p in points], [p.north for p in points], [p.zone for p in points], [p.letter for p in points]
    ).table
    a, b = rng.integers(0, len(table), 40), rng.integers(0, len(table), 40)
    c_lat, c_lon = table.centre_latlon
    same = (table.zone[a] == table.zone[b]) & (table.northern[a] == table.northern[b])
    expected = np.where(
        same,
        np.hypot(table.centre_east[a] - table.centre_east[b], table.centre_north[a] - table.centre_north[b]),
        haversine_m(c_lat[a], c_lon[a], c_lat[b], c_lon[b]),
    )
    got = cell_to_cell_distances_m(table, a, b)
    assert np.allclose(got, expected, rtol=1e-9, atol=1e-6)
    assert np.allclose(got, cell_to_cell_distances_m(table, b, a))
