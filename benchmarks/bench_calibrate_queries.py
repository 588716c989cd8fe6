"""How many geotagged queries does ``vloc calibrate`` need to make a map's confidences honest where
the build's own calibration is not? Judged on queries it was not fitted on.

For each fixture the map is built as ``bench_reliability.py`` and ``bench_calibration_town.py``
build it (the build's calibration: pseudo-queries of the map's own images). Then, per fold, ``k``
of the fixture's geotagged queries drawn at random (seeded) re-fit the map's calibrations by
:func:`index_builder.calibrate.calibrate_map` (retrieval, D&C, re-ranking; a new, unpublished
version of the built one) and **the other queries** judge both versions by ``vloc eval``'s
:func:`index_builder.evaluate.evaluate`: per stage, mean confidence against the share right
within 25 m (gap), and whether the stated radius held its promise. The same held-out queries
for both versions of a fold.

* corridor: D&C + XFeat re-ranking, 111 queries of a second traversal
* nordland: 1800 winter frames against the summer map (retrieve only: no D&C, no re-ranking)
* town: the demo's map, ``--town-queries`` rendered queries (0.5-2 m from database views)

Refine is not run: ``vloc calibrate`` does not re-fit it (its confidence is the previous stage's
times its radius's coverage, so it follows the re-ranking's).

    .venv/bin/python benchmarks/bench_calibrate_queries.py --out docs/bench/calibrate_queries.json
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# first: it picks the OpenBLAS kernels for this CPU, as `vloc` does, before FAISS loads its own
import index_builder.cli  # noqa: E402,F401

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_calibration_town import timed  # noqa: E402
from bench_preprocess import write_report  # noqa: E402
from bench_reliability import fixture_build  # noqa: E402

from index_builder.build import build_map  # noqa: E402
from index_builder.calibrate import calibrate_map  # noqa: E402
from index_builder.demo import build_demo_map, generate_dataset  # noqa: E402
from index_builder.evaluate import evaluate  # noqa: E402
from services.common.datasets import load_dataset  # noqa: E402
from services.common.mapstore import MapArtifact  # noqa: E402

FIXTURES = ("corridor", "nordland", "town")


def built_map(name: str, shared: Path, workdir: Path, town_queries: int):
    """(the maps folder, the built map, its geotagged queries, whether eval re-ranks)."""
    if name == "town":
        demo = workdir / "demo"
        artifact, _ = build_demo_map(demo, demo / "maps")
        query_root = workdir / f"town-queries-{town_queries}"
        _, _, queries = generate_dataset(query_root, queries=town_queries)
        if (query_root / "database.csv").read_bytes() != (demo / "database.csv").read_bytes():
            raise SystemExit(f"{query_root} holds another town than the map's {demo}: delete {workdir}")
        return demo / "maps", artifact, load_dataset(queries), True
    options, rerank = fixture_build(name)
    maps = workdir / "maps"
    built = build_map(shared / name / "database", maps, name, options)
    artifact = MapArtifact.open(maps, name, built.manifest.version)
    return maps, artifact, load_dataset(shared / name / "queries"), rerank


def stage_rows(report: dict) -> dict:
    """Per stage: the figures this benchmark compares."""
    return {
        stage: {
            "n": r["n"],
            "mean_confidence": r["mean_confidence"],
            "fraction_right": r["fraction_right"],
            "gap": r["gap"],
            "promise_held": r["accuracy"]["holds"],
        }
        for stage, r in report["reliability"]["stages"].items()
    }


def summarize(folds: list[dict]) -> list[dict]:
    """Per (k, stage): the gaps over the seeds, build-only and re-fitted, on the same held-out queries."""
    rows = []
    for k in sorted({f["k"] for f in folds}):
        at_k = [f for f in folds if f["k"] == k]
        for stage in at_k[0]["build"]:
            build = [f["build"][stage] for f in at_k if stage in f["build"]]
            fitted = [f["calibrated"][stage] for f in at_k if stage in f["calibrated"]]
            rows.append(
                {
                    "k": k,
                    "stage": stage,
                    "folds": len(build),
                    "judged_per_fold": [b["n"] for b in build],
                    "right": [round(b["fraction_right"], 3) for b in build],
                    "build_confidence": [round(b["mean_confidence"], 3) for b in build],
                    "build_gap": [round(b["gap"], 3) for b in build],
                    "calibrated_confidence": [round(c["mean_confidence"], 3) for c in fitted],
                    "calibrated_gap": [round(c["gap"], 3) for c in fitted],
                    "build_promise_held": sum(b["promise_held"] for b in build),
                    "calibrated_promise_held": sum(c["promise_held"] for c in fitted),
                }
            )
    return rows


def print_summary(name: str, rows: list[dict]) -> None:
    print(f"\n{name}: gap |mean confidence - share right| on the queries not fitted on, one value per seed")
    print("| k | stage | judged | right | build: conf, gap | calibrate: conf, gap | promise held build / calibrate |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['k']} | {r['stage']} | {r['judged_per_fold'][0]} | {' '.join(f'{x:.2f}' for x in r['right'])} | "
            + " ".join(f"{c:.2f}/{g:.2f}" for c, g in zip(r["build_confidence"], r["build_gap"]))
            + " | "
            + " ".join(f"{c:.2f}/{g:.2f}" for c, g in zip(r["calibrated_confidence"], r["calibrated_gap"]))
            + f" | {r['build_promise_held']}/{r['folds']} vs {r['calibrated_promise_held']}/{r['folds']} |",
            flush=True,
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/vloc-bench-calibrate-queries"))
    parser.add_argument("--fixtures", nargs="+", choices=FIXTURES, default=list(FIXTURES))
    parser.add_argument("--k", type=int, nargs="+", default=[10, 30], help="geotagged queries each fold fits on")
    parser.add_argument("--seeds", type=int, default=3, help="folds per k, each a different random draw")
    parser.add_argument("--town-queries", type=int, default=96, help="query photos to render for the town")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    args.workdir.mkdir(parents=True, exist_ok=True)
    results = []
    for name in args.fixtures:
        timings: dict[str, dict] = {}
        maps, built, queries, rerank = timed(
            f"{name}: build", timings, lambda: built_map(name, args.shared, args.workdir, args.town_queries)
        )
        folds = []
        for k in args.k:
            for seed in range(args.seeds):
                rows = np.random.default_rng(seed).permutation(len(queries))
                fit, judged = queries.subset(rows[:k]), queries.subset(np.sort(rows[k:]))
                fitted = timed(
                    f"{name}: calibrate on {k} (seed {seed})",
                    timings,
                    lambda: calibrate_map(maps, built.name, fit, version=built.version, progress=False, publish=False),
                )
                reports = timed(
                    f"{name}: evaluate both on the other {len(judged)} (seed {seed})",
                    timings,
                    lambda: [
                        evaluate(artifact, judged, progress=False, rerank=rerank)
                        for artifact in (built, fitted.artifact)
                    ],
                )
                folds.append(
                    {
                        "k": k,
                        "seed": seed,
                        "fit_queries": [fit.records[i].path for i in range(len(fit))],
                        "build": stage_rows(reports[0]),
                        "calibrated": stage_rows(reports[1]),
                    }
                )
        summary = summarize(folds)
        print_summary(name, summary)
        results.append(
            {"fixture": name, "queries": len(queries), "timings": timings, "summary": summary, "folds": folds}
        )
    write_report(results, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
