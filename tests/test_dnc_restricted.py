"""Retrieval restricted to cells equals brute force over the same images; untrained cells stay
searchable through their trained neighbours."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.errors import InvalidInput, InvalidOption
from services.index.cells import assign_cells, select_training_cells
from services.index.restricted import CellRestrictedIndex

RNG = np.random.default_rng(7)
N_IMAGES, DIM = 2500, 32
EAST = RNG.uniform(500_000, 500_300, N_IMAGES)
NORTH = RNG.uniform(4_000_000, 4_000_300, N_IMAGES)
# quantised descriptors: ties are possible, so compare scores and id sets per score
DESCRIPTORS = np.round(RNG.standard_normal((N_IMAGES, DIM)) * 4).astype(np.float32) / 4
ASSIGNMENT = assign_cells(EAST, NORTH, np.full(N_IMAGES, 33), np.full(N_IMAGES, "S"))
SELECTION = select_training_cells(ASSIGNMENT, min_images=12)
INDEX = CellRestrictedIndex.build(DESCRIPTORS, ASSIGNMENT, SELECTION.trained)


def brute_force(query, lists, k):
    rows = np.flatnonzero(np.isin(ASSIGNMENT.image_cell, lists[lists >= 0]))
    scores = DESCRIPTORS[rows] @ query
    order = np.argsort(-scores, kind="stable")[:k]
    return scores[order], rows[order]


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 30), st.integers(1, 50), st.integers(0, 2**32 - 1))
def test_restricted_search_equals_brute_force_over_the_same_images(n_queries, n_cells, k, seed):
    rng = np.random.default_rng(seed)
    queries = rng.standard_normal((n_queries, DIM)).astype(np.float32)
    cells = rng.integers(-1, len(ASSIGNMENT.table), (n_queries, n_cells))  # -1 is padding
    scores, ids = INDEX.search(queries, cells, k)
    lists = INDEX.lists_for(cells)
    for q in range(n_queries):
        expected_scores, expected_ids = brute_force(queries[q], lists[q], k)
        found = ids[q] >= 0
        assert found.sum() == len(expected_ids)  # fewer than k images: the rest is -1
        np.testing.assert_allclose(scores[q][found], expected_scores, rtol=1e-5, atol=1e-4)
        for value in np.unique(expected_scores):
            # equal scores may come in any order; the boundary tie group may be cut differently
            expected_group = set(expected_ids[np.isclose(expected_scores, value, atol=1e-4)])
            got_group = set(ids[q][found][np.isclose(scores[q][found], value, atol=1e-4)])
            if value > expected_scores.min():
                assert got_group == expected_group
        assert not np.isin(ids[q][found], np.flatnonzero(~np.isin(ASSIGNMENT.image_cell, lists[q]))).any()


def test_a_predicted_cell_also_scans_its_untrained_neighbours():
    table = ASSIGNMENT.table
    untrained = np.flatnonzero(~SELECTION.trained)
    assert len(untrained) and SELECTION.trained.any()
    cell = untrained[0]
    neighbours = table.ids_of(
        np.full(8, table.zone[cell]),
        np.full(8, table.northern[cell]),
        table.cx[cell] + np.array([-1, -1, -1, 0, 0, 1, 1, 1]),
        table.cy[cell] + np.array([-1, 0, 1, -1, 1, -1, 0, 1]),
    )
    trained_neighbour = next(n for n in neighbours if n >= 0 and SELECTION.trained[n])
    lists = INDEX.lists_for([[trained_neighbour]])[0]
    assert cell in lists and trained_neighbour in lists
    # an image of the untrained cell is found when its own descriptor is the query
    image = np.flatnonzero(ASSIGNMENT.image_cell == cell)[0]
    _, ids = INDEX.search(DESCRIPTORS[image][None], [[trained_neighbour]], 1)
    scores_self = DESCRIPTORS[image] @ DESCRIPTORS[image]
    assert ids[0, 0] == image or np.isclose(DESCRIPTORS[ids[0, 0]] @ DESCRIPTORS[image], scores_self)


def test_every_image_is_in_exactly_one_list_and_unreachable_images_are_counted():
    invlists = INDEX.index.invlists
    sizes = np.array([invlists.list_size(c) for c in range(len(ASSIGNMENT.table))])
    assert np.array_equal(sizes, ASSIGNMENT.table.image_count)
    # with everything trained, nothing is unreachable; with nothing attached, all untrained images are
    everything = CellRestrictedIndex.build(DESCRIPTORS, ASSIGNMENT)
    isolated = CellRestrictedIndex.build(DESCRIPTORS, ASSIGNMENT, SELECTION.trained, attach_radius_cells=0)
    assert everything.unreachable_images == 0
    assert isolated.unreachable_images == SELECTION.dropped_images
    assert INDEX.unreachable_images < SELECTION.dropped_images


def test_round_trip_through_arrays_gives_identical_results(tmp_path):
    np.savez(tmp_path / "restricted.npz", **INDEX.to_arrays())
    with np.load(tmp_path / "restricted.npz") as arrays:
        loaded = CellRestrictedIndex.from_arrays(arrays)
    queries = RNG.standard_normal((3, DIM)).astype(np.float32)
    cells = RNG.integers(0, len(ASSIGNMENT.table), (3, 5))
    for a, b in zip(INDEX.search(queries, cells, 7), loaded.search(queries, cells, 7)):
        assert np.array_equal(a, b)
    assert loaded.unreachable_images == INDEX.unreachable_images


# PQ-coded lists: a map big enough to train 8-bit codebooks, with structure for PQ to keep
PQ_N, PQ_DIM = 12_000, 32
PQ_RNG = np.random.default_rng(11)
PQ_CENTRES = PQ_RNG.standard_normal((300, PQ_DIM)).astype(np.float32)
PQ_PLACE = PQ_RNG.integers(0, 300, PQ_N)
PQ_X = PQ_CENTRES[PQ_PLACE] + 0.6 * PQ_RNG.standard_normal((PQ_N, PQ_DIM)).astype(np.float32)
PQ_X /= np.linalg.norm(PQ_X, axis=1, keepdims=True)
PQ_ASSIGNMENT = assign_cells(
    PQ_RNG.uniform(500_000, 500_400, PQ_N),
    PQ_RNG.uniform(4_000_000, 4_000_400, PQ_N),
    np.full(PQ_N, 33),
    np.full(PQ_N, "S"),
)


def test_pq_coded_lists_with_exact_rescore_find_the_brute_force_best():
    flat = CellRestrictedIndex.build(PQ_X, PQ_ASSIGNMENT)
    pq = CellRestrictedIndex.build(PQ_X, PQ_ASSIGNMENT, codec="PQ8", rescore=50)
    assert pq.memory_bytes() < flat.memory_bytes() / 5  # 8 + 8 bytes per image instead of 128 + 8
    rng = np.random.default_rng(3)
    queries = PQ_X[rng.choice(PQ_N, 200, replace=False)] + 0.2 * rng.standard_normal((200, PQ_DIM)).astype(np.float32)
    cells = rng.integers(0, len(PQ_ASSIGNMENT.table), (200, 10))
    flat_scores, flat_ids = flat.search(queries, cells, 5)
    pq_scores, pq_ids = pq.search(queries, cells, 5)
    assert np.mean(pq_ids[:, 0] == flat_ids[:, 0]) >= 0.95
    # the scores are exact inner products, and only images of the searched cells come back
    found = pq_ids >= 0
    exact = np.einsum("qd,qkd->qk", queries, PQ_X[np.maximum(pq_ids, 0)])
    np.testing.assert_allclose(pq_scores[found], exact[found], rtol=1e-5, atol=1e-5)
    lists = pq.lists_for(cells)
    assert all(np.isin(PQ_ASSIGNMENT.image_cell[row[row >= 0]], lists[q]).all() for q, row in enumerate(pq_ids))


def test_pq_lists_round_trip_and_need_the_descriptors(tmp_path):
    pq = CellRestrictedIndex.build(PQ_X, PQ_ASSIGNMENT, codec="PQ8", rescore=50)
    np.savez(tmp_path / "restricted.npz", **pq.to_arrays())
    with np.load(tmp_path / "restricted.npz") as arrays:
        with pytest.raises(InvalidInput, match="PQ8-coded cell lists re-score from the map's descriptors"):
            CellRestrictedIndex.from_arrays(arrays)
        loaded = CellRestrictedIndex.from_arrays(arrays, descriptors=PQ_X)
    cells = np.arange(12).reshape(3, 4)
    for a, b in zip(pq.search(PQ_X[:3], cells, 7), loaded.search(PQ_X[:3], cells, 7)):
        assert np.array_equal(a, b)
    assert loaded.codec == "PQ8" and loaded.rescore == 50


def test_bad_codecs_and_maps_too_small_for_pq_are_named():
    with pytest.raises(InvalidOption, match="'Flat' or 'PQ<m>' with m dividing 32"):
        CellRestrictedIndex.build(PQ_X, PQ_ASSIGNMENT, codec="PQ7")
    with pytest.raises(InvalidOption, match="need at least 9,984 images .* this map has 2,500: keep the Flat lists"):
        CellRestrictedIndex.build(DESCRIPTORS, ASSIGNMENT, codec="PQ8")
