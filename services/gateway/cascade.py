"""The coarse-to-fine cascade: classify -> retrieve -> re-rank -> refine.

Each stage returns a complete, honest report (status, confidence, milliseconds, detail). The
cascade runs stages while the request's budget lasts and up to its ``until`` stage, and answers
with the finest location it reached, naming the stage that produced it. A stage that is not in
the map, not deployed, out of budget or down is reported as such and the previous stage's
answer stands — never silently replaced by something that looks finer.
"""

from __future__ import annotations

import logging
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.common.calibration import apply_calibration, retrieval_margin
from services.common.errors import InvalidOption, StageUnavailable
from services.common.geo import haversine_m, latlon_to_utm
from services.common.mapstore import MapArtifact
from services.common.registry import MapRegistry
from services.gateway.stages import MapRef, Stages
from services.pose.service import geo_pose

log = logging.getLogger("vloc.cascade")

STAGE_ORDER = ("classify", "retrieve", "rerank", "refine")
STATUSES = ("ok", "low_confidence", "no_match", "skipped", "failed", "timeout")  # per stage
# overall: a stage status, or "degraded" when a wanted stage failed or ran out of budget
RETRIEVAL_RADIUS_M = 25.0
LOW_CONFIDENCE = 0.5
REFINE_RESPONSE_MARGIN_S = 0.05  # keep this much of the budget for the response
# a converged refinement's accuracy, unless the map states its own: the town benchmark's
# worst median error from 1-5 m inits is well below these (docs/pose.md)
DEFAULT_REFINE_ACCURACY_M = 1.0
DEFAULT_REFINE_ORIENTATION_DEG = 2.0


@dataclass
class Prior:
    lat: float
    lon: float
    radius_m: float


@dataclass
class LocalizeOptions:
    map: str
    until: str = "refine"
    budget_ms: int = 10_000
    top_k: int = 10
    top_cells: int | None = None  # cells searched after classification; None: the map's default
    prior: Prior | None = None
    rerank_k: int | None = None  # candidates verified; None: the map's default
    init_pose: tuple | None = None  # (qw, qx, qy, qz, tx, ty, tz) world-to-camera, to refine from
    intrinsics: dict | None = None
    want_matches_png: bool = False

    def __post_init__(self):
        if self.until not in STAGE_ORDER:
            raise InvalidOption(f"until must be one of {', '.join(STAGE_ORDER)}; got '{self.until}'")
        if not 1 <= self.top_k <= 100:
            raise InvalidOption(f"top_k must be between 1 and 100; got {self.top_k}")
        if self.rerank_k is not None and not 1 <= self.rerank_k <= 100:
            raise InvalidOption(f"rerank_k must be between 1 and 100; got {self.rerank_k}")
        if self.top_cells is not None and not 1 <= self.top_cells <= 10_000:
            raise InvalidOption(f"top_cells must be between 1 and 10000; got {self.top_cells}")
        if not 1 <= self.budget_ms <= 600_000:
            raise InvalidOption(f"budget_ms must be between 1 and 600000; got {self.budget_ms}")


@dataclass
class StageReport:
    stage: str
    status: str
    confidence: float = 0.0
    ms: float = 0.0
    reason: str = ""
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass
class Candidate:
    image_id: int
    path: str
    lat: float
    lon: float
    score: float
    inliers: int | None = None
    distance_to_prior_m: float | None = None


@dataclass
class Location:
    lat: float
    lon: float
    utm: dict
    accuracy_m: float
    confidence: float
    stage: str
    height: float | None = None


@dataclass
class LocalizeResult:
    request_id: str
    status: str
    map: MapRef
    location: Location | None
    candidates: list[Candidate]
    stages: list[StageReport]
    timings_ms: dict[str, float]
    pose: dict | None = None
    images: dict[str, bytes] = field(default_factory=dict)  # PNGs asked for (matches, render)


class Budget:
    def __init__(self, ms: int):
        self.deadline = time.perf_counter() + ms / 1000.0

    def left_s(self) -> float:
        return max(0.0, self.deadline - time.perf_counter())


