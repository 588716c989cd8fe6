"""``vloc eval``: recall@N of a map on a folder of geotagged queries.

A query is a hit at N if any of its top-N retrieved database images lies within the threshold
(25 m by default) of it; queries without any positive in the map still count in the
denominator (the literature's convention).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.calibration import apply_calibration, retrieval_margin
from services.common.datasets import Dataset, load_dataset
from services.common.errors import InvalidOption
from services.common.geo import distances_m
from services.common.mapstore import ImageTable, MapArtifact
from services.descriptor.service import extractor_for
from services.index.cells import centre_distances_m, localization_recall
from services.index.dnc import DnCModel
from services.index.service import LoadedIndex, store_from_artifact

from index_builder.build import extract_dataset

log = logging.getLogger("vloc.eval")
DEFAULT_NS = (1, 5, 10, 20)


@dataclass
class RetrievalRun:
    queries: Dataset
    ids: np.ndarray  # (Q, K) retrieved database ids
    similarities: np.ndarray
    distances: np.ndarray  # (Q, K) metres from each query to each retrieved image
    positives: np.ndarray  # (Q,) number of database images within the threshold


def query_distances(table: ImageTable, q) -> np.ndarray:
    return distances_m(q.lat, q.lon, q.east, q.north, q.zone, table.lat, table.lon, table.east, table.north, table.zone)


def recall_at(hits: np.ndarray, ns) -> dict[int, float]:
    """``hits`` (Q, K) booleans in rank order -> {N: percentage of queries with a hit in top N}."""
    return {n: float(100.0 * hits[:, :n].any(axis=1).mean()) if len(hits) else 0.0 for n in ns}


def run_retrieval(artifact: MapArtifact, queries: Dataset, descriptors: np.ndarray, k: int, threshold_m: float,
                  cells: np.ndarray | None = None) -> RetrievalRun:
    """Top-``k`` retrieval of every query: exhaustive, or restricted to ``cells[q]``."""
    if cells is None:
        result = store_from_artifact(artifact).search(descriptors, k)
        ids, sims = result.ids, result.similarities
    else:
        sims, ids = LoadedIndex.from_artifact(artifact).restricted.search(descriptors, cells, k)
    table = artifact.images
    dists, positives = [], []
    for q, row in zip(queries.records, ids):
        d_all = query_distances(table, q)
        positives.append(int((d_all <= threshold_m).sum()))
        dists.append(np.where(row >= 0, d_all[np.maximum(row, 0)], np.inf))
    return RetrievalRun(queries, ids, sims, np.array(dists), np.array(positives))


def evaluate(artifact: MapArtifact, queries_path: Path, threshold_m: float = 25.0, ns=DEFAULT_NS,
             out_dir: Path | None = None, progress: bool = True, examples: int = 4, rerank_k: int | None = None) -> dict:
    """Recall of retrieval (and, when the map has them, of D&C and of re-ranking the top
    ``rerank_k`` candidates with the map's local features)."""
    queries = load_dataset(queries_path)
    for problem in queries.problems:
        log.warning("skipped query %s", problem)
    descriptors = extract_dataset(queries, extractor_for(artifact), progress, desc="queries")
    run = run_retrieval(artifact, queries, descriptors, max(ns), threshold_m)
    hits = run.distances <= threshold_m
    extra_tables, classification = {}, None
    if artifact.manifest.stages["classify"].available:
        classification = evaluate_classification(artifact, queries, descriptors, threshold_m, ns)
        top_n = artifact.manifest.dnc["default_top_n"]
        restricted = run_retrieval(artifact, queries, descriptors, max(ns), threshold_m, classification.pop("_cells")[:, :top_n])
        extra_tables["D&C LR"] = classification["LR"]
        extra_tables[f"restricted top-{top_n} cells"] = {
            f"R@{n}": v for n, v in recall_at(restricted.distances <= threshold_m, ns).items()}
    rerank_report = None
    if rerank_k:
        if not artifact.manifest.stages["rerank"].available:
            raise InvalidOption(f"map {artifact.name} has no local features; build it with --rerank PRESET")
        reranked, rerank_report = rerank_run(artifact, queries, run, rerank_k, progress)
        extra_tables[f"re-ranked top-{rerank_k} ({artifact.manifest.rerank['preset']})"] = {
            f"R@{n}": v for n, v in recall_at(reranked <= threshold_m, ns).items()}
    report = {
        "map": {"name": artifact.name, "version": artifact.version, "images": len(artifact.images)},
        "retrieval_confidence": retrieval_confidence(artifact, run, hits[:, 0]),
        "model": artifact.manifest.model["name"], "model_config": artifact.manifest.model["config"],
        "queries": len(queries), "queries_without_positive": int((run.positives == 0).sum()),
        "threshold_m": threshold_m,
        "retrieval": {f"R@{n}": v for n, v in recall_at(hits, ns).items()},
        "extra_tables": extra_tables,
        "classification": classification,
        "rerank": rerank_report,
        "per_query": [
            {"query": q.path, "top": [artifact.images.path[i] for i in ids[:5] if i >= 0],
             "top1_distance_m": float(d[0]), "hit@1": bool(h[0])}
            for q, ids, d, h in zip(queries.records, run.ids, run.distances, hits)
        ],
    }
    if out_dir:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "eval.json").write_text(json.dumps(report, indent=2))
        from index_builder.plots import plot_eval

        plot_eval(report, run, artifact, out_dir / "eval.png", threshold_m, examples)
        report["files"] = {"json": str(out_dir / "eval.json"), "png": str(out_dir / "eval.png")}
    return report


