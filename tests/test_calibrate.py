"""`vloc calibrate` on the real corridor: confidences re-fitted on one half of the queries are
honest on the other half, and the result is a proper new map version."""

from __future__ import annotations

import json

import numpy as np
import pytest

from index_builder.build import POSITIVE_RADIUS_M, BuildOptions, build_map, extract_dataset
from index_builder.calibrate import RETRIEVAL_K, calibrate_map, dnc_evidence, retrieval_evidence
from index_builder.cli import main as vloc
from index_builder.evaluate import evaluate, format_table, query_cell_distances, run_retrieval
from services.common.calibration import UPDATE_STRENGTHS, Calibration
from services.common.datasets import load_dataset, read_vpr_folder
from services.common.errors import InvalidInput
from services.common.mapstore import MapArtifact, current_version
from services.descriptor.service import extractor_for
from services.index.dnc import DnCConfig, DnCModel
from services.rerank.config import get_preset


def write_csv(path, records, root):
    path.write_text("path,lat,lon\n" + "".join(f"{root / r.path},{r.lat},{r.lon}\n" for r in records))
    return path


@pytest.fixture(scope="module")
def corridor_dnc(shared_data, tmp_path_factory):
    """A D&C corridor map, and the queries split in two: even frames calibrate, odd ones judge."""
    tmp = tmp_path_factory.mktemp("calibrate")
    maps = tmp / "maps"
    built = build_map(
        shared_data / "corridor" / "database",
        maps,
        "corridor",
        BuildOptions(progress=False, dnc=DnCConfig(min_images=2, heldout_fraction=0.5), rerank=get_preset("sift")),
    )
    root = shared_data / "corridor" / "queries"
    queries = read_vpr_folder(root)
    even = write_csv(tmp / "even.csv", queries.records[0::2], root)
    odd = write_csv(tmp / "odd.csv", queries.records[1::2], root)
    return maps, built.manifest.version, even, odd


def dnc_confidence_gap(artifact, queries_csv):
    """|mean D&C confidence - fraction of top cells within 25 m| on the given queries."""
    queries = load_dataset(queries_csv)
    descriptors = extract_dataset(queries, extractor_for(artifact), False)
    model = DnCModel.load(artifact.path("dnc.npz"))
    prediction = model.predict(descriptors, top_n=1)
    d = query_cell_distances(model, prediction.cells, queries)[:, 0]
    return abs(float(prediction.confidence.mean()) - float((d <= 25).mean())), float((d <= 25).mean())


def test_confidences_fitted_on_some_queries_are_honest_on_others(corridor_dnc):
    maps, built_version, even, odd = corridor_dnc
    before = MapArtifact.open(maps, "corridor", built_version)
    result = calibrate_map(maps, "corridor", even, progress=False)
    after = result.artifact
    assert result.source_version == built_version and after.version != built_version
    assert [s.stage for s in result.stages] == ["retrieve", "classify", "rerank"]
    assert current_version(maps, "corridor") == after.version

    gap_before, right = dnc_confidence_gap(before, odd)
    gap_after, _ = dnc_confidence_gap(after, odd)
    # measured on the odd frames: the build's leave-one-out calibration was 0.24 off, re-fitted on
    # the even ones 0.09 off; the build now fits on pseudo-queries (docs/calibration.md), and the
    # queries' own fit must hold on other queries whatever the build's was
    assert gap_after < 0.1, (gap_before, gap_after, right)

    # the retrieval confidence too, as `vloc eval` reports it (measured 1.00 -> 0.86 vs 84% right)
    reports = [evaluate(artifact, odd, progress=False) for artifact in (before, after)]
    gaps = [
        abs(r["retrieval_confidence"]["mean_confidence"] - r["retrieval_confidence"]["top1_right"]) for r in reports
    ]
    assert gaps[1] < 0.08, gaps
    assert "retrieval confidence: mean" in format_table(reports[1])

    # re-ranking: the curve (inliers, place margin) re-fitted on the same queries' best verified candidates
    rerank = result.stages[2]
    assert rerank.queries == 56 and 0 < rerank.right < 1
    assert abs(rerank.mean_after - rerank.right) < 0.05  # a logistic fit matches its base rate
    assert after.manifest.calibration["rerank"]["method"].startswith("56 geotagged queries")
    # the build fit its curve on pseudo-queries; the geotagged queries' curve replaces it
    assert before.manifest.calibration["rerank"]["method"].startswith("pseudo-queries")
    assert after.manifest.calibration["rerank"]["kind"] == "logistic"
    assert after.manifest.calibration["rerank"]["features"] == ["inliers", "place_margin"]
    assert after.manifest.calibration["rerank"]["transforms"] == ["log1p", "identity"]
    assert "reason" not in after.manifest.calibration["rerank"]

    calibration = after.manifest.calibration["retrieve"]
    assert calibration["method"].startswith("56 geotagged queries") and calibration["weights"]
    assert after.manifest.dnc.calibration["n"] == 56
    assert after.manifest.dnc.report["calibrated_on"].startswith(str(even))
    assert after.manifest.source["calibrated"]["from_version"] == built_version


