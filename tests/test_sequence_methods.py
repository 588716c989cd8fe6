"""Sequence methods on the real corridor (two traversals, query i matches database i-2..i+2),
with SeqSLAM's pixel front end (no model needed), checked against independent oracles: FAISS
over explicitly concatenated windows, VLAD computed from scratch, a naive contrast loop."""

from __future__ import annotations

import faiss
import numpy as np
import pytest

from index_builder.eval_sequence import pixel_frontend, recalls, sad_matrix, window_positives
from services.common.datasets import ImageRecord, load_dataset
from services.common.images import read_image_file
from services.common.sequences import database_runs
from services.sequence.methods import (
    INVALID,
    SeqVLAD,
    contrast_enhance,
    late_fusion,
    normalise_similarity,
    seqslam,
)


@pytest.fixture(scope="module")
def corridor(shared_data):
    out = {}
    for part in ("database", "queries"):
        ds = load_dataset(shared_data / "corridor" / part)
        runs = database_runs(ds.records)
        records = [ds.records[i] for i in runs.order]
        pixels = np.stack([pixel_frontend(read_image_file(ds.root / r.path)) for r in records])
        out[part] = (runs, records, pixels)
    return out


def unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def frame_positives(corridor):
    db_east = np.array([r.east for r in corridor["database"][1]])
    q_east = np.array([r.east for r in corridor["queries"][1]])
    return np.abs(db_east[:, None] - q_east[None, :]) <= 25


def test_file_order_is_travel_order_and_one_run(corridor):
    runs, records, _ = corridor["database"]
    assert runs.source == "file-order" and runs.runs == 1 and runs.step_m == pytest.approx(10.0)
    assert [r.path for r in records][:2] == sorted(r.path for r in records)[:2]
    windows = runs.windows(5)
    assert windows.shape == (107, 5) and (np.diff(windows, axis=1) == 1).all()


def rec(i, east, t=None, seq=""):
    return ImageRecord(f"f{i}.jpg", 45.0, 9.0, east, 5e6, 32, "T", timestamp=t, sequence=seq)


def test_runs_order_by_timestamp_and_break_at_gaps():
    # shuffled in the file, ordered by time; a 500 m jump and a 2-minute pause start new runs
    records = [rec(0, 20, 2.0), rec(1, 0, 0.0), rec(2, 10, 1.0), rec(3, 520, 3.0), rec(4, 530, 200.0), rec(5, 540, 201)]
    runs = database_runs(records)
    assert runs.source == "timestamp"
    assert runs.order.tolist() == [1, 2, 0, 3, 4, 5]
    assert runs.run.tolist() == [0, 0, 0, 1, 2, 2]
    assert runs.windows(2).tolist() == [[1, 2], [2, 0], [4, 5]]  # no window spans a gap
    # a `sequence` column keeps traversals apart even where they touch
    apart = database_runs([rec(0, 0, seq="a"), rec(1, 10, seq="b"), rec(2, 20, seq="a")])
    assert apart.order.tolist() == [0, 2, 1] and apart.run.tolist() == [0, 0, 1]


def test_late_fusion_is_faiss_over_concatenated_windows(corridor):
    runs, _, db_px = corridor["database"]
    q_runs, _, q_px = corridor["queries"]
    db, q = unit(db_px), unit(q_px)
    length = 5
    scores = late_fusion(db @ q.T, length, runs.window_valid(length))
    # the oracle: FAISS inner product over the windows' concatenated descriptors (/ sqrt(L))
    index = faiss.IndexFlatIP(db.shape[1] * length)
    index.add(np.stack([db[p - length + 1 : p + 1].ravel() for p in range(length - 1, len(db))]) / np.sqrt(length))
    queries = np.stack([q[i - length + 1 : i + 1].ravel() for i in range(length - 1, len(q))]) / np.sqrt(length)
    sims, ids = index.search(queries.astype(np.float32), 3)
    ours = scores[:, length - 1 :]
    assert (np.argmax(ours, axis=0) == ids[:, 0] + length - 1).all()
    np.testing.assert_allclose(ours.max(axis=0), sims[:, 0], rtol=1e-4)
    assert (scores[: length - 1] == INVALID).all() and (scores[:, : length - 1] == INVALID).all()