class Cascade:
    def __init__(self, registry: MapRegistry, stages: Stages):
        self.registry = registry
        self.stages = stages

    def resolve(self, name: str) -> tuple[MapRef, MapArtifact]:
        artifact = self.registry.get(name)
        return MapRef(artifact.name, artifact.version), artifact

    def localize(self, rgb: np.ndarray, options: LocalizeOptions, request_id: str | None = None,
                 decode_ms: float = 0.0) -> LocalizeResult:
        request_id = request_id or uuid.uuid4().hex[:16]
        budget = Budget(options.budget_ms)
        map_ref, artifact = self.resolve(options.map)
        available = artifact.manifest.stages
        deepest = STAGE_ORDER.index(options.until)
        reports: list[StageReport] = []
        timings = {"decode": decode_ms}
        result = LocalizeResult(request_id, "failed", map_ref, None, [], reports, timings)

        def not_run(stage: str) -> StageReport | None:
            """The report of a stage that will not run, or None if it should run."""
            if STAGE_ORDER.index(stage) > deepest:
                return StageReport(stage, "skipped", reason=f"request asked to stop after '{options.until}'")
            if stage in available and not available[stage].available:
                return StageReport(stage, "skipped", reason=available[stage].reason)
            if budget.left_s() <= 0:
                return StageReport(stage, "timeout", reason=f"budget of {options.budget_ms} ms spent before this stage")
            return None

        # ---- descriptor (shared by classify and retrieve)
        descriptor = None
        t = time.perf_counter()
        try:
            descriptor = self.stages.descriptor.extract(map_ref, rgb, budget.left_s())
        except StageUnavailable as exc:
            reports.append(StageReport("retrieve", "failed", reason=f"descriptor stage unavailable: {exc.message}"))
        timings["extract"] = _ms(t)

        # ---- classify (Divide&Classify)
        cells: list[int] | None = None
        fallback = ""
        report = not_run("classify")
        if report is None and descriptor is not None:
            report = self._classify(map_ref, artifact, descriptor, options, budget, result)
            predicted = report.detail.pop("_cells", None)
            if predicted is not None and not artifact.manifest.dnc.get("restrict_retrieval", True):
                basis = artifact.manifest.dnc["restrict_basis"]
                fallback = (f"classification is weak on this map (held-out LR@{basis['n']} {100 * basis['heldout_lr']:.0f}% "
                            f"x {100 * basis['reachable_fraction']:.0f}% of images reachable by cell "
                            f"< {100 * basis['min']:.0f}%): exhaustive retrieval")
            elif report.status == "ok":
                cells = predicted
            elif predicted is not None:
                # a weak classification (typical of small maps) would restrict the search to
                # the wrong cells: search everything, and say so
                fallback = f"classification confidence {report.confidence:.2f} < {LOW_CONFIDENCE}: exhaustive retrieval"
        if report is not None:
            reports.append(report)

        # ---- retrieve
        if descriptor is not None:
            report = not_run("retrieve") if deepest >= 1 else StageReport(
                "retrieve", "skipped", reason=f"request asked to stop after '{options.until}'")
            if report is None:
                report = self._retrieve(map_ref, artifact, descriptor, cells, options, budget, result)
                if fallback:
                    report.detail["fallback"] = fallback
                timings["search"] = report.ms
            reports.append(report)

        # ---- rerank
        rerank_report = not_run("rerank")
        if rerank_report is None:
            if self.stages.rerank is None:
                rerank_report = StageReport("rerank", "skipped", reason="no rerank stage is deployed")
            elif not result.candidates:
                rerank_report = StageReport("rerank", "skipped", reason="retrieval gave no candidates to verify")
            else:
                rerank_report = self._rerank(map_ref, artifact, rgb, options, budget, result)
                timings["rerank"] = rerank_report.ms
        reports.append(rerank_report)

        # ---- refine
        report = not_run("refine")
        if report is None:
            if self.stages.pose is None:
                report = StageReport("refine", "skipped", reason="no pose stage is deployed")
            else:
                report = self._refine(map_ref, artifact, rgb, options, budget, result, rerank_report)
                timings["refine"] = report.ms
        reports.append(report)

        result.candidates = result.candidates[: options.top_k]
        result.status = self._overall_status(result)
        return result

    # ------------------------------------------------------------------ stages

    def _classify(self, map_ref, artifact, descriptor, options, budget, result) -> StageReport:
        t = time.perf_counter()
        try:
            n = options.top_cells or artifact.manifest.dnc["default_top_n"]
            prediction = self.stages.index.classify(map_ref, descriptor, n=n, timeout_s=budget.left_s())
        except StageUnavailable as exc:
            return StageReport("classify", "failed", ms=_ms(t), reason=f"index stage unavailable: {exc.message}")
        lat, lon = prediction.centres_latlon[0]
        cell_m = artifact.manifest.dnc["cell_size_m"]
        status = "ok" if prediction.confidence >= LOW_CONFIDENCE else "low_confidence"
        result.location = Location(lat, lon, latlon_to_utm(lat, lon).to_dict(),
                                   accuracy_m=_cell_accuracy(cell_m, prediction.confidence),
                                   confidence=prediction.confidence, stage="classify")
        return StageReport("classify", status, prediction.confidence, _ms(t), detail={
            "top_cells": [{"cell": c, "probability": p, "lat": la, "lon": lo}
                          for c, p, (la, lo) in zip(prediction.cell_ids[:5], prediction.probabilities, prediction.centres_latlon)],
            **prediction.detail, "_cells": prediction.cell_ids,
        })

    def _retrieve(self, map_ref, artifact, descriptor, cells, options, budget, result) -> StageReport:
        t = time.perf_counter()
        table = artifact.images
        # a prior keeps only candidates inside its radius: fetch more so enough survive
        wanted = max(options.top_k, self._rerank_k(artifact, options))
        k = min(len(table), wanted * (10 if options.prior else 1))
        try:
            hits = self.stages.index.search(map_ref, descriptor, k, cells, timeout_s=budget.left_s())
        except StageUnavailable as exc:
            return StageReport("retrieve", "failed", ms=_ms(t), reason=f"index stage unavailable: {exc.message}")
        ids, sims = hits.ids[hits.ids >= 0], hits.similarities[hits.ids >= 0]
        detail = dict(hits.detail)
        if options.prior:
            p = options.prior
            dist = haversine_m(p.lat, p.lon, table.lat[ids], table.lon[ids])
            keep = dist <= p.radius_m
            detail["prior"] = {"kept": int(keep.sum()), "of": int(len(ids)), "radius_m": p.radius_m}
            ids, sims, prior_dist = ids[keep], sims[keep], dist[keep]
        else:
            prior_dist = [None] * len(ids)
        ids, sims = ids[:wanted], sims[:wanted]
        result.candidates = [
            Candidate(int(i), table.path[i], float(table.lat[i]), float(table.lon[i]), float(s),
                      distance_to_prior_m=None if d is None else float(d))
            for i, s, d in zip(ids, sims, prior_dist)
        ]
        if not len(ids):
            reason = "no database image inside the prior's radius" if options.prior else "the map returned no candidates"
            return StageReport("retrieve", "no_match", ms=_ms(t), reason=reason, detail=detail)
        confidence, margin = self._retrieval_confidence(artifact, ids, sims)
        detail["margin"] = margin
        top = int(ids[0])
        result.location = Location(
            float(table.lat[top]), float(table.lon[top]),
            {"east": float(table.east[top]), "north": float(table.north[top]), "zone": int(table.zone[top]),
             "letter": table.letter[top]},
            accuracy_m=RETRIEVAL_RADIUS_M, confidence=confidence, stage="retrieve",
        )
        status = "ok" if confidence >= LOW_CONFIDENCE else "low_confidence"
        return StageReport("retrieve", status, confidence, _ms(t), detail=detail)

    @staticmethod
    def _rerank_k(artifact: MapArtifact, options: LocalizeOptions) -> int:
        if not artifact.manifest.stages["rerank"].available or STAGE_ORDER.index(options.until) < 2:
            return 0
        return options.rerank_k or artifact.manifest.rerank["default_k"]

    def _rerank(self, map_ref, artifact, rgb, options, budget, result) -> StageReport:
        t = time.perf_counter()
        k = self._rerank_k(artifact, options)
        by_id = {c.image_id: c for c in result.candidates}
        try:
            out = self.stages.rerank.verify(map_ref, rgb, [c.image_id for c in result.candidates[:k]],
                                            want_png=options.want_matches_png, timeout_s=budget.left_s())
        except StageUnavailable as exc:
            return StageReport("rerank", "failed", ms=_ms(t), reason=f"rerank stage unavailable: {exc.message}")
        for v in out.candidates:
            by_id[v.image_id].inliers = v.inliers
        detail = {**out.detail, "k": k, "verified": sum(v.verified for v in out.candidates)}
        if out.matches_png:
            result.images["matches"] = out.matches_png
        best = out.candidates[0] if out.candidates else None
        if best is not None and best.verified:
            # counts below the threshold are noise: only a verified candidate re-orders the list
            reranked = [by_id[v.image_id] for v in out.candidates]
            result.candidates = reranked + result.candidates[len(reranked):]
        else:
            reason = (f"no candidate reached {out.detail.get('min_inliers')} verified inliers "
                      f"(best {best.inliers if best else 0}); the retrieval answer stands")
            return StageReport("rerank", "no_match", ms=_ms(t), reason=reason, detail=detail)
        calibration = artifact.manifest.calibration.get("rerank", {})
        # an uncalibrated map (its held-out answers were all right) reports their success rate
        confidence = out.confidence if calibration.get("kind") != "none" else float(calibration.get("top1_correct") or 0.0)
        c = by_id[best.image_id]
        table = artifact.images
        i = best.image_id
        result.location = Location(c.lat, c.lon, {"east": float(table.east[i]), "north": float(table.north[i]),
                                                  "zone": int(table.zone[i]), "letter": table.letter[i]},
                                   accuracy_m=float(calibration.get("accuracy_m", RETRIEVAL_RADIUS_M)),
                                   confidence=confidence, stage="rerank")
        status = "ok" if confidence >= LOW_CONFIDENCE else "low_confidence"
        return StageReport("rerank", status, confidence, _ms(t), detail=detail)

    def _refine(self, map_ref, artifact, rgb, options, budget, result, rerank_report) -> StageReport:
        t = time.perf_counter()
        if options.init_pose is None:
            if rerank_report.status in ("no_match", "failed"):
                return StageReport("refine", "skipped", reason=f"re-ranking verified no candidate to start from ({rerank_report.status})")
            if not result.candidates or result.location is None:
                return StageReport("refine", "skipped", reason="no candidate to start from")
        start_id = result.candidates[0].image_id if result.candidates else None
        previous = result.location
        try:
            out = self.stages.pose.refine(map_ref, rgb, start_id, options.init_pose, options.intrinsics,
                                          budget_s=max(budget.left_s() - REFINE_RESPONSE_MARGIN_S, 0.0),
                                          want_png=options.want_matches_png, timeout_s=budget.left_s())
        except StageUnavailable as exc:
            return StageReport("refine", "failed", ms=_ms(t), reason=f"pose stage unavailable: {exc.message}")
        except InvalidOption as exc:
            return StageReport("refine", "skipped", ms=_ms(t), reason=exc.message)
        scene = artifact.manifest.scene
        pose = geo_pose(scene["geo"], out.qvec, out.tvec)
        pose.update(score=out.score, steps=out.steps, status=out.status)
        if out.render_png:
            result.images["render"] = out.render_png
        detail = dict(out.detail)
        if out.status == "ok":  # the schedule ran to its end (or converged early)
            accuracy = scene["refine"].get("accuracy_m", DEFAULT_REFINE_ACCURACY_M)
            pose["orientation_accuracy_deg"] = scene["refine"].get("orientation_accuracy_deg", DEFAULT_REFINE_ORIENTATION_DEG)
            confidence = previous.confidence if previous else out.confidence
            status = "ok" if confidence >= LOW_CONFIDENCE else "low_confidence"
            coord = latlon_to_utm(pose["lat"], pose["lon"])
            result.location = Location(pose["lat"], pose["lon"], coord.to_dict(), accuracy_m=accuracy,
                                       confidence=confidence, stage="refine", height=pose["height"])
            result.pose = pose
            return StageReport("refine", status, confidence, _ms(t), detail=detail)
        # not converged (or out of time): the pose is reported as what it is; the location of
        # the previous stage stands
        pose["orientation_accuracy_deg"] = None
        result.pose = pose
        reason = "budget spent before convergence" if out.status == "timeout" else out.detail.get("message", "did not converge")
        return StageReport("refine", "timeout" if out.status == "timeout" else "low_confidence",
                           out.confidence * (previous.confidence if previous else 1.0), _ms(t), reason=reason, detail=detail)

    @staticmethod
    def _retrieval_confidence(artifact, ids, sims) -> tuple[float, float]:
        """Calibrated P(top-1 within 25 m) from the similarity margin between the top candidate
        and the best candidate more than 25 m away from it (the same feature the builder fit)."""
        margin = retrieval_margin(artifact.images, ids, sims, RETRIEVAL_RADIUS_M)
        calibration = artifact.manifest.calibration.get("retrieve", {})
        if calibration.get("kind") != "logistic":
            return 0.0, margin
        return apply_calibration(calibration, [margin]), margin

    @staticmethod
    def _overall_status(result: LocalizeResult) -> str:
        if result.location is None:
            unanswered = [r for r in result.stages if r.status in ("failed", "timeout")]
            return "failed" if unanswered else "no_match"
        if any(r.status in ("failed", "timeout") for r in result.stages):
            return "degraded"  # a finer stage was wanted but is down or out of budget
        produced = next(r for r in result.stages if r.stage == result.location.stage)
        return produced.status


def _cell_accuracy(cell_m: float, confidence: float) -> float:
    """A cell answer is at best the cell's half-diagonal away; a weak one could be a
    neighbouring cell: widen the radius as agreement drops."""
    return float(cell_m * (np.sqrt(2) / 2) * (1.0 + 2.0 * (1.0 - confidence)))


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 2)
