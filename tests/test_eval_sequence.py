"""``vloc eval --sequence`` on the real corridor map (built with the default model): the
issue's bar (R@1 >= 98 at L = 5 for the best method, single frames 84.7) and the order
behaviour of each method, pinned to what docs/sequences.md reports."""

from __future__ import annotations

import json

import pytest

from index_builder.eval_sequence import evaluate_sequences

pytestmark = pytest.mark.slow


def test_sequence_eval_on_the_corridor(corridor_map, maps_dir, shared_data, tmp_path):
    from services.common.mapstore import MapArtifact

    artifact = MapArtifact.open(maps_dir, "corridor", corridor_map.manifest.version)
    report = evaluate_sequences(
        artifact,
        shared_data / "corridor" / "queries",
        lengths=(1, 5),
        out_dir=tmp_path,
        database_source=shared_data / "corridor" / "database",
        progress=False,
    )
    m = report["methods"]
    single = m["late fusion (cnn)"]["1"]["forward"]["R@1"]
    best = max(rows["5"]["forward"]["R@1"] for rows in m.values())
    assert single < 90 and best >= 98  # measured: 84.7 -> 100
    assert m["late fusion (cnn)"]["5"]["queries"] == 107  # windows ending at frames 4..110
    vlad = m["seqvlad (cnn s16)"]["5"]
    assert vlad["forward"]["R@1"] >= 98 and vlad["reversed"] == vlad["forward"] == vlad["shuffled"]
    # order-aware methods lose when the frames come reversed (measured 100 -> 82.2, 64.5 -> 1.9)
    assert m["late fusion (cnn)"]["5"]["reversed"]["R@1"] < m["late fusion (cnn)"]["5"]["forward"]["R@1"] - 5
    assert m["seqslam (cnn)"]["5"]["reversed"]["R@1"] < m["seqslam (cnn)"]["5"]["forward"]["R@1"] - 20
    assert json.loads((tmp_path / "sequence.json").read_text())["methods"] == m
    assert (tmp_path / "sequence.png").stat().st_size > 10_000