def test_sequences_beat_single_frames_on_the_corridor(corridor):
    runs, _, db_px = corridor["database"]
    q_runs, _, q_px = corridor["queries"]
    positives = frame_positives(corridor)
    diff = sad_matrix(db_px, q_px)
    np.testing.assert_allclose(diff[:3, :3], np.abs(db_px[:3, None] - q_px[None, :3]).mean(axis=2), rtol=1e-4)
    sim = unit(db_px) @ unit(q_px).T

    def r1(scores, length):
        return recalls(scores, window_positives(positives, length), q_runs.window_valid(length))

    single, _ = r1(late_fusion(sim, 1, runs.window_valid(1)), 1)
    fused, top1 = r1(late_fusion(sim, 5, runs.window_valid(5)), 5)
    slam_1, _ = r1(seqslam(diff, 1, runs.window_valid(1)), 1)
    slam_10, _ = r1(seqslam(diff, 10, runs.window_valid(12)), 10)  # round(1.2 * 9) + 1 frames
    # measured on this fixture with pixels (the CNN does far better, docs/sequences.md): single
    # frames R@1 36.0, late fusion at L = 5 71.0; SeqSLAM 6.3 at L = 1, 62.7 at L = 10
    assert single["R@1"] < 45 and fused["R@1"] > 65
    assert slam_1["R@1"] < 15 and slam_10["R@1"] > 55
    # the found path is the diagonal: half the top-1 windows end within 3 frames of the query's
    assert np.median(np.abs(top1 - np.arange(4, 111))) <= 3


def test_reversed_order_hurts_order_aware_methods_but_not_seqvlad(corridor):
    runs, _, db_px = corridor["database"]
    q_runs, _, q_px = corridor["queries"]
    positives = window_positives(frame_positives(corridor), 5)
    sim = unit(db_px) @ unit(q_px).T
    forward, _ = recalls(late_fusion(sim, 5, runs.window_valid(5)), positives, q_runs.window_valid(5))
    backward, _ = recalls(
        late_fusion(sim, 5, runs.window_valid(5), np.arange(5)[::-1]), positives, q_runs.window_valid(5)
    )
    assert backward["R@1"] < forward["R@1"]
    # SeqVLAD over patches of the frames: one set of features per window, order cannot enter
    patches = [f.reshape(-1, 64) for f in db_px]
    vlad = SeqVLAD.fit(patches, words=8)
    sums = vlad.residual_sums(patches)
    a = vlad.window_descriptors(sums, 5)[20]
    b = vlad.window_descriptors(sums[::-1], 5)[len(sums) - 1 - 16]  # the same frames 16..20, reversed
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_seqvlad_window_is_one_vlad_over_all_its_frames(corridor):
    _, _, db_px = corridor["database"]
    patches = [f.reshape(-1, 64) for f in db_px[:30]]
    vlad = SeqVLAD.fit(patches, words=8, whiten_dim=None)
    window = vlad.window_descriptors(vlad.residual_sums(patches), 3)[10]
    # the oracle, from scratch: assign the 3 frames' features together, sum residuals per word,
    # intra-normalise, L2-normalise
    feats = np.concatenate(patches[8:11])
    words = np.argmin(((feats[:, None, :] - vlad.centroids[None]) ** 2).sum(axis=2), axis=1)
    v = np.stack([(feats[words == k] - vlad.centroids[k]).sum(axis=0) for k in range(8)])
    v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    v = v.ravel() / np.linalg.norm(v.ravel())
    np.testing.assert_allclose(window, v, atol=1e-5)
    assert np.isnan(vlad.window_descriptors(vlad.residual_sums(patches), 3)[1]).all()  # no full window yet


def test_contrast_enhancement_matches_a_naive_loop():
    rng = np.random.default_rng(1)
    d = rng.random((40, 7)).astype(np.float32) * 0.01 + 0.8  # tiny spread on a large mean: float32 would cancel
    out = contrast_enhance(d, 10)
    for i in (0, 5, 20, 39):
        rows = d[max(0, i - 5) : i + 6].astype(np.float64)
        np.testing.assert_allclose(out[i], (d[i] - rows.mean(axis=0)) / rows.std(axis=0), rtol=1e-6)


def test_normalised_similarity_is_causal():
    rng = np.random.default_rng(2)
    s = rng.random((50, 30))
    full = normalise_similarity(s)
    # the first 20 queries' values do not depend on the queries after them
    np.testing.assert_allclose(normalise_similarity(s[:, :20]), full[:, :20])
    assert np.isfinite(full).all()


def test_a_sequence_longer_than_the_limit_is_refused():
    from services.common.errors import SequenceTooLong
    from services.gateway.sequence import SequenceSession

    session = SequenceSession(maps=None, max_frames=3)
    for index in range(3):
        session.check(index, None, None)
        session.frames, session.last_index = session.frames + 1, index  # what add() records
    with pytest.raises(SequenceTooLong, match="at most 3 frames"):
        session.check(3, None, None)
