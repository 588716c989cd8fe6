"""Per-stage reliability on the real fixtures, with the build's calibration only: for each, build
the map as docs/calibration.md says, run ``vloc eval``'s :func:`index_builder.evaluate.evaluate`
on its geotagged queries and print the per-stage table of :mod:`index_builder.eval_reliability`
(n, mean confidence, fraction right with its 95 % Wilson interval, gap, ECE, radius held against
promised). The demo town has its own script (``bench_calibration_town.py``: it renders its
queries and runs refine). toy_sf's queries have no coordinates: its row is the confidences the
retrieve stage states on them (the issue: neither all 0 nor all 1).

Each fixture's build is the CLI's:

* corridor: ``vloc build corridor/database --dnc --dnc-config min_images=2 heldout_fraction=0.5
  --rerank xfeat-mnn``, ``vloc eval corridor/queries --rerank``
* landmarks: ``vloc build landmarks/database --dnc --dnc-config min_images=2
  heldout_fraction=0.25 --rerank sift``, ``vloc eval landmarks/queries --rerank``
* nordland: ``vloc build nordland/database --resize shorter_side:128``, ``vloc eval
  nordland/queries`` (1800 winter frames against the summer map)
* toy_sf: a CSV of its 17 photos 200 m apart on one line (our coordinates), ``vloc build``

    .venv/bin/python benchmarks/bench_reliability.py --out docs/bench/reliability.json \\
        --png-dir docs/calibration
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# first: it picks the OpenBLAS kernels for this CPU, as `vloc` does, before FAISS loads its own
import index_builder.cli  # noqa: E402,F401

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_calibration_town import timed  # noqa: E402
from bench_preprocess import write_report  # noqa: E402

from index_builder.build import BuildOptions, build_map  # noqa: E402
from index_builder.eval_reliability import format_reliability  # noqa: E402
from index_builder.evaluate import evaluate  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.common.mapstore import MapArtifact  # noqa: E402
from services.common.registry import MapRegistry  # noqa: E402
from services.contracts.options import LocalizeOptions  # noqa: E402
from services.contracts.stages import Stage  # noqa: E402
from services.descriptor.preprocessing import Preprocess  # noqa: E402
from services.embedded import in_process_stages  # noqa: E402
from services.gateway.cascade import Cascade  # noqa: E402
from services.index.dnc import DnCConfig  # noqa: E402
from services.rerank.config import get_preset  # noqa: E402

FIXTURES = ("corridor", "landmarks", "nordland", "toy_sf")


def fixture_build(name: str) -> tuple[BuildOptions, bool]:
    """(the build's options, whether eval re-ranks) for a fixture, as the module docstring's CLI."""
    if name == "corridor":
        return BuildOptions(
            progress=False, dnc=DnCConfig(min_images=2, heldout_fraction=0.5), rerank=get_preset("xfeat-mnn")
        ), True
    if name == "landmarks":
        return BuildOptions(
            progress=False, dnc=DnCConfig(min_images=2, heldout_fraction=0.25), rerank=get_preset("sift")
        ), True
    if name == "nordland":
        return BuildOptions(progress=False, preprocess=Preprocess(mode="shorter_side", size=128)), False
    return BuildOptions(progress=False), False


def toy_sf_csv(shared: Path, workdir: Path) -> Path:
    """toy_sf's 17 street photos, each its own place: 0.00227 deg of longitude (~200 m) apart."""
    names = sorted((shared / "toy_sf" / "database").glob("*.jpg"), key=lambda p: int(p.stem[2:]))
    csv = workdir / "toy_sf.csv"
    csv.write_text(
        "path,lat,lon\n" + "".join(f"{p},37.7749,{-122.4194 + k * 0.00227:.6f}\n" for k, p in enumerate(names))
    )
    return csv


def toy_sf_confidences(maps: Path, shared: Path) -> list[float]:
    registry = MapRegistry(maps)
    cascade = Cascade(registry, in_process_stages(registry))
    return [
        cascade.localize(
            read_image_file(q), LocalizeOptions(map="toy_sf", until=Stage.RETRIEVE, budget_ms=60_000)
        ).location.confidence
        for q in sorted((shared / "toy_sf" / "queries").glob("*.jpg"))
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/vloc-bench-reliability"))
    parser.add_argument("--fixtures", nargs="+", choices=FIXTURES, default=list(FIXTURES))
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    parser.add_argument("--png-dir", type=Path, help="copy each fixture's reliability diagram here as FIXTURE.png")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    maps = args.workdir / "maps"
    args.workdir.mkdir(parents=True, exist_ok=True)
    results = []
    for name in args.fixtures:
        timings: dict[str, dict] = {}
        options, rerank = fixture_build(name)
        source = toy_sf_csv(args.shared, args.workdir) if name == "toy_sf" else args.shared / name / "database"
        timed(f"{name}: build", timings, lambda: build_map(source, maps, name, options))
        if name == "toy_sf":
            confidences = timed(f"{name}: 5 queries", timings, lambda: toy_sf_confidences(maps, args.shared))
            print(f"toy_sf: retrieve confidences {[round(c, 3) for c in confidences]}\n", flush=True)
            results.append({"fixture": name, "timings": timings, "retrieve_confidences": confidences})
            continue
        report = timed(
            f"{name}: evaluate",
            timings,
            lambda: evaluate(
                MapArtifact.open(maps, name),
                args.shared / name / "queries",
                out_dir=args.workdir / f"eval-{name}",
                progress=False,
                rerank=rerank,
            ),
        )
        print(f"{name}: " + format_reliability(report["reliability"]) + "\n", flush=True)
        if args.png_dir:
            args.png_dir.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(report["files"]["reliability_png"], args.png_dir / f"{name}.png")
        results.append(
            {"fixture": name, "map": report["map"], "timings": timings, "reliability": report["reliability"]}
        )
    write_report(results, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
