"""``vloc eval``: recall@N of a map on a folder of geotagged queries.

The end-to-end numbers are the server's answers: every query goes through the cascade with
in-process stages (:func:`services.embedded.in_process_stages`, what ``vloc serve`` runs), so
they include each of its decisions — D&C restricting the search or its exhaustive fallback,
re-ranking re-ordering only when a candidate verifies. A query is a hit at N if any of the
answer's top-N candidates lies within the threshold (25 m by default) of it; queries without any
positive in the map still count in the denominator (the literature's convention).

Beside them, diagnostics of single stages that are not what the server answers: the exhaustive
index alone, the D&C classifier alone (LR@N) and the search restricted to its top cells whatever
its confidence. They search with the descriptors the cascade extracted.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from index_builder.eval_reliability import format_reliability, plot_reliability, reliability_report, wilson_interval
from services.common.calibration import Calibration, is_calibration, retrieval_margin
from services.common.datasets import Dataset, load_dataset
from services.common.errors import DatasetError, InvalidOption, VlocError
from services.common.geo import distances_m, haversine_m
from services.common.manifest import DEFAULT_RADIUS_M
from services.common.mapstore import ImageTable, MapArtifact
from services.common.registry import MapRegistry
from services.contracts.options import MAX_BUDGET_MS, LocalizeOptions
from services.contracts.query_processing import DEFAULT_QUERY_PROCESSING, QueryProcessing, one_vector
from services.contracts.results import LocalizeResult
from services.contracts.stages import DescriptorStage, MapRef, Stage, StageStatus
from services.gateway.cascade import Cascade
from services.index.cells import centre_distances_m, localization_recall
from services.index.dnc import DnCModel
from services.index.service import LoadedIndex, store_from_artifact

log = logging.getLogger("vloc.eval")
DEFAULT_NS = (1, 5, 10, 20)
VERIFIED = (StageStatus.OK, StageStatus.LOW_CONFIDENCE)  # a re-rank stage that produced the answer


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


def run_retrieval(
    artifact: MapArtifact,
    queries: Dataset,
    descriptors: np.ndarray,
    k: int,
    threshold_m: float,
    cells: np.ndarray | None = None,
) -> RetrievalRun:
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


class _PinnedRegistry(MapRegistry):
    """The registry the evaluation's cascade reads: ``artifact``'s map resolves to its version
    (the one asked for, published or not) and to the artifact already opened."""

    def __init__(self, artifact: MapArtifact):
        super().__init__(artifact.dir.parent.parent, verify_checksums=False)
        self.artifact = artifact

    def resolve(self, name: str, version: str | None = None) -> str:
        if name == self.artifact.name and version is None:
            return self.artifact.version
        return super().resolve(name, version)

    def get(self, name: str, version: str | None = None) -> MapArtifact:
        if name == self.artifact.name and self.resolve(name, version) == self.artifact.version:
            return self.artifact
        return super().get(name, version)


class _RecordedDescriptor:
    """The descriptor stage, remembering the vector it gave each query (``key``) under each
    query processing: the diagnostics search with exactly the cascade's vectors, and a second
    pass over the same queries (until rerank after until retrieve) extracts nothing again."""

    def __init__(self, stage: DescriptorStage):
        self.stage = stage
        self.vectors: dict[tuple[int, QueryProcessing], np.ndarray] = {}
        self.key: int | None = None

    def extract(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        timeout_s: float | None = None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> np.ndarray:
        key = (self.key, processing)
        if key not in self.vectors:
            self.vectors[key] = self.stage.extract(map_ref, rgb, timeout_s, processing)
        return self.vectors[key]


def answer_options(
    artifact: MapArtifact,
    until: Stage,
    top_k: int,
    rerank_k: int | None = None,
    query_processing: QueryProcessing = DEFAULT_QUERY_PROCESSING,
) -> LocalizeOptions:
    """What ``vloc eval`` asks the cascade for: the same request a client would POST, with a
    budget no stage runs out of (the answer must not depend on the machine's load)."""
    return LocalizeOptions(
        map=artifact.name,
        until=until,
        top_k=top_k,
        budget_ms=MAX_BUDGET_MS,
        rerank_k=rerank_k if until == Stage.RERANK else None,
        query_processing=query_processing,
    )


def score_answer(table: ImageTable, q, result: LocalizeResult, threshold_m: float) -> dict:
    """One query's answer as eval.json keeps it, scored against the query's coordinates: each
    candidate's distance (its lat/lon, UTM where its zone is the query's, as everywhere in eval)
    and the answer location's."""
    ids = [c.image_id for c in result.candidates]
    distances = distances_m(
        q.lat,
        q.lon,
        q.east,
        q.north,
        q.zone,
        [c.lat for c in result.candidates],
        [c.lon for c in result.candidates],
        table.east[ids],
        table.north[ids],
        table.zone[ids],
    )
    loc = result.location
    retrieve = result.report(Stage.RETRIEVE)
    return {
        "query": q.path,
        "truth": {"lat": q.lat, "lon": q.lon},
        "status": str(result.status),
        "stage": str(loc.stage) if loc else None,
        "location": {"lat": loc.lat, "lon": loc.lon} if loc else None,
        "confidence": loc.confidence if loc else None,
        "accuracy_m": loc.accuracy_m if loc else None,
        "error_m": float(haversine_m(q.lat, q.lon, loc.lat, loc.lon)) if loc else None,
        # which refine method made the pose when the refined pose is the answer (pnp, pnp+mcloc, mcloc)
        "refine_method": result.pose["method"] if loc and loc.stage == Stage.REFINE and result.pose else None,
        "image_ids": ids,
        "paths": [c.path for c in result.candidates],
        "scores": [c.score for c in result.candidates],
        "distances_m": [float(d) for d in distances],
        "hit@1": bool(len(ids) and distances[0] <= threshold_m),
        "stages": {str(r.stage): str(r.status) for r in result.stages},
        "retrieve_scope": retrieve.detail.get("scope") if retrieve else None,
        "fallback": retrieve.detail.get("fallback", "") if retrieve else "",
    }


def eval_cascade(artifact: MapArtifact) -> tuple[Cascade, _RecordedDescriptor]:
    """The cascade as ``vloc serve`` runs it (:func:`services.embedded.in_process_stages`), on
    ``artifact``'s version, its descriptor stage recorded."""
    from services.embedded import in_process_stages

    registry = _PinnedRegistry(artifact)
    stages = in_process_stages(registry)
    recorded = _RecordedDescriptor(stages.descriptor)
    return Cascade(registry, replace(stages, descriptor=recorded)), recorded


def run_cascade(
    cascade: Cascade,
    recorded: _RecordedDescriptor,
    queries: Dataset,
    options: LocalizeOptions,
    threshold_m: float,
    progress: bool,
) -> tuple[list[LocalizeResult], list[dict]]:
    """Every query through the cascade, one request each, as a client would POST it: the
    results and their scored per-query answers."""
    from tqdm import tqdm

    from services.common.images import read_photo_file

    table = cascade.registry.get(options.map).images
    results, answers = [], []
    for row, q in enumerate(
        tqdm(queries.records, desc=f"localize (until {options.until})", unit="query", disable=not progress)
    ):
        path = queries.root / q.path
        try:
            photo = read_photo_file(path)
        except (OSError, VlocError) as exc:
            raise DatasetError(f"cannot read {path}: {getattr(exc, 'message', exc)}") from None
        recorded.key = row
        # the EXIF focal length too: the server reads it from the same bytes
        result = cascade.localize(photo.rgb, options, request_id=f"eval-{row}", exif_focal=photo.exif_focal)
        results.append(result)
        answers.append(score_answer(table, q, result, threshold_m))
    timeouts = sum(r.status == StageStatus.TIMEOUT for result in results for r in result.stages)
    if timeouts:  # the budget is the largest a request may ask for: a stage that hit it is stuck
        log.warning(
            "%d stage runs hit the %d ms budget; those answers are an earlier stage's", timeouts, options.budget_ms
        )
    return results, answers


def answer_hits(answers: list[dict], width: int, threshold_m: float) -> np.ndarray:
    """(queries, width) booleans: the answer's candidate at each rank lies within the threshold."""
    hits = np.zeros((len(answers), width), dtype=bool)
    for row, a in enumerate(answers):
        d = np.asarray(a["distances_m"][:width], dtype=np.float64)
        hits[row, : len(d)] = d <= threshold_m
    return hits


def answer_summary(answers: list[dict], options: LocalizeOptions, threshold_m: float, ns) -> dict:
    """R@N of the answers' candidates, and what the answers were: their status, the stage that
    produced them, how retrieval searched, and the answer confidence against how often the
    location is right."""
    hits = answer_hits(answers, max(ns), threshold_m)
    located = [a["error_m"] is not None and a["error_m"] <= threshold_m for a in answers]
    confidences = [a["confidence"] for a in answers if a["confidence"] is not None]
    return {
        "options": options.model_dump(mode="json", exclude_none=True),
        "recall": {f"R@{n}": v for n, v in recall_at(hits, ns).items()},
        "located": float(100.0 * np.mean(located)) if answers else 0.0,
        "status": dict(Counter(a["status"] for a in answers)),
        "stage": dict(Counter(a["stage"] or "none" for a in answers)),
        "retrieve_scope": dict(Counter(a["retrieve_scope"] or "none" for a in answers)),
        "mean_confidence": float(np.mean(confidences)) if confidences else None,
        "timeouts": sum(s == StageStatus.TIMEOUT for a in answers for s in a["stages"].values()),
    }


def rerank_summary(artifact: MapArtifact, results: list[LocalizeResult], k: int) -> dict:
    """What the rerank stage did inside the cascade (verifying ``k`` candidates): how many
    answers it produced (a verified top candidate) and its time per query."""
    reports = [r for result in results for r in result.stages if r.stage == Stage.RERANK]
    totals: dict[str, float] = {}
    for report in reports:
        for name, ms in report.detail.get("timings_ms", {}).items():
            totals[name] = totals.get(name, 0.0) + ms
    n = max(len(results), 1)
    return {
        "preset": artifact.manifest.rerank.preset,
        "k": k,
        "queries_with_verified_top1": sum(r.status in VERIFIED for r in reports),
        "ms_per_query": {name: round(ms / n, 1) for name, ms in totals.items()},
    }


def evaluate(
    artifact: MapArtifact,
    queries_path: Path | Dataset,
    threshold_m: float = DEFAULT_RADIUS_M,
    ns=DEFAULT_NS,
    out_dir: Path | None = None,
    progress: bool = True,
    examples: int = 4,
    rerank_k: int | None = None,
    rerank: bool = False,
    refine: bool = False,
    query_processing: Sequence[QueryProcessing] = (DEFAULT_QUERY_PROCESSING,),
) -> dict:
    """The server's answers on geotagged queries, and stage diagnostics.

    ``report["retrieval"]`` is R@N of the cascade's answer until retrieve; with ``rerank`` (or a
    ``rerank_k``) the cascade also runs until rerank (``rerank_k`` candidates verified, default
    the map's), reported in ``report["extra_tables"]``. ``report["answer"]`` and
    ``report["per_query"]`` describe the deepest of these runs; ``report["diagnostics"]`` are
    the single stages' recalls that no answer is made of. ``report["reliability"]``: per stage,
    the answers it made against how often they were right and within their radius
    (:mod:`index_builder.eval_reliability`; the cascade also runs until classify, and with
    ``refine`` until refine, for it). Every run uses ``query_processing[0]``;
    ``report["query_processing"]`` has, for each of ``query_processing``, R@N of the answers
    until retrieve with it (counts, 95 % Wilson intervals) and its milliseconds per query."""
    rerank = rerank or rerank_k is not None
    if refine and not artifact.manifest.stages[Stage.REFINE].available:
        raise InvalidOption(
            f"map {artifact.name} has no 3D model to refine on; build it with --scene (a mesh, for MCLoc) "
            "or --sfm (a reconstruction of its images, for PnP)"
        )
    if rerank and not artifact.manifest.stages[Stage.RERANK].available:
        raise InvalidOption(f"map {artifact.name} has no local features; build it with --rerank PRESET")
    queries = load_dataset(queries_path)
    for problem in queries.problems:
        log.warning("skipped query %s", problem)
    cascade, recorded = eval_cascade(artifact)
    main = query_processing[0]
    options = answer_options(artifact, Stage.RETRIEVE, max(ns), query_processing=main)
    results, answers = run_cascade(cascade, recorded, queries, options, threshold_m, progress)
    answer = answer_summary(answers, options, threshold_m, ns)
    processing = {main: processing_summary(results, answers, threshold_m, ns)}
    for variant in query_processing[1:]:
        other = answer_options(artifact, Stage.RETRIEVE, max(ns), query_processing=variant)
        processing[variant] = processing_summary(
            *run_cascade(cascade, recorded, queries, other, threshold_m, progress), threshold_m, ns
        )
    runs = {Stage.RETRIEVE: answers}
    if artifact.manifest.stages[Stage.CLASSIFY].available:  # cheap: the descriptors are recorded
        until_classify = answer_options(artifact, Stage.CLASSIFY, max(ns), query_processing=main)
        runs[Stage.CLASSIFY] = run_cascade(cascade, recorded, queries, until_classify, threshold_m, progress)[1]
    extra_tables, rerank_report = {}, None
    if rerank:
        options = answer_options(artifact, Stage.RERANK, max(ns), rerank_k, main)
        results, answers = run_cascade(cascade, recorded, queries, options, threshold_m, progress)
        retrieve_recall, answer = answer["recall"], answer_summary(answers, options, threshold_m, ns)
        # the k the cascade verifies: the request's, else the map's (Cascade._rerank_k)
        rerank_report = rerank_summary(artifact, results, rerank_k or artifact.manifest.rerank.default_k)
        extra_tables[f"re-ranked top-{rerank_report['k']} ({rerank_report['preset']})"] = answer["recall"]
        runs[Stage.RERANK] = answers
    else:
        retrieve_recall = answer["recall"]
    pose = None
    posed_queries = any(q.qvec is not None for q in queries.records)
    if artifact.manifest.stages[Stage.REFINE].available and (refine or posed_queries):
        options = answer_options(artifact, Stage.REFINE, max(ns), query_processing=main)
        results, answers = run_cascade(cascade, recorded, queries, options, threshold_m, progress)
        answer = answer_summary(answers, options, threshold_m, ns)
        runs[Stage.REFINE] = answers
        if posed_queries:  # query poses given: score the refined poses
            from index_builder.eval_pose import pose_report

            pose = pose_report(artifact, queries, results)

    # diagnostics: single stages on the vectors the cascade extracted (a query's crops: their
    # mean, the vector its classification read)
    descriptors = np.stack([one_vector(recorded.vectors[(row, main)]) for row in range(len(queries))])
    run = run_retrieval(artifact, queries, descriptors, max(ns), threshold_m)
    exhaustive = recall_at(run.distances <= threshold_m, ns)
    diagnostics = {"exhaustive retrieval": {f"R@{n}": v for n, v in exhaustive.items()}}
    classification = None
    if artifact.manifest.stages[Stage.CLASSIFY].available:
        classification = evaluate_classification(artifact, queries, descriptors, threshold_m, ns)
        top_n = artifact.manifest.dnc.default_top_n
        cells = classification.pop("_cells")[:, :top_n]
        restricted = run_retrieval(artifact, queries, descriptors, max(ns), threshold_m, cells)
        diagnostics["D&C LR"] = classification["LR"]
        diagnostics[f"restricted top-{top_n} cells"] = {
            f"R@{n}": v for n, v in recall_at(restricted.distances <= threshold_m, ns).items()
        }
    report = {
        "map": {"name": artifact.name, "version": artifact.version, "images": len(artifact.images)},
        "retrieval_confidence": retrieval_confidence(artifact, run, run.distances[:, 0] <= threshold_m),
        "model": artifact.manifest.model.name,
        "model_config": artifact.manifest.model.config,
        "queries": len(queries),
        "queries_without_positive": int((run.positives == 0).sum()),
        "threshold_m": threshold_m,
        "retrieval": retrieve_recall,
        "extra_tables": extra_tables,
        "answer": answer,
        "diagnostics": diagnostics,
        "classification": classification,
        "rerank": rerank_report,
        "pose": pose,
        "reliability": reliability_report(runs, threshold_m),
        "query_processing": {str(name): summary for name, summary in processing.items()},
        "per_query": answers,
    }
    if out_dir:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        if pose is not None and artifact.manifest.sfm is not None:
            from index_builder.eval_pose import draw_pose_queries

            draw_pose_queries(artifact, queries, results, pose, out_dir)  # adds each picture's path to pose
        (out_dir / "eval.json").write_text(json.dumps(report, indent=2))
        from index_builder.plots import plot_eval

        plot_eval(report, queries, artifact, out_dir / "eval.png", threshold_m, examples)
        plot_reliability(report["reliability"], out_dir / "reliability.png", f"{artifact.name}: {len(queries)} queries")
        report["files"] = {
            "json": str(out_dir / "eval.json"),
            "png": str(out_dir / "eval.png"),
            "reliability_png": str(out_dir / "reliability.png"),
        }
    return report


def processing_summary(results: list[LocalizeResult], answers: list[dict], threshold_m: float, ns) -> dict:
    """R@N of answers until retrieve (hits, percent, 95 % Wilson interval) and the cascade's
    mean milliseconds per query in extraction and search: what a query processing gives and
    costs."""
    hits = answer_hits(answers, max(ns), threshold_m)
    recall = {}
    for n in ns:
        count = int(hits[:, :n].any(axis=1).sum())
        interval = wilson_interval(count, len(answers))
        recall[f"R@{n}"] = {
            "hits": count,
            "percent": 100.0 * count / max(len(answers), 1),
            "interval": [100.0 * v for v in interval] if interval else None,
        }
    ms = {
        step: float(np.mean([r.timings_ms.get(step, 0.0) for r in results])) if results else 0.0
        for step in ("extract", "search")
    }
    return {"queries": len(answers), "recall": recall, "ms_per_query": ms}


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


def query_margins(table: ImageTable, run: RetrievalRun, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, margins): the retrieval margin (the retrieve stage's evidence, rivals farther than
    ``radius_m``) of every query that got candidates, and which queries those are."""
    rows = np.flatnonzero((run.ids >= 0).any(axis=1))
    margins = [
        retrieval_margin(table, run.ids[r][run.ids[r] >= 0], run.similarities[r][run.ids[r] >= 0], radius_m)
        for r in rows
    ]
    return rows, np.asarray(margins, dtype=np.float64)


def query_cell_distances(model: DnCModel, cells: np.ndarray, queries: Dataset) -> np.ndarray:
    """Metres from each query to each of its predicted cell centres (inf where a cell is -1)."""
    q = queries.records
    return centre_distances_m(
        model.cells,
        cells,
        [r.east for r in q],
        [r.north for r in q],
        [r.zone for r in q],
        [r.letter for r in q],
        [r.lat for r in q],
        [r.lon for r in q],
    )


def retrieval_confidence(artifact: MapArtifact, run: RetrievalRun, right: np.ndarray) -> dict | None:
    """The retrieve stage's calibrated confidence on these queries against how often its top
    image is right: the build fits it on the map's own images, so it is worth checking."""
    calibration = artifact.manifest.calibration.get(Stage.RETRIEVE, {})
    _, margins = query_margins(artifact.images, run, artifact.manifest.retrieval_radius_m)
    if not is_calibration(calibration) or not len(margins):
        return None
    confidence = Calibration.from_dict(calibration).probability(margin=np.asarray(margins))
    return {
        "mean_confidence": float(np.mean(confidence)),
        "top1_right": float(np.mean(right)),
        "fitted_on": calibration.get("method", ""),
    }


def evaluate_classification(
    artifact: MapArtifact, queries: Dataset, descriptors: np.ndarray, threshold_m: float, ns
) -> dict:
    """LR@N: a query is localized at N if one of the top-N predicted cell centres is within the
    threshold. Also the calibrated confidence against the truth (is it honest on real queries?)."""
    model = LoadedIndex.from_artifact(artifact).dnc
    prediction = model.predict(descriptors, top_n=max(max(ns), artifact.manifest.dnc.default_top_n))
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
    """The printed report: the server's answers first, then the stage diagnostics (labelled as
    such: no answer is made of them), then how honest the confidences are."""
    answer = report["answer"]
    rows = [("kind", "row", *report["retrieval"].keys())]
    rows.append(("answer", "until retrieve", *(f"{v:.1f}" for v in report["retrieval"].values())))
    for name, values in report.get("extra_tables", {}).items():
        rows.append(("answer", f"until rerank: {name}", *(f"{v:.1f}" for v in values.values())))
    for name, values in report.get("diagnostics", {}).items():
        rows.append(("diagnostic", name, *(f"{v:.1f}" for v in values.values())))
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    lines = ["| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths)) + " |" for r in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    head = (
        f"map {report['map']['name']}/{report['map']['version']} ({report['map']['images']} images), "
        f"{report['queries']} queries ({report['queries_without_positive']} without a positive), "
        f"threshold {report['threshold_m']:g} m"
    )

    def counts(values: dict) -> str:
        return ", ".join(f"{k} {v}" for k, v in sorted(values.items(), key=lambda kv: -kv[1]))

    summary = (
        f"\nanswers (the cascade until {answer['options']['until']}, top_k {answer['options']['top_k']}): "
        f"status {counts(answer['status'])}; from stage {counts(answer['stage'])}; retrieval searched "
        f"{counts(answer['retrieve_scope'])}; location within {report['threshold_m']:g} m for "
        f"{answer['located']:.1f}%"
        + (f", mean confidence {answer['mean_confidence']:.2f}" if answer["mean_confidence"] is not None else "")
    )
    c = report.get("classification")
    calib = (
        (
            f"\nD&C confidence: mean {c['mean_confidence']:.2f} vs top-1 cell correct "
            f"{100 * c['top1_localized']:.0f}%; {100 * c['confident_fraction']:.0f}% of queries confident (>= 0.5)"
            + (
                f", of which {100 * c['precision_when_confident']:.0f}% correct"
                if c["precision_when_confident"] is not None
                else ""
            )
        )
        if c
        else ""
    )
    rc = report.get("retrieval_confidence")
    calib = (
        f"\nretrieval confidence: mean {rc['mean_confidence']:.2f} vs top-1 image correct "
        f"{100 * rc['top1_right']:.0f}% (exhaustive retrieval; calibrated on {rc['fitted_on']})"
        if rc
        else ""
    ) + calib
    r = report.get("rerank")
    timing = (
        (
            f"\nre-ranking ({r['preset']}, K={r['k']}): top-1 verified for {r['queries_with_verified_top1']} of "
            f"{report['queries']} queries; ms per query " + ", ".join(f"{k} {v}" for k, v in r["ms_per_query"].items())
        )
        if r
        else ""
    )
    p = report.get("pose")
    pose = (
        f"\npose ({p['refined']} of {p['queries']} posed queries refined; errors in {p['frame']}; intrinsics "
        + ", ".join(f"{source} {n}" for source, n in p.get("intrinsics", {}).items())
        + "): recall "
        + ", ".join(f"{k} {100 * v:.0f}%" for k, v in p["recall"].items())
        if p
        else ""
    )
    reliability = "\n" + format_reliability(report["reliability"]) if report.get("reliability") else ""
    return head + "\n" + "\n".join(lines) + summary + calib + timing + pose + reliability + format_processing(report)


def format_processing(report: dict) -> str:
    """The query processings side by side (when more than the default was asked for): R@N with
    counts and 95 % intervals, and milliseconds per query beside the first's."""
    processing = report.get("query_processing") or {}
    if list(processing) == [DEFAULT_QUERY_PROCESSING]:
        return ""
    first = next(iter(processing.values()))
    base_ms = sum(first["ms_per_query"].values())
    names = list(first["recall"])[:3]
    rows = [("query_processing", *names, "extract ms", "search ms", f"ms vs {next(iter(processing))}")]
    for name, summary in processing.items():
        cells = []
        for n in names:
            r = summary["recall"][n]
            low, high = r["interval"] or (0.0, 0.0)
            cells.append(f"{r['hits']} ({r['percent']:.1f}%, {low:.0f}-{high:.0f})")
        ms = summary["ms_per_query"]
        rows.append((name, *cells, f"{ms['extract']:.1f}", f"{ms['search']:.2f}", f"{sum(ms.values()) - base_ms:+.1f}"))
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    lines = ["| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths)) + " |" for r in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return (
        f"\nquery processing (answers until retrieve, {first['queries']} queries; hits (%, 95% Wilson interval)):\n"
        + "\n".join(lines)
    )