def test_ten_queries_keep_the_builds_curves_where_they_hold(shared_data, corridor_dnc):
    """On the corridor the build's curves hold (docs/calibration.md); ten queries re-fit alone
    swung D&C's to 0.48-0.59 against 73 % right (benchmarks/bench_calibrate_queries.py). With the
    map's curve as the prior, twenty random draws of ten queries, each judged on the other 101
    (the oracle: their coordinates), must stay about as honest as the build and beat the ten
    alone where those swing."""
    maps, built_version, _, _ = corridor_dnc
    artifact = MapArtifact.open(maps, "corridor", built_version)
    queries = read_vpr_folder(shared_data / "corridor" / "queries")
    descriptors = extract_dataset(queries, extractor_for(artifact), False)
    run = run_retrieval(artifact, queries, descriptors, RETRIEVAL_K, POSITIVE_RADIUS_M)
    model = DnCModel.load(artifact.path("dnc.npz"))
    stages = {
        "retrieve": (
            Calibration.from_dict(artifact.manifest.calibration["retrieve"]),
            retrieval_evidence(artifact, run),
        ),
        "classify": (model.calibration, dnc_evidence(model, queries, descriptors)),
    }
    for stage, (built, seen) in stages.items():
        gaps = {"build": [], "alone": [], "updated": []}
        for seed in range(20):
            rows = np.random.default_rng(seed).permutation(len(seen.right))
            fit, judged = seen.take(rows[:10]), seen.take(rows[10:])
            curves = {
                "build": built,
                "alone": Calibration.fit(fit.features, fit.right),
                "updated": built.updated(fit.features, fit.right)[0],
            }
            for name, curve in curves.items():
                gaps[name].append(abs(np.mean(curve.probability(**judged.features)) - judged.right.mean()))
        mean = {name: float(np.mean(g)) for name, g in gaps.items()}
        assert mean["updated"] <= mean["build"] + 0.03, (stage, mean)
        if mean["alone"] > mean["build"] + 0.04:  # where ten queries alone swing the curve off
            assert mean["updated"] < mean["alone"] - 0.02, (stage, mean)

    # and vloc calibrate says how much the map's curve weighed, per stage
    ten = queries.subset(range(0, 111, 11))
    result = calibrate_map(maps, "corridor", ten, version=built_version, progress=False, publish=False)
    assert [s.queries for s in result.stages] == [11, 11, 11]
    for s in result.stages:
        assert s.calibration["prior_weight"] in UPDATE_STRENGTHS
        assert (
            s.calibration["method"].startswith(f"11 geotagged queries (a selection of {ten.root}")
            and "weighed as" in s.calibration["method"]
        )


def test_the_new_version_is_a_whole_verified_map_sharing_the_files(corridor_dnc):
    maps, built_version, even, _ = corridor_dnc
    result = calibrate_map(maps, "corridor", even, version=built_version, progress=False, publish=False)
    new = MapArtifact.open(maps, "corridor", result.artifact.version, verify=True)  # every sha256 checked
    old = MapArtifact.open(maps, "corridor", built_version, verify=True)  # and the source untouched
    assert set(new.manifest.files) == set(old.manifest.files)
    assert new.path("descriptors.npy").stat().st_ino == old.path("descriptors.npy").stat().st_ino
    assert new.manifest.files["dnc.npz"]["sha256"] != old.manifest.files["dnc.npz"]["sha256"]
    assert new.manifest.stages == old.manifest.stages and new.manifest.index == old.manifest.index
    assert current_version(maps, "corridor") != new.version  # --no-publish
    assert np.array_equal(new.descriptors(), old.descriptors())