def rerank_run(artifact: MapArtifact, queries: Dataset, run: RetrievalRun, k: int, progress: bool) -> tuple[np.ndarray, dict]:
    """Distances of the candidates after re-ranking the top ``k`` of each query by verified
    inliers (candidates past ``k`` keep their retrieval order), and the time it took."""
    out = run.distances.copy()
    totals: dict[str, float] = {}
    verified = 0
    for row, _, result in verify_top_k(artifact, queries, run, k, progress):
        if result.candidates and result.candidates[0].verified:  # as the cascade: else retrieval stands
            position = {int(i): col for col, i in enumerate(run.ids[row])}
            order = [position[v.image_id] for v in result.candidates]
            out[row, : len(order)] = run.distances[row, order]
            verified += 1
        for name, ms in result.detail["timings_ms"].items():
            totals[name] = totals.get(name, 0.0) + ms
    n = max(len(queries.records), 1)
    return out, {"preset": artifact.manifest.rerank["preset"], "k": k, "queries_with_verified_top1": verified,
                 "ms_per_query": {name: round(ms / n, 1) for name, ms in totals.items()}}


def verify_top_k(artifact: MapArtifact, queries: Dataset, run: RetrievalRun, k: int, progress: bool):
    """Each query's top ``k`` retrieved images verified with the map's local features, as the
    cascade's rerank stage does: yields (row, candidate ids, RerankOutput)."""
    from tqdm import tqdm

    from services.common.images import read_image_file
    from services.rerank.service import MapReranker

    reranker = MapReranker(artifact)
    for row, q in enumerate(tqdm(queries.records, desc="re-rank", unit="query", disable=not progress)):
        ids = [int(i) for i in run.ids[row, :k] if i >= 0]
        yield row, ids, reranker.verify(read_image_file(queries.root / q.path), ids)


def query_margins(table: ImageTable, run: RetrievalRun) -> tuple[np.ndarray, np.ndarray]:
    """(rows, margins): the retrieval margin (the retrieve stage's evidence) of every query that
    got candidates, and which queries those are."""
    rows = np.flatnonzero((run.ids >= 0).any(axis=1))
    margins = [retrieval_margin(table, run.ids[r][run.ids[r] >= 0], run.similarities[r][run.ids[r] >= 0]) for r in rows]
    return rows, np.asarray(margins, dtype=np.float64)


