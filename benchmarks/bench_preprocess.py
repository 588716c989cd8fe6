"""Which preprocessing rule: recall and time of the default descriptor when ``shorter_side:512``
may enlarge an image without bound (the old default) or at most ``max_upscale`` times.

For each fixture and rule: descriptors of the database and the queries with the builder's own
extractor (decode + preprocess + batched forward), exhaustive cosine search, R@1/5/10 at 25 m
with the counts, and the seconds per image. The ground truth is the fixtures' coordinates (the
25 m rule), independent of the code measured. Nordland is a contiguous stretch of ``--nordland``
frames of both seasons (its full 1800 + 1800 at the unbounded rule takes ~25 min on 2 cores).

    nice -n 5 .venv/bin/python benchmarks/bench_preprocess.py --data ../shared/data \\
        --out docs/bench/preprocess.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import cpu_identity  # noqa: E402

from index_builder.build import extract_dataset  # noqa: E402
from services.common.datasets import Dataset, load_dataset  # noqa: E402
from services.common.geo import distances_m  # noqa: E402
from services.descriptor.extractor import DescriptorExtractor  # noqa: E402
from services.descriptor.models import DEFAULT_MODEL, MODELS, build_model  # noqa: E402

THRESHOLD_M = 25.0
NS = (1, 5, 10)
RULES = {"unbounded (old)": None, "max_upscale 4": 4.0, "max_upscale 2": 2.0, "max_upscale 1": 1.0}


def recall(db: Dataset, queries: Dataset, db_desc: np.ndarray, q_desc: np.ndarray) -> dict:
    order = np.argsort(-(q_desc @ db_desc.T), axis=1)[:, : max(NS)]
    lat, lon = np.array([r.lat for r in db.records]), np.array([r.lon for r in db.records])
    east, north = np.array([r.east for r in db.records]), np.array([r.north for r in db.records])
    zone = np.array([r.zone for r in db.records])
    hits = np.array(
        [
            distances_m(q.lat, q.lon, q.east, q.north, q.zone, lat, lon, east, north, zone)[row] <= THRESHOLD_M
            for q, row in zip(queries.records, order)
        ]
    )
    return {f"R@{n}": {"hits": int(hits[:, :n].any(axis=1).sum()), "of": len(hits)} for n in NS}


def write_report(results: list[dict], out: Path | None) -> None:
    """The rows with the command, the machine, the load at the end and the time, as JSON at ``out``."""
    if not out:
        return
    report = {
        "command": " ".join(sys.argv),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "cpu": cpu_identity(),
        "load_average_at_end": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "results": results,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--nordland", type=int, default=300, help="frames of each Nordland season (a contiguous stretch)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    model, _ = build_model(DEFAULT_MODEL)
    base = MODELS[DEFAULT_MODEL].preprocess
    sets = {}
    for name in ("corridor", "landmarks", "nordland"):
        db, q = load_dataset(args.data / name / "database"), load_dataset(args.data / name / "queries")
        if name == "nordland":
            db.records, q.records = db.records[: args.nordland], q.records[: args.nordland]
        sets[name] = (db, q)

    results = []
    for name, (db, q) in sets.items():
        for rule, bound in RULES.items():
            extractor = DescriptorExtractor(model, replace(base, max_upscale=bound))
            start = time.perf_counter()
            db_desc = extract_dataset(db, extractor, progress=False)
            q_desc = extract_dataset(q, extractor, progress=False)
            seconds = time.perf_counter() - start
            first = extractor.preprocess.output_shape(*_shape(db))
            row = {
                "fixture": name,
                "rule": rule,
                "images": len(db) + len(q),
                "input_to_network": f"{_shape(db)[1]}x{_shape(db)[0]} -> {first[1]}x{first[0]}",
                "s_per_image": seconds / (len(db) + len(q)),
                **recall(db, q, db_desc, q_desc),
            }
            results.append(row)
            print(json.dumps(row), flush=True)
    write_report(results, args.out)


def _shape(dataset: Dataset) -> tuple[int, int]:
    from services.common.images import read_image_file

    return read_image_file(dataset.root / dataset.records[0].path).shape[:2]


if __name__ == "__main__":
    main()
