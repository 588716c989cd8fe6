"""Per-stage reliability on the demo town: are its confidences the share of right answers, and do
its stated radii hold as often as they say?

1. builds the demo town's map exactly as ``vloc demo`` does (``index_builder.demo.build_demo_map``:
   the same database renders, D&C, XFeat re-ranking, the scene and its refine calibration, the
   depth-lifted SfM model) into ``WORKDIR/demo`` (kept: a second run reuses it);
2. renders ``--queries`` query photos by the demo generator's rule (poses 0.5-2 m from distinct
   database views, turned by up to 12 degrees) into ``WORKDIR/queries-N``, checking the town
   and database written beside them are the map's own; ``--zoom Z``: each query cropped to its
   central 1/Z and resized back, as a camera of Z times the map's focal length would have taken
   it (the control for PnP's database-camera hypothesis: a query from another camera);
3. runs ``vloc eval``'s :func:`index_builder.evaluate.evaluate` with the re-ranking and refine
   stages, the build's calibration only, and prints the per-stage table of
   :mod:`index_builder.eval_reliability` (n, mean confidence, fraction right with its 95 % Wilson
   interval, gap, ECE, radius held against promised), the refine answers per method, and every
   answer farther from the truth than it states at confidence >= 0.5.

    .venv/bin/python benchmarks/bench_calibration_town.py --queries 48 \\
        --out docs/bench/calibration_town.json --png docs/calibration/town.png
"""

from __future__ import annotations

import argparse
import logging
import resource
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# first: it picks the OpenBLAS kernels for this CPU, as `vloc` does, before FAISS loads its own
import index_builder.cli  # noqa: E402,F401

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_preprocess import write_report  # noqa: E402

from index_builder.demo import build_demo_map, generate_dataset  # noqa: E402
from index_builder.eval_reliability import format_reliability, stage_reliability  # noqa: E402
from index_builder.evaluate import evaluate  # noqa: E402
from services.common.images import encode_jpeg, read_image_file  # noqa: E402
from services.gateway.cascade import LOW_CONFIDENCE  # noqa: E402

DEFAULT_QUERIES = 48


def cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def timed(label: str, timings: dict, run):
    wall, cpu = time.perf_counter(), cpu_s()
    value = run()
    timings[label] = {"wall_s": round(time.perf_counter() - wall, 1), "cpu_s": round(cpu_s() - cpu, 1)}
    print(f"{label}: {timings[label]['wall_s']} s wall, {timings[label]['cpu_s']} s CPU", flush=True)
    return value


def refine_by_method(answers: list[dict]) -> dict:
    """The refine stage's answers per method: how far off, what they stated, how often it held."""
    methods: dict[str, dict] = {}
    for a in answers:
        if a["stage"] != "refine":
            continue
        m = methods.setdefault(a["refine_method"], {"error_m": [], "accuracy_m": [], "confidence": []})
        for key in m:
            m[key].append(a[key])
    summary = {}
    for method, m in methods.items():
        error, radius = np.array(m["error_m"]), np.array(m["accuracy_m"])
        summary[method] = {
            "n": len(error),
            "error_m_median": float(np.median(error)),
            "error_m_max": float(error.max()),
            "accuracy_m_median": float(np.median(radius)),
            "accuracy_m_range": [float(radius.min()), float(radius.max())],
            "mean_confidence": float(np.mean(m["confidence"])),
            "radius_held": int((error <= radius).sum()),
        }
    return summary


def zoomed(queries: Path, out: Path, zoom: float) -> Path:
    """The query folder as a camera of ``zoom`` times the focal length took it: each photo's
    central 1/zoom, resized back to its size (same centre and orientation, so the same truth)."""
    out.mkdir(exist_ok=True)
    for path in sorted(queries.glob("*.jpg")):
        rgb = read_image_file(path)
        height, width = rgb.shape[:2]
        crop_h, crop_w = round(height / zoom), round(width / zoom)
        top, left = (height - crop_h) // 2, (width - crop_w) // 2
        crop = rgb[top : top + crop_h, left : left + crop_w]
        (out / path.name).write_bytes(encode_jpeg(cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA), 92))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/vloc-bench-calibration-town"))
    parser.add_argument("--queries", type=int, default=DEFAULT_QUERIES, help="query photos to render and evaluate")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    parser.add_argument("--png", type=Path, help="copy the reliability diagrams here")
    parser.add_argument(
        "--zoom", type=float, default=1.0, help="take the queries with a camera of this times the map's focal length"
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    timings: dict[str, dict] = {}
    demo = args.workdir / "demo"
    artifact, _ = timed("demo map (reused when built)", timings, lambda: build_demo_map(demo, demo / "maps"))
    query_root = args.workdir / f"queries-{args.queries}"
    _, _, queries = timed("queries", timings, lambda: generate_dataset(query_root, queries=args.queries))
    if (query_root / "database.csv").read_bytes() != (demo / "database.csv").read_bytes():
        raise SystemExit(f"{query_root} holds another town than the map's {demo}: delete {args.workdir}")
    if args.zoom != 1.0:
        queries = zoomed(queries, query_root / f"queries-zoom-{args.zoom:g}", args.zoom)
    report = timed(
        "evaluate (until classify, retrieve, rerank, refine)",
        timings,
        lambda: evaluate(artifact, queries, out_dir=args.workdir / "eval", progress=False, rerank=True, refine=True),
    )
    reliability = report["reliability"]
    # the stages judge only the answers they made; a client asking until refine also gets the
    # re-ranking's answers that PnP refused (their confidence revised), so those are scored too
    answers = [a for a in report["per_query"] if a["stage"]]
    reliability["stages"]["answer until refine (any stage)"] = stage_reliability(
        [a["confidence"] for a in answers],
        [a["error_m"] for a in answers],
        [a["accuracy_m"] for a in answers],
        reliability["threshold_m"],
    )
    print("\n" + format_reliability(reliability))
    methods = refine_by_method(report["per_query"])
    print("\nrefine answers by method:")
    for method, m in methods.items():
        print(
            f"  {method}: {m['n']} answers, error median {m['error_m_median']:.3f} m (max {m['error_m_max']:.3f}),"
            f" stated {m['accuracy_m_median']:.3f} m median ({m['accuracy_m_range'][0]:.3f}-"
            f"{m['accuracy_m_range'][1]:.3f}) at {m['mean_confidence']:.2f}, held {m['radius_held']}/{m['n']}"
        )
    # the answers the issue forbids: off by more than they state while saying they are likely right
    overstated = [
        {k: a[k] for k in ("query", "stage", "refine_method", "error_m", "accuracy_m", "confidence")}
        for a in report["per_query"]
        if a["stage"] and a["error_m"] > a["accuracy_m"] and a["confidence"] >= LOW_CONFIDENCE
    ]
    print(f"\nanswers (until refine) off by more than they state at confidence >= {LOW_CONFIDENCE}: {len(overstated)}")
    for a in overstated:
        print(f"  {a}")
    if args.png:
        args.png.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(report["files"]["reliability_png"], args.png)
    write_report(
        [
            {
                "map": report["map"],
                "queries": report["queries"],
                "timings": timings,
                "reliability": reliability,
                "refine_by_method": methods,
                "overstated_confident_answers": overstated,
                "answers_until_refine": [
                    {
                        k: a[k]
                        for k in ("query", "status", "stage", "refine_method", "error_m", "accuracy_m", "confidence")
                    }
                    for a in report["per_query"]
                ],
            }
        ],
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