def query_cell_distances(model: DnCModel, cells: np.ndarray, queries: Dataset) -> np.ndarray:
    """Metres from each query to each of its predicted cell centres (inf where a cell is -1)."""
    q = queries.records
    return centre_distances_m(model.cells, cells, [r.east for r in q], [r.north for r in q], [r.zone for r in q],
                              [r.letter for r in q], [r.lat for r in q], [r.lon for r in q])


def retrieval_confidence(artifact: MapArtifact, run: RetrievalRun, right: np.ndarray) -> dict | None:
    """The retrieve stage's calibrated confidence on these queries against how often its top
    image is right: the build fits it on the map's own images, so it is worth checking."""
    calibration = artifact.manifest.calibration.get("retrieve", {})
    _, margins = query_margins(artifact.images, run)
    if "weights" not in calibration or not len(margins):
        return None
    confidence = [apply_calibration(calibration, [m]) for m in margins]
    return {"mean_confidence": float(np.mean(confidence)), "top1_right": float(np.mean(right)),
            "fitted_on": calibration.get("method", "")}


def evaluate_classification(artifact: MapArtifact, queries: Dataset, descriptors: np.ndarray, threshold_m: float,
                            ns) -> dict:
    """LR@N: a query is localized at N if one of the top-N predicted cell centres is within the
    threshold. Also the calibrated confidence against the truth (is it honest on real queries?)."""
    model = LoadedIndex.from_artifact(artifact).dnc
    prediction = model.predict(descriptors, top_n=max(max(ns), artifact.manifest.dnc["default_top_n"]))
    distances = query_cell_distances(model, prediction.cells, queries)
    lr = localization_recall(distances, ns, threshold_m)
    localized = distances[:, 0] <= threshold_m
    confident = prediction.confidence >= 0.5
    return {
        "LR": {f"R@{n}": 100.0 * v for n, v in lr.items()},
        "mean_confidence": float(prediction.confidence.mean()),
        "top1_localized": float(localized.mean()),
        "precision_when_confident": float(localized[confident].mean()) if confident.any() else None,
        "confident_fraction": float(confident.mean()),
        "_cells": prediction.cells,
    }


def format_table(report: dict) -> str:
    rows = [("stage", *report["retrieval"].keys())]
    rows.append(("retrieval", *(f"{v:.1f}" for v in report["retrieval"].values())))
    for name, values in report.get("extra_tables", {}).items():
        rows.append((name, *(f"{v:.1f}" for v in values.values())))
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    lines = ["| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths)) + " |" for r in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    c = report.get("classification")
    calib = (f"\nD&C confidence: mean {c['mean_confidence']:.2f} vs top-1 cell correct {100 * c['top1_localized']:.0f}%; "
             f"{100 * c['confident_fraction']:.0f}% of queries confident (>= 0.5)"
             + (f", of which {100 * c['precision_when_confident']:.0f}% correct" if c["precision_when_confident"] is not None else "")
             ) if c else ""
    rc = report.get("retrieval_confidence")
    calib = (f"\nretrieval confidence: mean {rc['mean_confidence']:.2f} vs top-1 image correct {100 * rc['top1_right']:.0f}% "
             f"(calibrated on {rc['fitted_on']})" if rc else "") + calib
    head = (f"map {report['map']['name']}/{report['map']['version']} ({report['map']['images']} images), "
            f"{report['queries']} queries ({report['queries_without_positive']} without a positive), "
            f"threshold {report['threshold_m']:g} m")
    r = report.get("rerank")
    timing = (f"\nre-ranking ({r['preset']}, K={r['k']}): top-1 verified for {r['queries_with_verified_top1']} of "
              f"{report['queries']} queries; ms per query " + ", ".join(f"{k} {v}" for k, v in r["ms_per_query"].items())
              ) if r else ""
    return head + "\n" + "\n".join(lines) + calib + timing
