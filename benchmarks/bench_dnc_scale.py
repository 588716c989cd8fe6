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

Scenarios (``--scenarios``), so the look-alikes' effect can be told from the method's:

* ``look-alikes``: the distractors above (``--distractors``): they fool exhaustive search and,
  being a minority in their cell, not the classifier: restricting removes them by construction.
* ``none``: the control, no distractors.
* ``aliasing``: structured aliasing that fools the classifier too: ``--clustered`` of the places
  lie in clusters (all places within ``--cluster-radius-m`` of a centre) that copy the look of
  another cluster far away, query and database alike (a chain's identical blocks), and
  ``--near-duplicates`` of the places copy, with little change, the look of a place 30-60 m
  along their street (repeated facades).

Every method answers the same queries, single (batch 1, as a server does: latency per query)
and as one batch (the throughput FAISS gives when it parallelises over queries: total time /
queries). Flat single-query is timed twice: on FAISS's own path for a batch of 1 (one thread) and
through BLAS on all cores (``distance_compute_blas_threshold`` = 1). "server" is what the server
does with the D&C map: the build's per-map decision (held-out LR x reachable images >= 0.9) and,
per query, exhaustive Flat when the confidence is below the cascade's threshold, else the
top-N cells. Every R@1 comes with its count and a 95% Wilson interval. Memory per image counts
what a server must hold in RAM. Run ``--help`` for the options.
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

from index_builder.build import DEFAULT_TOP_CELLS, restriction_basis  # noqa: E402
from index_builder.eval_reliability import wilson_interval  # noqa: E402
from services.gateway.cascade import LOW_CONFIDENCE  # noqa: E402
from services.index.cells import assign_cells, centre_distances_m, localization_recall  # noqa: E402
from services.index.dnc import DnCConfig, build_prototype_index  # noqa: E402
from services.index.dnc_train import train_dnc  # noqa: E402
from services.index.restricted import CellRestrictedIndex  # noqa: E402

ZONE, LETTER = 10, "S"  # San Francisco's zone, as in SF-XL
ORIGIN_EAST, ORIGIN_NORTH = 540_000.0, 4_170_000.0
RADIUS_M = 25.0
SCENARIOS = ("look-alikes", "none", "aliasing")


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
        clustered: float = 0.0,
        cluster_radius_m: float = 30.0,
        near_duplicates: float = 0.0,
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
        self.aliased = np.zeros(len(self.places), bool)  # places whose look is another place's
        if clustered > 0:
            self._copy_clusters(clustered, cluster_radius_m, place_spacing_m)
        if near_duplicates > 0:
            self._near_duplicates(near_duplicates, place_spacing_m)

    def _copy_clusters(self, fraction: float, radius_m: float, spacing_m: float) -> None:
        """Clusters of places (within ``radius_m`` of a centre) take the look of the place at the
        same offset in a source cluster at least 10 radii away, until ``fraction`` of the places do."""
        copied, target = 0, fraction * len(self.places)
        while copied < target:
            source, copy = self.rng.integers(0, len(self.places), 2)
            if np.hypot(*(self.places[source] - self.places[copy])) < 10 * radius_m:
                continue
            near_copy = np.flatnonzero(np.hypot(*(self.places - self.places[copy]).T) <= radius_m)
            near_source = np.flatnonzero(np.hypot(*(self.places - self.places[source]).T) <= radius_m + spacing_m)
            near_copy = near_copy[~self.aliased[near_copy]]
            # the source place at the same offset from its centre (nearest one)
            wanted = self.places[near_copy] - self.places[copy] + self.places[source]
            gaps = np.hypot(*(wanted[:, None, :] - self.places[near_source][None]).transpose(2, 0, 1))
            self.centres[near_copy] = self.centres[near_source[gaps.argmin(axis=1)]]
            self.aliased[near_copy] = True
            self.aliased[near_source] = True  # the source looks like the copy as much
            copied += len(near_copy)

    def _near_duplicates(self, fraction: float, spacing_m: float) -> None:
        """``fraction`` of the places look almost like a place 30-60 m along their street."""
        index = {tuple(np.round(p, 3)): i for i, p in enumerate(self.places)}
        chosen = self.rng.permutation(len(self.places))[: int(fraction * len(self.places))]
        for place in chosen:
            steps = self.rng.integers(math.ceil(30 / spacing_m), int(60 / spacing_m) + 1)
            direction = [(1, 0), (-1, 0), (0, 1), (0, -1)][self.rng.integers(4)]
            other = index.get(tuple(np.round(self.places[place] + np.multiply(direction, steps * spacing_m), 3)))
            if other is None or other == place:
                continue
            self.centres[place] = self.centres[other] + 0.3 * self.rng.standard_normal(self.dim, dtype=np.float32)
            self.aliased[place] = True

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
        views = self._views(place, place, noise=1.5)
        views["aliased"] = self.aliased[place]
        return views


def percentiles_ms(seconds: list[float]) -> tuple[float, float]:
    ms = np.asarray(seconds) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


def hits_at_1(db: dict, q: dict, ids: np.ndarray) -> np.ndarray:
    """Per query: is the top-1 database image within RADIUS_M of it."""
    ok = ids >= 0
    d = np.full(len(ids), np.inf)
    d[ok] = np.hypot(db["east"][ids[ok]] - q["east"][ok], db["north"][ids[ok]] - q["north"][ok])
    return d <= RADIUS_M


def time_single_queries(fn, queries: np.ndarray) -> tuple[list[float], np.ndarray]:
    fn(queries[:1])  # warm-up
    times, ids = [], []
    for row in queries:
        start = time.perf_counter()
        ids.append(fn(row[None]))
        times.append(time.perf_counter() - start)
    return times, np.array(ids)


def time_batch(fn, queries: np.ndarray, repeats: int = 3) -> tuple[float, np.ndarray]:
    """Best of ``repeats`` for the whole batch in one call, in ms per query, and its answers."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        ids = fn(queries)
        best = min(best, time.perf_counter() - start)
    return 1e3 * best / len(queries), np.asarray(ids)


def run_size(n: int, scenario: str, args) -> list[dict]:
    rows = []
    t0 = time.perf_counter()
    aliasing = scenario == "aliasing"
    city = StructuredCity(
        n,
        args.dim,
        args.views,
        args.place_spacing_m,
        args.block_m,
        args.distractors if scenario == "look-alikes" else 0.0,
        args.seed,
        clustered=args.clustered if aliasing else 0.0,
        cluster_radius_m=args.cluster_radius_m,
        near_duplicates=args.near_duplicates if aliasing else 0.0,
    )
    db, q = city.database(), city.queries(args.queries)
    tag = f"[{scenario} {n}]"
    print(
        f"{tag} generated in {time.perf_counter() - t0:.1f} s; city {city.side_m:.0f} m square; "
        f"{q['aliased'].mean():.1%} of queries at aliased places",
        flush=True,
    )

    def add(method, build_s, train_s, times, ids, batched_ms, lr1, bytes_per_image, **extra):
        p50, p95 = percentiles_ms(times)
        hits = hits_at_1(db, q, ids)
        if "batched_ids" in extra:  # the batch must answer as the single queries do (ties aside)
            extra["batched_same_answer"] = float(np.mean(extra.pop("batched_ids") == ids))
        low, high = wilson_interval(int(hits.sum()), len(hits))
        rows.append(
            {
                "scenario": scenario,
                "database": n,
                "method": method,
                "p50_ms": p50,
                "p95_ms": p95,
                "batched_ms_per_query": batched_ms,
                "R@1": float(hits.mean()),
                "R@1_hits": int(hits.sum()),
                "R@1_ci95": [low, high],
                "R@1_aliased_queries": float(hits[q["aliased"]].mean()) if q["aliased"].any() else None,
                "LR@1": lr1,
                "bytes_per_image": bytes_per_image,
                "build_s": build_s,
                "train_s": train_s,
                "queries": len(times),
                **extra,
            }
        )
        print(
            f"{tag} {method}: p50 {p50:.2f} ms p95 {p95:.2f} ms R@1 {hits.mean():.3f} ({hits.sum()}/{len(hits)})",
            flush=True,
        )

    # exhaustive
    start = time.perf_counter()
    flat = faiss.IndexFlatIP(args.dim)
    flat.add(db["x"])
    flat_build = time.perf_counter() - start
    threshold = faiss.cvar.distance_compute_blas_threshold
    times, ids = time_single_queries(lambda x: flat.search(x, 1)[1][0, 0], q["x"])
    batched, batched_ids = time_batch(lambda x: flat.search(x, 1)[1][:, 0], q["x"])
    add(
        "Flat (exhaustive), FAISS path for 1 query (1 thread)",
        flat_build,
        0.0,
        times,
        ids,
        batched,
        None,
        args.dim * 4,
        batched_ids=batched_ids,
    )
    faiss.cvar.distance_compute_blas_threshold = 1  # single queries through BLAS: all cores
    times, blas_ids = time_single_queries(lambda x: flat.search(x, 1)[1][0, 0], q["x"])
    faiss.cvar.distance_compute_blas_threshold = threshold
    add(
        f"Flat (exhaustive), 1 query through BLAS ({os.cpu_count()} cores)",
        flat_build,
        0.0,
        times,
        blas_ids,
        batched,
        None,
        args.dim * 4,
        batched_ids=batched_ids,
    )

    if not args.skip_ivfpq:
        ivfpq_rows(db, q, n, args, add)
    dnc_rows(db, q, n, args, add, flat, tag)
    return rows


def ivfpq_rows(db: dict, q: dict, n: int, args, add) -> None:
    """IVF-PQ with exact re-score of its shortlist from the float vectors."""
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
        shortlists = ivfpq.search(x, args.rescore)[1]
        best = []
        for row, shortlist in zip(x, shortlists):
            shortlist = shortlist[shortlist >= 0]
            best.append(shortlist[np.argmax(db["x"][shortlist] @ row)])
        return np.array(best)

    times, ids = time_single_queries(lambda x: ivfpq_rescored(x)[0], q["x"])
    batched, batched_ids = time_batch(ivfpq_rescored, q["x"])
    add(
        f"IVF{nlist},PQ{args.pq_m} nprobe {args.nprobe} + exact re-score of {args.rescore}",
        build_pq,
        train_pq,
        times,
        ids,
        batched,
        None,
        args.pq_m + 8,
        batched_ids=batched_ids,
        note="re-score reads float vectors: memory-mapped from disk, not counted",
    )


def dnc_rows(db: dict, q: dict, n: int, args, add, flat, tag: str) -> None:
    """Divide&Classify: AAMC heads + IVF whose lists are the cells, and what the server does."""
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
    memory = {}
    for top_n, heads, index, build_s, label in runs:
        top_n = min(top_n, len(heads.class_cell))
        cls_times, top_cells = time_single_queries(lambda x: heads.predict(x, top_n).cells[0], q["x"])
        lr = localization_recall(
            centre_distances_m(heads.cells, top_cells, q["east"], q["north"], qz, ql, q["lat"], q["lon"]), (1, top_n)
        )
        times, ids = time_single_queries(lambda x: index.search(x, heads.predict(x, top_n).cells, 1)[1][0, 0], q["x"])
        batched, batched_ids = time_batch(lambda x: index.search(x, heads.predict(x, top_n).cells, 1)[1][:, 0], q["x"])
        memory[label] = (index.memory_bytes() + heads_bytes) / n
        add(
            f"D&C top-{top_n} cells + restricted retrieval{label}",
            build_s,
            train_dnc_s,
            times,
            ids,
            batched,
            lr[1],
            memory[label],
            batched_ids=batched_ids,
            classify_p50_ms=percentiles_ms(cls_times)[0],
            **{f"LR@{top_n}": lr[top_n]},
            cells=len(heads.cells),
            trained_cells=len(heads.class_cell),
            train_images=heads.report["train_images"],
            prototype_index=heads.config.prototype_index,
            hnsw_build_s=model.report["prototype_index_seconds"],
            cell_lists=index.codec,
        )

    # what the server does: the build's per-map decision, then per query the confidence threshold
    basis = restriction_basis(model.report["heldout_lr"], restricted.unreachable_images, n, DEFAULT_TOP_CELLS)

    def server(x):
        prediction = model.predict(x, DEFAULT_TOP_CELLS)
        if basis["restrict"] and prediction.confidence[0] >= LOW_CONFIDENCE:
            return restricted.search(x, prediction.cells, 1)[1][0, 0], False
        return flat.search(x, 1)[1][0, 0], True

    server(q["x"][:1])
    times, ids, fallback = [], [], []
    for row in q["x"]:
        start = time.perf_counter()
        answer, exhaustive = server(row[None])
        times.append(time.perf_counter() - start)
        ids.append(answer)
        fallback.append(exhaustive)
    fallback = np.array(fallback)
    add(
        f"server: D&C top-{DEFAULT_TOP_CELLS}, exhaustive Flat when confidence < {LOW_CONFIDENCE}",
        build_restricted,
        train_dnc_s,
        times,
        np.array(ids),
        None,
        None,
        memory[""] + args.dim * 4,
        exhaustive_fraction=float(fallback.mean()),
        exhaustive_queries=int(fallback.sum()),
        restrict_basis=basis,
        confident_p50_ms=percentiles_ms([t for t, f in zip(times, fallback) if not f])[0]
        if (~fallback).any()
        else None,
        note="RAM: the cell lists plus the Flat index the fallback searches",
    )
    print(
        f"{tag} server sent {fallback.sum()} of {len(fallback)} queries to exhaustive search; map restricts: {basis['restrict']}",
        flush=True,
    )


def markdown(rows: list[dict]) -> str:
    head = (
        "| scenario | database | method | p50 ms | p95 ms | batched ms/query | R@1 [95% CI] (hits/queries) | LR@1 "
        "| B/image | build s | train s |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lr = "" if r["LR@1"] is None else f"{r['LR@1']:.3f}"
        batched = "" if r["batched_ms_per_query"] is None else f"{r['batched_ms_per_query']:.3f}"
        low, high = r["R@1_ci95"]
        method = r["method"]
        if "exhaustive_fraction" in r:
            method += f" ({r['exhaustive_queries']} of {r['queries']} queries exhaustive)"
        lines.append(
            f"| {r['scenario']} | {r['database']:,} | {method} | {r['p50_ms']:.2f} | {r['p95_ms']:.2f} | {batched} | "
            f"{r['R@1']:.3f} [{low:.3f}, {high:.3f}] ({r['R@1_hits']}/{r['queries']}) | {lr} | "
            f"{r['bytes_per_image']:.0f} | {r['build_s']:.1f} | {r['train_s']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000], help="database sizes")
    parser.add_argument("--dim", type=int, default=512)
    parser.add_argument("--queries", type=int, default=300, help="queries, the same for every method")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS), help="see above")
    parser.add_argument("--top-n", type=int, nargs="+", default=[1, 10, 100, 1000], help="D&C cells searched")
    parser.add_argument("--views", type=int, default=12, help="database images per place")
    parser.add_argument("--place-spacing-m", type=float, default=5.0)
    parser.add_argument("--block-m", type=float, default=100.0)
    parser.add_argument("--distractors", type=float, default=0.1, help="fraction of look-alike database images")
    parser.add_argument("--clustered", type=float, default=0.1, help="aliasing: share of places in copied clusters")
    parser.add_argument("--cluster-radius-m", type=float, default=30.0, help="aliasing: cluster radius")
    parser.add_argument("--near-duplicates", type=float, default=0.1, help="aliasing: share of near-duplicate places")
    parser.add_argument("--skip-ivfpq", action="store_true", help="leave out IVF-PQ (its training is minutes)")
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
    for name in ("distractors", "clustered", "near_duplicates"):
        if not 0 <= getattr(args, name) < 0.5:
            parser.error(f"--{name.replace('_', '-')} must be in [0, 0.5)")

    faiss.omp_set_num_threads(os.cpu_count() or 1)
    torch.set_num_threads(os.cpu_count() or 1)
    rows = []
    for scenario in args.scenarios:
        for n in args.sizes:
            rows += run_size(n, scenario, args)
            args.json.write_text(json.dumps({"rows": rows}, indent=2))  # a long run keeps what it measured
    largest = [r for r in rows if r["database"] == max(args.sizes) and r["scenario"] == args.scenarios[0]]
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
            "load_average_at_end": os.getloadavg(),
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