def test_too_few_queries_are_refused_with_the_count(shared_data, corridor_dnc):
    maps, built_version, _, _ = corridor_dnc
    with pytest.raises(InvalidInput, match="5 usable geotagged queries; calibration needs at least 10"):
        calibrate_map(maps, "corridor", shared_data / "landmarks" / "queries", progress=False)


def test_the_cli_prints_before_and_after(corridor_dnc, capsys):
    maps, _, even, _ = corridor_dnc
    assert vloc(["calibrate", str(even), "--map", "corridor", "--maps-dir", str(maps), "--quiet", "--no-publish"]) == 0
    out = capsys.readouterr().out
    assert (
        "| classify | 56 |" in out
        and "| retrieve | 56 |" in out
        and "| rerank | 56 |" in out
        and "vloc eval QUERIES --map corridor --version" in out
    )
    assert (
        json.loads((maps / "corridor" / out.split(" -> ")[1].split()[0] / "manifest.json").read_text())["name"]
        == "corridor"
    )


def test_rendered_queries_mend_the_towns_under_confident_retrieval(town, tmp_path):
    """Where the build's curve is off (the town's queries stand 0.5-2 m from a database view, its
    pseudo-queries farther: retrieval says 0.65 where 0.92 are right, docs/calibration.md), 48
    geotagged queries must replace it: judged on 48 others, by their coordinates. (Thirty of 60
    were tried first: 26 of them right against 29 of the 30 judged, a split whose own sampling
    leaves a gap of 0.1 whatever the fit.)"""
    from index_builder.demo import generate_dataset

    artifact, _ = town
    _, _, rendered = generate_dataset(tmp_path, queries=96)
    queries = load_dataset(rendered)
    fit, judged = queries.subset(range(0, 96, 2)), queries.subset(range(1, 96, 2))
    result = calibrate_map(
        artifact.dir.parent.parent, artifact.name, fit, version=artifact.version, progress=False, publish=False
    )
    retrieve = result.stages[0]
    assert retrieve.stage == "retrieve" and retrieve.calibration["prior_weight"] <= 20

    descriptors = extract_dataset(judged, extractor_for(artifact), False)
    seen = retrieval_evidence(artifact, run_retrieval(artifact, judged, descriptors, RETRIEVAL_K, POSITIVE_RADIUS_M))
    gaps = {
        version: abs(
            np.mean(Calibration.from_dict(a.manifest.calibration["retrieve"]).probability(**seen.features))
            - seen.right.mean()
        )
        for version, a in (("built", artifact), ("calibrated", result.artifact))
    }
    assert gaps["built"] > 0.15 and gaps["calibrated"] < 0.08, (gaps, seen.right.mean())


def test_the_table_says_a_stage_kept_its_curve_not_the_weight_an_earlier_calibrate_gave_it():
    """Re-ranking's queries all right: its curve stays as the map has it, which an earlier
    `vloc calibrate` fit with the map's curve weighed as 40 queries; the table must not print
    that old weight as this run's."""
    from types import SimpleNamespace

    from index_builder.calibrate import CalibrationResult, StageCalibration

    earlier = {"kind": "logistic", "prior_weight": 40.0, "method": "11 geotagged queries (...)"}
    stages = [
        StageCalibration("retrieve", 12, 0.75, 0.6, 0.7, {"prior_weight": 12.0}),
        StageCalibration("rerank", 12, 1.0, 0.9, 0.9, earlier, kept=True),
    ]
    table = CalibrationResult(SimpleNamespace(name="m", version="v2"), "v1", stages).format().splitlines()
    assert table[3].endswith("| 12 queries |") and table[4].endswith("| its curve kept |"), table
