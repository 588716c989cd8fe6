"""The sequence track's promise on a real traversal: the share of frames within the accuracy the
track states against the confidence it states, with the server's tracker.

Each query is localized once, in process, until retrieve (the server's candidates, scores and
stage confidence); the tracker then replays the frames in order, with or without odometry, and
optionally with a jump (a kidnapped robot: frames a..b skipped, odometry unaware). The truth is
each query's own coordinates (haversine on the file names' lat/lon).

    .venv/bin/python benchmarks/bench_track.py --maps-dir MAPS --map corridor \\
        --queries ../shared/data/corridor/queries --jump 60:90 --out docs/bench/track_corridor.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common.datasets import load_dataset  # noqa: E402
from services.common.geo import haversine_m  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.common.registry import MapRegistry  # noqa: E402
from services.common.sequences import DatabaseRuns  # noqa: E402
from services.contracts.options import LocalizeOptions  # noqa: E402
from services.contracts.stages import Stage  # noqa: E402
from services.embedded import in_process_cascade  # noqa: E402
from services.sequence.tracker import Tracker, TrackerConfig  # noqa: E402


def localize_all(registry: MapRegistry, name: str, queries: Path, frames: int | None) -> tuple[list[dict], str]:
    cascade = in_process_cascade(registry)
    dataset = load_dataset(queries)
    records = sorted(dataset.records, key=lambda r: r.path)[:frames]
    out, version = [], None
    for k, record in enumerate(records):
        result = cascade.localize(
            read_image_file(dataset.root / record.path), LocalizeOptions(map=name, until="retrieve"), f"q{k}"
        )
        version = result.map.version
        retrieve = [s.confidence for s in result.stages if s.stage == Stage.RETRIEVE]
        out.append(
            {
                "lat": record.lat,
                "lon": record.lon,
                "ids": [c.image_id for c in result.candidates],
                "scores": [c.score for c in result.candidates],
                "retrieve_confidence": retrieve[0] if retrieve else 0.0,
            }
        )
    return out, version


def replay(registry, name, version, frames: list[dict], order: list[int], odometry: float | None):
    artifact = registry.get(name, version)
    runs = DatabaseRuns.load(artifact.path(artifact.manifest.sequences.RUNS_FILE))
    table = artifact.images
    radius = artifact.manifest.retrieval_radius_m
    tracker = Tracker(runs, table.east, table.north, TrackerConfig(radius_m=radius, relocalize_m=3 * radius))
    rows = []
    for k, i in enumerate(order):
        f = frames[i]
        estimate = tracker.step(f["ids"], f["scores"], odometry if k else None)
        j = estimate.image_id
        error = float(haversine_m(f["lat"], f["lon"], float(table.lat[j]), float(table.lon[j])))
        rows.append(
            {
                "k": k,
                "error_m": error,
                "accuracy_m": estimate.accuracy_m,
                "confidence": estimate.confidence,
                "relocalized": estimate.relocalized,
            }
        )
    return rows


def summarize(rows: list[dict], first: int) -> dict:
    r = [x for x in rows if x["k"] >= first]
    held = [x["error_m"] <= x["accuracy_m"] for x in r]
    confidence = [x["confidence"] for x in r]
    return {
        "frames": len(r),
        "held": int(sum(held)),
        "held_share": float(np.mean(held)),
        "mean_confidence": float(np.mean(confidence)),
        "gap": float(abs(np.mean(held) - np.mean(confidence))),
        "relocalized_at": [x["k"] for x in rows if x["relocalized"]],
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", required=True)
    parser.add_argument("--queries", type=Path, required=True, help="the traversal's query frames (VPR names)")
    parser.add_argument("--frames", type=int, help="the first N query frames (default: all)")
    parser.add_argument("--odometry", type=float, default=None, help="metres between frames, sent with each")
    parser.add_argument("--every", type=int, default=1, help="every Nth frame (a faster robot)")
    parser.add_argument("--jump", help="a:b, frames a..b-1 skipped (the kidnapped robot)")
    parser.add_argument("--skip-first", type=int, default=5, help="frames left out of the summary (the start)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    registry = MapRegistry(args.maps_dir)
    frames, version = localize_all(registry, args.map, args.queries, args.frames)
    order = list(range(0, len(frames), args.every))
    if args.jump:
        a, b = map(int, args.jump.split(":"))
        order = [i for i in order if not a <= i < b]
    rows = replay(registry, args.map, version, frames, order, args.odometry)
    summary = summarize(rows, args.skip_first)
    single = float(np.mean([frames[i]["retrieve_confidence"] for i in order[args.skip_first :]]))
    print(
        f"track: {summary['held']}/{summary['frames']} within the stated accuracy ({summary['held_share']:.3f}) "
        f"at a mean confidence of {summary['mean_confidence']:.3f} (gap {summary['gap']:.3f}); relocalized at "
        f"frames {summary['relocalized_at'][:8]}; the frames' own retrieval confidence {single:.3f}"
    )
    report = {
        "map": f"{args.map}/{version}",
        "args": {k: str(v) for k, v in vars(args).items()},
        "track": summary,
        "mean_retrieve_confidence": single,
        "rows": rows,
    }
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
