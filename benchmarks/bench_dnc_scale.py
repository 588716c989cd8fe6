"""Scale benchmark: exhaustive Flat vs IVF-PQ (+ exact re-score) vs Divide&Classify restricted
retrieval, on geographically structured synthetic descriptors.

The map is a street grid (blocks of ``--block-m``) with a place every ``--place-spacing-m`` along
the streets and ``--views`` database images per place. A place's descriptor is a smooth random
field over the plane (random Fourier features: neighbouring places look alike) plus a per-place
offset; each view adds isotropic noise and a nuisance in a few map-wide directions (light,
season). A fraction ``--distractors`` of the database images sit at real places but look like a
random other place (repeated facades, chains): they are what makes exhaustive retrieval fail and
what restricting the search to the predicted cells removes. Queries are views of random places
with more noise.

Every method answers single queries (batch 1), as a server does; latency is per query.
Memory per image counts what a server must hold in RAM. Run ``--help`` for the options.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import faiss
import numpy as np
import torch
import utm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from index_builder.build import DEFAULT_TOP_CELLS  # noqa: E402
from services.index.cells import assign_cells, centre_distances_m, localization_recall  # noqa: E402
from services.index.dnc import DnCConfig, build_prototype_index  # noqa: E402
from services.index.dnc_train import train_dnc  # noqa: E402
from services.index.restricted import CellRestrictedIndex  # noqa: E402

ZONE, LETTER = 10, "S"  # San Francisco's zone, as in SF-XL
ORIGIN_EAST, ORIGIN_NORTH = 540_000.0, 4_170_000.0
RADIUS_M = 25.0


class StructuredCity:
    def __init__(
        self,
        n_database: int,
        dim: int,
        views: int,
        place_spacing_m: float,
        block_m: float,
        distractors: float,
        seed: int,
    ):
        self.rng = np.random.default_rng(seed)
        self.dim, self.views, self.distractors = dim, views, distractors
        n_places = math.ceil(n_database / views)
        # streets in both directions every block_m over a square city of street length n_places*spacing
        # 10% spare: places where two streets cross are counted once
        side_m = 1.1 * math.sqrt(n_places * place_spacing_m * block_m / 2)
        steps = np.arange(0, side_m, place_spacing_m)
        lines = np.arange(0, side_m, block_m)
        horizontal = np.stack(np.meshgrid(steps, lines), -1).reshape(-1, 2)
        vertical = horizontal[:, ::-1]
        places = np.unique(np.round(np.concatenate([horizontal, vertical]), 3), axis=0)
        if len(places) < n_places:
            raise ValueError(f"street grid holds {len(places)} places, {n_places} needed")
        self.places = places[self.rng.permutation(len(places))[:n_places]]
        self.side_m = side_m
        n_features = 64
        freqs = self.rng.normal(0, 1 / 150.0, (n_features, 2))  # wavelengths of hundreds of metres
        phases = self.rng.uniform(0, 2 * np.pi, n_features)
        mixing = self.rng.standard_normal((n_features, dim)).astype(np.float32) / math.sqrt(n_features / 2)
        smooth = np.cos(self.places @ freqs.T + phases).astype(np.float32) @ mixing
        self.centres = smooth + 1.0 * self.rng.standard_normal((len(self.places), dim), dtype=np.float32)
        self.nuisance = np.linalg.qr(self.rng.standard_normal((dim, 8)))[0].T.astype(np.float32)
        self.n_database = n_database

    def _views(self, place: np.ndarray, look_like: np.ndarray, noise: float) -> dict:
        east = ORIGIN_EAST + self.places[place, 0] + self.rng.uniform(-2, 2, len(place))
        north = ORIGIN_NORTH + self.places[place, 1] + self.rng.uniform(-2, 2, len(place))
        x = np.empty((len(place), self.dim), dtype=np.float32)
        for start in range(0, len(place), 65536):  # chunks keep the temporaries small at 1M
            rows = slice(start, start + 65536)
            chunk = self.centres[look_like[rows]] + noise * self.rng.standard_normal(
                (len(look_like[rows]), self.dim), dtype=np.float32
            )
            chunk += 3.0 * self.rng.standard_normal((len(chunk), len(self.nuisance)), dtype=np.float32) @ self.nuisance
            x[rows] = chunk / np.linalg.norm(chunk, axis=1, keepdims=True)
        lat, lon = utm.to_latlon(east, north, ZONE, LETTER)
        return {"x": x, "east": east, "north": north, "lat": lat, "lon": lon}

    def database(self) -> dict:
        place = np.repeat(np.arange(len(self.places)), self.views)[: self.n_database]
        look_like = place.copy()
        fake = self.rng.random(len(place)) < self.distractors
        look_like[fake] = self.rng.integers(0, len(self.places), int(fake.sum()))
        return self._views(place, look_like, noise=1.2)

    def queries(self, n: int) -> dict:
        place = self.rng.integers(0, len(self.places), n)
        return self._views(place, place, noise=1.5)


def percentiles_ms(seconds: list[float]) -> tuple[float, float]:
    ms = np.asarray(seconds) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


def recall_at_1(db: dict, q: dict, ids: np.ndarray) -> float:
    ok = ids >= 0
    d = np.full(len(ids), np.inf)
    d[ok] = np.hypot(db["east"][ids[ok]] - q["east"][ok], db["north"][ids[ok]] - q["north"][ok])
    return float((d <= RADIUS_M).mean())


def time_single_queries(fn, queries: np.ndarray) -> tuple[list[float], np.ndarray]:
    fn(queries[:1])  # warm-up
    times, ids = [], []
    for row in queries:
        start = time.perf_counter()
        ids.append(fn(row[None]))
        times.append(time.perf_counter() - start)
    return times, np.array(ids)


def run_size(n: int, args) -> list[dict]:
    rows = []
    t0 = time.perf_counter()
    city = StructuredCity(n, args.dim, args.views, args.place_spacing_m, args.block_m, args.distractors, args.seed)
    db, q = city.database(), city.queries(args.queries)
    print(f"[{n}] generated in {time.perf_counter() - t0:.1f} s; city {city.side_m:.0f} m square", flush=True)

    def add(method, build_s, train_s, times, r1, lr1, bytes_per_image, **extra):
        p50, p95 = percentiles_ms(times)
        rows.append(
            {
                "database": n,
                "method": method,
                "p50_ms": p50,
                "p95_ms": p95,
                "R@1": r1,
                "LR@1": lr1,
                "bytes_per_image": bytes_per_image,
                "build_s": build_s,
                "train_s": train_s,
                "queries_timed": len(times),
                **extra,
            }
        )
        print(f"[{n}] {method}: p50 {p50:.2f} ms p95 {p95:.2f} ms R@1 {r1:.3f}", flush=True)

    # exhaustive
    start = time.perf_counter()
    flat = faiss.IndexFlatIP(args.dim)
    flat.add(db["x"])
    flat_build = time.perf_counter() - start
    flat_q = q["x"][: args.flat_queries]
    times, ids = time_single_queries(lambda x: flat.search(x, 1)[1][0, 0], flat_q)
    add(
        "Flat (exhaustive)",
        flat_build,
        0.0,
        times,
        recall_at_1(db, {k: v[: len(flat_q)] for k, v in q.items()}, ids),
        None,
        args.dim * 4,
    )
    del flat

    # IVF-PQ with exact re-score of its shortlist from the float vectors
    nlist = int(4 * math.sqrt(n))
    start = time.perf_counter()
    ivfpq = faiss.index_factory(args.dim, f"IVF{nlist},PQ{args.pq_m}", faiss.METRIC_INNER_PRODUCT)
    sample = db["x"][np.random.default_rng(0).choice(n, min(n, max(40 * nlist, 50_000)), replace=False)]
    ivfpq.train(sample)
    train_pq = time.perf_counter() - start
    ivfpq.add(db["x"])
    build_pq = time.perf_counter() - start - train_pq
    ivfpq.nprobe = args.nprobe

    def ivfpq_rescored(x):
        shortlist = ivfpq.search(x, args.rescore)[1][0]
        shortlist = shortlist[shortlist >= 0]
        return shortlist[np.argmax(db["x"][shortlist] @ x[0])]

    times, ids = time_single_queries(ivfpq_rescored, q["x"])
    add(
        f"IVF{nlist},PQ{args.pq_m} nprobe {args.nprobe} + exact re-score of {args.rescore}",
        build_pq,
        train_pq,
        times,
        recall_at_1(db, q, ids),
        None,
        args.pq_m + 8,
        note="re-score reads float vectors: memory-mapped from disk, not counted",
    )
    del ivfpq

    # Divide&Classify: AAMC heads + IVF whose lists are the cells
    config = DnCConfig(epochs=args.epochs, max_train_images_per_cell=args.train_cap, seed=args.seed)
    zone, letter = np.full(n, ZONE), np.full(n, LETTER)
    start = time.perf_counter()
    model = train_dnc(db["x"], db["east"], db["north"], zone, letter, db["lat"], db["lon"], config)
    train_dnc_s = time.perf_counter() - start
    start = time.perf_counter()
    assignment = assign_cells(db["east"], db["north"], zone, letter, config.cell_size_m, config.group_side)
    trained = np.zeros(len(assignment.table), bool)
    trained[model.class_cell] = True
    restricted = CellRestrictedIndex.build(db["x"], assignment, trained)
    build_restricted = time.perf_counter() - start
    start = time.perf_counter()
    # the same lists holding PQ codes; the float vectors for the re-score would be memory-mapped
    pq_codec = f"PQ{args.pq_m}"
    pq_restricted = CellRestrictedIndex.build(db["x"], assignment, trained, codec=pq_codec, rescore=args.cell_rescore)
    build_pq_restricted = time.perf_counter() - start
    heads_bytes = model.weights.nbytes + model.class_cell.nbytes + faiss.serialize_index(model.prototypes).nbytes
    qz, ql = np.full(len(q["x"]), ZONE), np.full(len(q["x"]), LETTER)
    # the same heads ranked by a dense product with every prototype: what the HNSW replaces
    dense = dataclasses.replace(
        model,
        config=dataclasses.replace(model.config, prototype_index="Flat", prototype_search=""),
        prototypes=build_prototype_index(model.weights, model.bias, "Flat", ""),
    )
    runs = [(top_n, model, restricted, build_restricted, "") for top_n in args.top_n] + [
        (DEFAULT_TOP_CELLS, dense, restricted, build_restricted, ", dense cell ranking"),
        (
            DEFAULT_TOP_CELLS,
            model,
            pq_restricted,
            build_pq_restricted,
            f", {pq_codec} cell lists + exact re-score of {args.cell_rescore}",
        ),
    ]
    for top_n, heads, index, build_s, label in runs:
        top_n = min(top_n, len(heads.class_cell))
        cls_times, top_cells = time_single_queries(lambda x: heads.predict(x, top_n).cells[0], q["x"])
        lr = localization_recall(
            centre_distances_m(heads.cells, top_cells, q["east"], q["north"], qz, ql, q["lat"], q["lon"]), (1, top_n)
        )
        times, ids = time_single_queries(lambda x: index.search(x, heads.predict(x, top_n).cells, 1)[1][0, 0], q["x"])
        add(
            f"D&C top-{top_n} cells + restricted retrieval{label}",
            build_s,
            train_dnc_s,
            times,
            recall_at_1(db, q, ids),
            lr[1],
            (index.memory_bytes() + heads_bytes) / n,
            classify_p50_ms=percentiles_ms(cls_times)[0],
            **{f"LR@{top_n}": lr[top_n]},
            cells=len(heads.cells),
            trained_cells=len(heads.class_cell),
            train_images=heads.report["train_images"],
            prototype_index=heads.config.prototype_index,
            hnsw_build_s=model.report["prototype_index_seconds"],
            cell_lists=index.codec,
        )
    del restricted, pq_restricted, model
    return rows


def markdown(rows: list[dict]) -> str:
    head = "| database | method | p50 ms | p95 ms | R@1 | LR@1 | B/image | build s | train s |\n|---|---|---|---|---|---|---|---|---|"
    lines = [head]
    for r in rows:
        lr = "" if r["LR@1"] is None else f"{r['LR@1']:.3f}"
        lines.append(
            f"| {r['database']:,} | {r['method']} | {r['p50_ms']:.2f} | {r['p95_ms']:.2f} | {r['R@1']:.3f} | {lr} | "
            f"{r['bytes_per_image']:.0f} | {r['build_s']:.1f} | {r['train_s']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000], help="database sizes")
    parser.add_argument("--dim", type=int, default=512)
    parser.add_argument("--queries", type=int, default=300, help="queries timed per method (D&C, IVF-PQ)")
    parser.add_argument("--flat-queries", type=int, default=60, help="queries timed for exhaustive Flat (slow)")
    parser.add_argument("--top-n", type=int, nargs="+", default=[1, 10, 100, 1000], help="D&C cells searched")
    parser.add_argument("--views", type=int, default=12, help="database images per place")
    parser.add_argument("--place-spacing-m", type=float, default=5.0)
    parser.add_argument("--block-m", type=float, default=100.0)
    parser.add_argument("--distractors", type=float, default=0.1, help="fraction of look-alike database images")
    parser.add_argument("--pq-m", type=int, default=64, help="PQ sub-quantizers (bytes per code)")
    parser.add_argument("--nprobe", type=int, default=16)
    parser.add_argument("--rescore", type=int, default=200, help="IVF-PQ shortlist re-scored exactly")
    parser.add_argument("--cell-rescore", type=int, default=100, help="PQ-coded cell lists: codes re-scored exactly")
    parser.add_argument("--epochs", type=int, default=DnCConfig.epochs)
    parser.add_argument(
        "--train-cap",
        type=int,
        default=8,
        help="AAMC training subsample: at most this many images per cell (bounds CPU time)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=Path("bench_dnc_scale.json"))
    args = parser.parse_args(argv)

    faiss.omp_set_num_threads(os.cpu_count() or 1)
    torch.set_num_threads(os.cpu_count() or 1)
    rows = []
    for n in args.sizes:
        rows += run_size(n, args)
    largest = [r for r in rows if r["database"] == max(args.sizes)]
    estimate = {r["method"]: r["bytes_per_image"] * 10_000_000 / 2**30 for r in largest}
    result = {
        "command": " ".join([sys.executable, *sys.argv]),
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
            "faiss": faiss.__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "rows": rows,
        "estimate_10M_GiB": estimate,
    }
    args.json.write_text(json.dumps(result, indent=2))
    print(markdown(rows))
    print("\nestimated RAM at 10M images (GiB):", {k: round(v, 1) for k, v in estimate.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
