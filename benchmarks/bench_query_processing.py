"""Query pre/post-processing (docs/query_processing.md): R@1/5/10 and milliseconds per query of
every option of the retrieve stage, on the real fixtures, as ``vloc eval --query-processing``
measures them (the cascade in-process, until retrieve, one request per query).

Builds each fixture's map with the default model where ``--maps-dir`` has none, then evaluates
every option on the same queries in one run. Nordland is winter queries against the summer map
(every ``--nordland-step``-th of the 1800 winter frames; the ground truth is the fixtures'
coordinates, the 25 m rule, independent of the code measured).

    nice -n 5 .venv/bin/python benchmarks/bench_query_processing.py --data ../shared/data \\
        --maps-dir /tmp/qp/maps --out docs/bench/query_processing.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from index_builder.build import BuildOptions, build_map  # noqa: E402
from index_builder.evaluate import evaluate, format_processing  # noqa: E402
from services.common.mapstore import MapArtifact  # noqa: E402
from services.contracts.query_processing import QueryProcessing  # noqa: E402


def nordland_queries(data: Path, step: int, folder: Path) -> Path:
    """A CSV of every ``step``-th winter frame (their coordinates from their names)."""
    folder.mkdir(parents=True, exist_ok=True)
    rows = ["path,lat,lon"]
    for name in sorted(p.name for p in (data / "nordland" / "queries").iterdir())[::step]:
        fields = name.split("@")
        rows.append(f"{data.resolve() / 'nordland' / 'queries' / name},{fields[5]},{fields[6]}")
    csv = folder / f"nordland_every_{step}.csv"
    csv.write_text("\n".join(rows) + "\n")
    return csv


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--maps-dir", type=Path, required=True)
    ap.add_argument("--fixtures", nargs="+", default=["corridor", "landmarks", "nordland"])
    ap.add_argument("--nordland-step", type=int, default=6)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    report = json.loads(args.out.read_text()) if args.out and args.out.exists() else {}
    for fixture in args.fixtures:
        if not (args.maps_dir / fixture / "CURRENT").exists():
            build_map(args.data / fixture / "database", args.maps_dir, fixture, BuildOptions(progress=False))
        artifact = MapArtifact.open(args.maps_dir, fixture)
        queries = (
            nordland_queries(args.data, args.nordland_step, args.maps_dir / "queries")
            if fixture == "nordland"
            else args.data / fixture / "queries"
        )
        start = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        result = evaluate(artifact, queries, progress=False, query_processing=list(QueryProcessing))
        print(f"{fixture}:{format_processing(result)}", flush=True)
        report[fixture] = {
            "queries": result["queries"],
            "map": result["map"],
            "query_processing": result["query_processing"],
            "started_utc": start,
            "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "load_average": os.getloadavg(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        }
        if args.out:
            args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
