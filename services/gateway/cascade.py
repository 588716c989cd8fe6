"""The coarse-to-fine cascade: classify -> retrieve -> re-rank -> refine.

Each stage returns a complete, honest report (status, confidence, milliseconds, detail). The
cascade runs stages while the request's budget lasts and up to its ``until`` stage, and answers
with the finest location it reached, naming the stage that produced it. A stage that is not in
the map, not deployed, out of budget or down is reported as such and the previous stage's
answer stands — never silently replaced by something that looks finer.

The cascade knows the stages only through :class:`services.contracts.stages.Stages`: in-process
services (embedded) or gRPC clients (distributed) run the very same code below. One request's
working state is a :class:`Request`; each stage is one ``_<stage>`` step over it, listed in
``Cascade.steps`` in :data:`STAGE_ORDER`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.common.calibration import AccuracyRadius, Calibration, is_calibration, retrieval_margin
from services.common.errors import InvalidOption, StageUnavailable
from services.common.geo import haversine_m, latlon_to_utm
from services.common.georegistration import geo_pose, model_frame_pose
from services.common.grpc_service import request_id_var
from services.common.images import DecodedImage, ExifFocal, decode_photo
from services.common.mapstore import MapArtifact
from services.common.registry import MapRegistry
from services.contracts.options import LocalizeOptions
from services.contracts.query_processing import one_vector
from services.contracts.results import Candidate, LocalizeResult, Location, StageReport
from services.contracts.stages import (
    REQUEST_INIT,
    STAGE_ORDER,
    AnswerStatus,
    IntrinsicsSource,
    MapRef,
    PoseFrame,
    RefineMethod,
    Stage,
    Stages,
    StageStatus,
)

log = logging.getLogger("vloc.cascade")

LOW_CONFIDENCE = 0.5
REFINE_RESPONSE_MARGIN_S = 0.05  # keep this much of the budget for the response
UNANSWERED = (StageStatus.FAILED, StageStatus.TIMEOUT)
DESCRIPTOR_STAGES = (Stage.CLASSIFY, Stage.RETRIEVE)  # the stages that search with the global descriptor


@dataclass(frozen=True)
class TimedPhoto:
    """A photo's bytes decoded as every transport decodes them (:func:`decode_photo`: the byte
    and pixel limits, EXIF orientation and focal length), with the decode's time."""

    image: DecodedImage
    decode_ms: float

    @classmethod
    def decode(cls, data: bytes, max_bytes: int, max_pixels: int) -> TimedPhoto:
        t = time.perf_counter()
        image = decode_photo(data, max_bytes, max_pixels)
        return cls(image, round((time.perf_counter() - t) * 1000, 2))


class Budget:
    """A request's time: ``ms`` from now, or none at all once ``cancelled`` is set (a transport
    sets it when its caller has gone: a gRPC client that cancelled or whose deadline passed).
    Stages not yet started then do not run; a refinement already running stops before its next
    step (the pose stage is handed ``cancelled``); the other stages, all short, keep to the time
    they were given when they started."""

    def __init__(self, ms: int, cancelled: threading.Event | None = None):
        self.deadline = time.perf_counter() + ms / 1000.0
        self.cancelled = cancelled or threading.Event()

    def left_s(self) -> float:
        if self.cancelled.is_set():
            return 0.0
        return max(0.0, self.deadline - time.perf_counter())


@dataclass
class Request:
    """One request's working state, passed from step to step."""

    rgb: np.ndarray
    options: LocalizeOptions
    map_ref: MapRef
    artifact: MapArtifact
    budget: Budget
    result: LocalizeResult
    descriptor: np.ndarray | None = None  # (D,), or (crops, D) for options.query_processing's per-crop merges
    descriptor_failure: str = ""  # why the descriptor stage gave none
    cells: list[int] | None = None  # the cells retrieval is restricted to (a confident classification)
    fallback: str = ""  # why retrieval is exhaustive although the map has cells
    reports: dict[Stage, StageReport] = field(default_factory=dict)
    exif_focal: ExifFocal | None = None  # the upload's EXIF focal length, when it gives one

    @property
    def manifest(self):
        return self.artifact.manifest

    def wants(self, stage: Stage) -> bool:
        return stage.depth <= self.options.until.depth


class Cascade:
    def __init__(self, registry: MapRegistry, stages: Stages):
        self.registry = registry
        self.stages = stages
        self.steps: dict[Stage, Callable[[Request], StageReport]] = {
            Stage.CLASSIFY: self._classify,
            Stage.RETRIEVE: self._retrieve,
            Stage.RERANK: self._rerank,
            Stage.REFINE: self._refine,
        }
        # the stage service each step needs; a step whose service is not deployed is skipped
        self.services = {
            Stage.CLASSIFY: stages.index,
            Stage.RETRIEVE: stages.index,
            Stage.RERANK: stages.rerank,
            Stage.REFINE: stages.pose,
        }

    def resolve(self, name: str) -> tuple[MapRef, MapArtifact]:
        artifact = self.registry.get(name)
        return MapRef(artifact.name, artifact.version), artifact

    def localize_photo(
        self,
        data: bytes,
        options: LocalizeOptions,
        request_id: str,
        max_bytes: int,
        max_pixels: int,
        cancelled: threading.Event | None = None,
    ) -> LocalizeResult:
        """A photo's bytes as the transports localize them (REST, gRPC; a REST sequence's frames,
        decoded by its check, go to :meth:`localize_decoded`): decoded (:meth:`TimedPhoto.decode`)
        under its request id, then :meth:`localize_decoded`. ``cancelled``: set by the transport
        when its caller has gone (:class:`Budget`)."""
        token = request_id_var.set(request_id)  # a decode's log lines name the request too
        try:
            photo = TimedPhoto.decode(data, max_bytes, max_pixels)
        finally:
            request_id_var.reset(token)
        return self.localize_decoded(photo, options, request_id, cancelled)

    def localize_decoded(
        self,
        photo: TimedPhoto,
        options: LocalizeOptions,
        request_id: str,
        cancelled: threading.Event | None = None,
    ) -> LocalizeResult:
        """A decoded photo with its EXIF focal length, under its request id (remote stage
        clients send it on as x-request-id), with the decode's and the cascade's times."""
        token = request_id_var.set(request_id)
        try:
            t = time.perf_counter()
            result = self.localize(
                photo.image.rgb,
                options,
                request_id,
                decode_ms=photo.decode_ms,
                exif_focal=photo.image.exif_focal,
                cancelled=cancelled,
            )
            result.timings_ms["cascade"] = round((time.perf_counter() - t) * 1000, 2)
        finally:
            request_id_var.reset(token)
        return result

    def localize(
        self,
        rgb: np.ndarray,
        options: LocalizeOptions,
        request_id: str | None = None,
        decode_ms: float = 0.0,
        exif_focal: ExifFocal | None = None,
        cancelled: threading.Event | None = None,
    ) -> LocalizeResult:
        """``options.map`` must name the map (transports resolve the server's default first);
        ``exif_focal``: the photo's EXIF focal length (``decode_photo``), the query camera when
        the request gives no intrinsics; ``cancelled``: set when the caller has gone (no stage
        starts after it is, :class:`Budget`)."""
        if not options.map:
            raise InvalidOption("name a map: the request gave none and the server has no default map")
        map_ref, artifact = self.resolve(options.map)
        result = LocalizeResult(
            request_id or uuid.uuid4().hex[:16], AnswerStatus.FAILED, map_ref, None, [], [], {"decode": decode_ms}
        )
        # the budget is the caller's from its photo's arrival: the decode has spent part of it
        budget = Budget(max(options.budget_ms - decode_ms, 0.0), cancelled)
        request = Request(rgb, options, map_ref, artifact, budget, result, exif_focal=exif_focal)
        for stage in STAGE_ORDER:
            report = self._not_run(stage, request) or self.steps[stage](request)
            request.reports[stage] = report
            result.stages.append(report)
        result.candidates = result.candidates[: options.top_k]
        result.status = self._overall_status(result)
        return result

    def _not_run(self, stage: Stage, request: Request) -> StageReport | None:
        """The report of a stage that will not run, or None if it should run."""
        if not request.wants(stage):
            return StageReport(
                stage, StageStatus.SKIPPED, reason=f"request asked to stop after '{request.options.until}'"
            )
        availability = request.manifest.stages.get(stage)
        if availability is not None and not availability.available:
            return StageReport(stage, StageStatus.SKIPPED, reason=availability.reason)
        if self.services[stage] is None:
            return StageReport(stage, StageStatus.SKIPPED, reason=f"no {stage} stage is deployed")
        if stage in DESCRIPTOR_STAGES and not request.budget.cancelled.is_set():
            self._descriptor(request)  # before the budget check: the extraction is this stage's cost
        if request.budget.cancelled.is_set():  # nobody waits for the answer: no extraction either
            return StageReport(
                stage,
                StageStatus.TIMEOUT,
                reason="the caller went away (cancelled, or its deadline passed) before this stage",
            )
        if request.budget.left_s() <= 0:
            decode_ms = request.result.timings_ms.get("decode", 0.0)
            decoded = f" (the photo's decode took {decode_ms:.0f} ms of it)" if decode_ms >= 1 else ""
            return StageReport(
                stage,
                StageStatus.TIMEOUT,
                reason=f"budget of {request.options.budget_ms} ms spent before this stage{decoded}",
            )
        return None

    def _descriptor(self, request: Request) -> np.ndarray | None:
        """The query's global descriptor, extracted once for classify and retrieve."""
        if request.descriptor is None and not request.descriptor_failure:
            t = time.perf_counter()
            try:
                request.descriptor = self.stages.descriptor.extract(
                    request.map_ref, request.rgb, request.budget.left_s(), request.options.query_processing
                )
            except StageUnavailable as exc:
                request.descriptor_failure = f"descriptor stage unavailable: {exc.message}"
            request.result.timings_ms["extract"] = _ms(t)
        return request.descriptor

    # ------------------------------------------------------------------ stages

    def _classify(self, request: Request) -> StageReport:
        descriptor = self._descriptor(request)
        if descriptor is None:
            return StageReport(Stage.CLASSIFY, StageStatus.FAILED, reason=request.descriptor_failure)
        t = time.perf_counter()
        dnc = request.manifest.dnc
        try:
            n = request.options.top_cells or dnc.default_top_n
            prediction = self.stages.index.classify(
                request.map_ref, one_vector(descriptor), n=n, timeout_s=request.budget.left_s()
            )
        except StageUnavailable as exc:
            return StageReport(
                Stage.CLASSIFY, StageStatus.FAILED, ms=_ms(t), reason=f"index stage unavailable: {exc.message}"
            )
        lat, lon = prediction.centres_latlon[0]
        status = StageStatus.OK if prediction.confidence >= LOW_CONFIDENCE else StageStatus.LOW_CONFIDENCE
        # never under the radius the confidence is the probability of (the map's)
        accuracy_m = max(request.manifest.retrieval_radius_m, _cell_accuracy(dnc.cell_size_m, prediction.confidence))
        prior = request.options.prior
        from_prior_m = float(haversine_m(prior.lat, prior.lon, lat, lon)) if prior is not None else 0.0
        if prior is not None and from_prior_m > prior.radius_m + accuracy_m:
            # the client knows it is within the prior: a cell beyond it is no answer (it would stand
            # as one when retrieval finds nothing inside the prior), and retrieval must not be
            # restricted to it; retrieval applies the prior itself
            return StageReport(
                Stage.CLASSIFY,
                StageStatus.NO_MATCH,
                0.0,
                _ms(t),
                reason=f"the top cell is {from_prior_m:.0f} m from the prior, "
                f"beyond its {prior.radius_m:g} m radius and the cell's {accuracy_m:.0f} m: retrieval searches the prior",
            )
        request.result.location = Location(
            lat,
            lon,
            latlon_to_utm(lat, lon).to_dict(),
            accuracy_m=accuracy_m,
            confidence=prediction.confidence,
            stage=Stage.CLASSIFY,
        )
        if not dnc.restrict_retrieval:
            basis = dnc.restrict_basis
            request.fallback = (
                f"classification is weak on this map (held-out LR@{basis['n']} {100 * basis['heldout_lr']:.0f}% "
                f"x {100 * basis['reachable_fraction']:.0f}% of images reachable by cell "
                f"< {100 * basis['min']:.0f}%): exhaustive retrieval"
            )
        elif status == StageStatus.OK:
            request.cells = prediction.cell_ids
        else:
            # a weak classification (typical of small maps) would restrict the search to the
            # wrong cells: search everything, and say so
            request.fallback = (
                f"classification confidence {prediction.confidence:.2f} < {LOW_CONFIDENCE}: exhaustive retrieval"
            )
        return StageReport(
            Stage.CLASSIFY,
            status,
            prediction.confidence,
            _ms(t),
            detail={
                "top_cells": [
                    {"cell": c, "probability": p, "lat": la, "lon": lo}
                    for c, p, (la, lo) in zip(
                        prediction.cell_ids[:5], prediction.probabilities, prediction.centres_latlon
                    )
                ],
                **prediction.detail,
            },
        )

    def _retrieve(self, request: Request) -> StageReport:
        descriptor = self._descriptor(request)
        if descriptor is None:
            return StageReport(Stage.RETRIEVE, StageStatus.FAILED, reason=request.descriptor_failure)
        t = time.perf_counter()
        options, result, table = request.options, request.result, request.artifact.images
        # a prior keeps only candidates inside its radius: fetch more so enough survive
        wanted = max(options.top_k, self._rerank_k(request))
        k = min(len(table), wanted * (10 if options.prior else 1))
        try:
            hits = self.stages.index.search(
                request.map_ref,
                descriptor,
                k,
                request.cells,
                timeout_s=request.budget.left_s(),
                processing=options.query_processing,
            )
        except StageUnavailable as exc:
            return StageReport(
                Stage.RETRIEVE, StageStatus.FAILED, ms=_ms(t), reason=f"index stage unavailable: {exc.message}"
            )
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
            Candidate(
                int(i),
                table.path[i],
                float(table.lat[i]),
                float(table.lon[i]),
                float(s),
                distance_to_prior_m=None if d is None else float(d),
            )
            for i, s, d in zip(ids, sims, prior_dist)
        ]
        if request.fallback:
            detail["fallback"] = request.fallback
        result.timings_ms["search"] = _ms(t)
        if not len(ids):
            reason = (
                "no database image inside the prior's radius" if options.prior else "the map returned no candidates"
            )
            return StageReport(Stage.RETRIEVE, StageStatus.NO_MATCH, ms=_ms(t), reason=reason, detail=detail)
        radius_m = request.manifest.retrieval_radius_m
        confidence, margin = self._retrieval_confidence(request.artifact, ids, sims, radius_m)
        detail["margin"] = margin
        result.location = _image_location(table, int(ids[0]), radius_m, confidence, Stage.RETRIEVE)
        status = StageStatus.OK if confidence >= LOW_CONFIDENCE else StageStatus.LOW_CONFIDENCE
        return StageReport(Stage.RETRIEVE, status, confidence, _ms(t), detail=detail)

    def _rerank_k(self, request: Request) -> int:
        """Candidates re-ranking will verify (0 when it will not run): retrieval fetches at least these."""
        availability = request.manifest.stages.get(Stage.RERANK)
        if availability is None or not availability.available or not request.wants(Stage.RERANK):
            return 0
        return request.options.rerank_k or request.manifest.rerank.default_k

    def _rerank(self, request: Request) -> StageReport:
        result, options = request.result, request.options
        if not result.candidates:
            return StageReport(Stage.RERANK, StageStatus.SKIPPED, reason="retrieval gave no candidates to verify")
        t = time.perf_counter()
        k = self._rerank_k(request)
        by_id = {c.image_id: c for c in result.candidates}
        try:
            out = self.stages.rerank.verify(
                request.map_ref,
                request.rgb,
                [c.image_id for c in result.candidates[:k]],
                want_png=options.matches_png,
                timeout_s=request.budget.left_s(),
            )
        except StageUnavailable as exc:
            return StageReport(
                Stage.RERANK, StageStatus.FAILED, ms=_ms(t), reason=f"rerank stage unavailable: {exc.message}"
            )
        for v in out.candidates:
            by_id[v.image_id].inliers = v.inliers
        detail = {**out.detail, "k": k, "verified": sum(v.verified for v in out.candidates)}
        if out.matches_png:
            result.images["matches"] = out.matches_png
        result.timings_ms["rerank"] = _ms(t)
        best = out.candidates[0] if out.candidates else None
        if best is None or not best.verified:
            reason = (
                f"no candidate reached {out.detail.get('min_inliers')} verified inliers "
                f"(best {best.inliers if best else 0}); the retrieval answer stands"
            )
            return StageReport(Stage.RERANK, StageStatus.NO_MATCH, ms=_ms(t), reason=reason, detail=detail)
        # counts below the threshold are noise: only a verified candidate re-orders the list
        reranked = [by_id[v.image_id] for v in out.candidates]
        result.candidates = reranked + result.candidates[len(reranked) :]
        calibration = request.manifest.calibration.get(Stage.RERANK, {})
        # an uncalibrated map (its held-out answers were all right) reports their success rate
        confidence = out.confidence if is_calibration(calibration) else float(calibration.get("top1_correct") or 0.0)
        result.location = _image_location(
            request.artifact.images, best.image_id, request.manifest.rerank_radius_m, confidence, Stage.RERANK
        )
        status = StageStatus.OK if confidence >= LOW_CONFIDENCE else StageStatus.LOW_CONFIDENCE
        return StageReport(Stage.RERANK, status, confidence, _ms(t), detail=detail)

    def _refine(self, request: Request) -> StageReport:
        result, options = request.result, request.options
        if options.init_pose is None:
            rerank = request.reports.get(Stage.RERANK)
            if rerank is not None and rerank.status in (StageStatus.NO_MATCH, StageStatus.FAILED):
                return StageReport(
                    Stage.REFINE,
                    StageStatus.SKIPPED,
                    reason=f"re-ranking verified no candidate to start from ({rerank.status})",
                )
            if not result.candidates or result.location is None:
                return StageReport(Stage.REFINE, StageStatus.SKIPPED, reason="no candidate to start from")
        t = time.perf_counter()
        start_id = result.candidates[0].image_id if result.candidates else None
        previous = result.location
        budget = request.budget
        try:
            out = self.stages.pose.refine(
                request.map_ref,
                request.rgb,
                start_id,
                tuple(options.init_pose) if options.init_pose else None,
                self._query_intrinsics(request),
                budget_s=max(budget.left_s() - REFINE_RESPONSE_MARGIN_S, 0.0),
                want_png=options.matches_png,
                timeout_s=budget.left_s(),
                candidate_ids=[c.image_id for c in result.candidates],
                cancelled=budget.cancelled,
            )
        except StageUnavailable as exc:
            return StageReport(
                Stage.REFINE, StageStatus.FAILED, ms=_ms(t), reason=f"pose stage unavailable: {exc.message}"
            )
        except InvalidOption as exc:
            return StageReport(Stage.REFINE, StageStatus.SKIPPED, ms=_ms(t), reason=exc.message)
        detail = dict(out.detail)
        if detail.get("intrinsics_source") == IntrinsicsSource.EXIF:
            detail["exif_focal"] = {"focal_px": request.exif_focal.focal_px, "from": request.exif_focal.basis}
        method = RefineMethod(detail.get("method", RefineMethod.MCLOC))
        if method is not RefineMethod.MCLOC:
            pnp = self._pnp_answer(request, out, method, detail, t)
            if pnp is not None:
                return pnp
        if "pnp_refused" in detail:  # MCLoc from the request's pose after PnP refused the candidates
            # whatever MCLoc then makes of it, the refusal is evidence against the previous answer
            detail["pnp_refused"]["revised"] = _revise_after_pnp_refusal(previous, detail["pnp_refused"]).lstrip()
        if not math.isfinite(out.score):
            # nothing was scored (the scene is not in view from the initial pose, or the budget ran
            # out before the first step): there is no refined pose to report, only why
            return StageReport(
                Stage.REFINE,
                StageStatus.TIMEOUT if out.status == "timeout" else StageStatus.NO_MATCH,
                0.0,
                _ms(t),
                reason=str(out.detail.get("message") or "no pose was scored"),
                detail=detail,
            )
        scene = request.manifest.scene
        pose = geo_pose(scene.geo, out.qvec, out.tvec)
        pose.update(score=out.score, steps=out.steps, status=out.status, method=method.value)
        if out.render_png:
            result.images["render"] = out.render_png
        result.timings_ms["refine"] = _ms(t)
        if out.status == "ok":  # the schedule ran to its end (or converged early)
            from_candidate = detail.get("init") != REQUEST_INIT  # a start the calibration describes
            accuracy, confidence = _refine_accuracy(
                request.manifest, method, detail, out.score, previous, pose["lat"], pose["lon"], from_candidate
            )
            pose["orientation_accuracy_deg"] = _refine_orientation_accuracy(
                request.manifest, method, detail, out.score, from_candidate
            )
            status = StageStatus.OK if confidence >= LOW_CONFIDENCE else StageStatus.LOW_CONFIDENCE
            coord = latlon_to_utm(pose["lat"], pose["lon"])
            result.location = Location(
                pose["lat"],
                pose["lon"],
                coord.to_dict(),
                accuracy_m=accuracy,
                confidence=confidence,
                stage=Stage.REFINE,
                height=pose["height"],
            )
            result.pose = pose
            return StageReport(Stage.REFINE, status, confidence, _ms(t), detail=detail)
        # not converged (or out of time): the pose is reported as what it is; the location of
        # the previous stage stands
        pose["orientation_accuracy_deg"] = None
        result.pose = pose
        reason = (
            "budget spent before convergence"
            if out.status == "timeout"
            else out.detail.get("message", "did not converge")
        )
        return StageReport(
            Stage.REFINE,
            StageStatus.TIMEOUT if out.status == "timeout" else StageStatus.LOW_CONFIDENCE,
            out.confidence * (previous.confidence if previous else 1.0),
            _ms(t),
            reason=reason,
            detail=detail,
        )

    @staticmethod
    def _query_intrinsics(request: Request) -> dict | None:
        """The query camera for the pose stage, with its source: the request's, else the
        photo's EXIF focal length, else none (the pose stage assumes or estimates one)."""
        if request.options.intrinsics is not None:
            return {**request.options.intrinsics.model_dump(), "source": IntrinsicsSource.REQUEST.value}
        if request.exif_focal is not None:
            height, width = request.rgb.shape[:2]
            return {**request.exif_focal.camera(width, height).to_dict(), "source": IntrinsicsSource.EXIF.value}
        return None

    def _pnp_answer(self, request: Request, out, method: RefineMethod, detail: dict, t: float) -> StageReport | None:
        """The answer of a PnP pose (None when MCLoc refined it further: the MCLoc path reports
        that). A pose PnP cannot trust is no answer: the previous stage's location stands."""
        result, previous = request.result, request.result.location
        if out.status != "ok":
            stands = f"; the {previous.stage} answer stands" if previous else ""
            return StageReport(
                Stage.REFINE,
                StageStatus.LOW_CONFIDENCE,
                0.0,
                _ms(t),
                reason=f"PnP: {detail.get('message', 'no pose')}{stands}{_revise_after_pnp_refusal(previous, detail)}",
                detail=detail,
            )
        if method is RefineMethod.PNP_MCLOC:
            return None
        result.timings_ms["refine"] = _ms(t)
        # until the pose becomes the location, the previous answer's confidence is the report's
        confidence = previous.confidence if previous else 0.0
        status = StageStatus.OK if confidence >= LOW_CONFIDENCE else StageStatus.LOW_CONFIDENCE
        fields = dict(
            score=out.score,
            steps=out.steps,
            status=out.status,
            method=method.value,
            orientation_accuracy_deg=detail.get("orientation_accuracy_deg"),
        )
        if out.render_png:
            result.images["render"] = out.render_png
        if detail.get("frame") == PoseFrame.MODEL:
            # no geo-registration: the pose is given in the model's frame, the location stays
            result.pose = {**model_frame_pose(out.qvec, out.tvec), **fields}
            return StageReport(
                Stage.REFINE, status, confidence, _ms(t), reason=detail.get("frame_note", ""), detail=detail
            )
        pose = {**geo_pose(request.manifest.sfm.geo, out.qvec, out.tvec), **fields}
        result.pose = pose
        if detail.get("accuracy_m") is None:
            reason = (
                f"{detail.get('accuracy_note', 'PnP accuracy not calibrated')}; the previous stage's location stays"
            )
            return StageReport(Stage.REFINE, status, confidence, _ms(t), reason=reason, detail=detail)
        accuracy, confidence = _refine_accuracy(
            request.manifest, method, detail, out.score, previous, pose["lat"], pose["lon"], from_candidate=True
        )
        status = StageStatus.OK if confidence >= LOW_CONFIDENCE else StageStatus.LOW_CONFIDENCE
        coord = latlon_to_utm(pose["lat"], pose["lon"])
        result.location = Location(
            pose["lat"], pose["lon"], coord.to_dict(), accuracy, confidence, Stage.REFINE, height=pose["height"]
        )
        return StageReport(Stage.REFINE, status, confidence, _ms(t), detail=detail)

    @staticmethod
    def _retrieval_confidence(artifact: MapArtifact, ids, sims, radius_m: float) -> tuple[float, float]:
        """Calibrated P(top-1 within the map's radius) from the similarity margin between the top
        candidate and the best candidate farther than that from it (the feature the builder fit)."""
        margin = retrieval_margin(artifact.images, ids, sims, radius_m)
        calibration = artifact.manifest.calibration.get(Stage.RETRIEVE)
        if not is_calibration(calibration):
            return 0.0, margin
        return Calibration.from_dict(calibration).probability(margin=margin), margin

    @staticmethod
    def _overall_status(result: LocalizeResult) -> AnswerStatus:
        if result.location is None:
            unanswered = [r for r in result.stages if r.status in UNANSWERED]
            return AnswerStatus.FAILED if unanswered else AnswerStatus.NO_MATCH
        if any(r.status in UNANSWERED for r in result.stages):
            return AnswerStatus.DEGRADED  # a finer stage was wanted but is down or out of budget
        if result.location.confidence < LOW_CONFIDENCE:  # a later stage may have revised it (PnP refusing)
            return AnswerStatus.LOW_CONFIDENCE
        produced = result.report(result.location.stage)
        return AnswerStatus(produced.status)


def _image_location(table, i: int, accuracy_m: float, confidence: float, stage: Stage) -> Location:
    """The location of database image ``i`` as a stage's answer."""
    return Location(
        float(table.lat[i]),
        float(table.lon[i]),
        {
            "east": float(table.east[i]),
            "north": float(table.north[i]),
            "zone": int(table.zone[i]),
            "letter": table.letter[i],
        },
        accuracy_m=accuracy_m,
        confidence=confidence,
        stage=stage,
    )


def _refine_accuracy(
    manifest,
    method: RefineMethod,
    detail: dict,
    score: float,
    previous: Location | None,
    lat: float,
    lon: float,
    from_candidate: bool,
) -> tuple[float, float]:
    """A refined pose's (accuracy_m, confidence) at (``lat``, ``lon``): the one rule for every
    refine answer, by what made the pose. The confidence is always the start's (the previous
    stage's: a wrong start makes a wrong pose) times the share of right starts the radius holds for.

    * PnP made it (``pnp``; ``pnp+mcloc``: MCLoc from PnP's pose) and the map calibrated PnP's
      accuracy: PnP's radius (its own pose covariance scaled by the factor its held-out database
      images needed, ``services/pose/sfm_map.py``) plus the distance MCLoc then moved the pose
      (the triangle inequality), at the coverage of that factor. PnP answers only poses its trust
      checks passed; a refused one leaves the previous answer standing (:meth:`Cascade._pnp_answer`).
    * MCLoc from the previous stage's candidate and the map has a refine calibration (``index_builder/refine_calibration.py``)
      fit on the schedule this refinement ran (``detail["schedule"]``): the split-conformal radius
      for this score, which ``coverage`` of refinements from a right start stay within. (MCLoc
      from a PnP pose whose accuracy the map could not calibrate runs ``cpu-near``, not the
      calibrated schedule, and so takes the next rule.)
    * Otherwise nothing says the refinement got closer than its start, and it may have drifted
      (a demo query once came back 42.5 m off stating 1.0 m): the truth lies within the
      previous radius of the previous location with the previous confidence, so within that
      radius plus the distance the answer moved from it (the triangle inequality).
    """
    start_confidence = previous.confidence if previous else 0.0
    pnp = {RefineMethod.PNP: detail, RefineMethod.PNP_MCLOC: detail.get("pnp", {})}.get(method, {})
    if from_candidate and pnp.get("accuracy_m") is not None:
        # MCLoc's detail says how far it moved from its start, here PnP's pose
        moved = float(detail.get("moved_m", 0.0)) if method is RefineMethod.PNP_MCLOC else 0.0
        start_confidence = _confidence_after_pnp(start_confidence, True, pnp.get("acceptance"))
        return float(pnp["accuracy_m"]) + moved, start_confidence * float(pnp["accuracy_coverage"])
    radius = _refine_calibration_radius(manifest, detail, from_candidate, "accuracy")
    if radius is not None:
        return float(radius.radius(score)), start_confidence * radius.coverage
    if previous is None:
        return manifest.retrieval_radius_m, 0.0
    moved = float(haversine_m(previous.lat, previous.lon, lat, lon))
    return previous.accuracy_m + moved, start_confidence


def _refine_orientation_accuracy(
    manifest, method: RefineMethod, detail: dict, score: float, from_candidate: bool
) -> float | None:
    """A refined pose's orientation accuracy (degrees), by the rules of :func:`_refine_accuracy`
    for the position, or None where nothing measured it: PnP's calibrated one plus the angle MCLoc
    then turned the pose (rotation angles obey the triangle inequality too); MCLoc's from the
    map's refine calibration on this schedule (its held-out runs' rotation errors per score bin);
    none for MCLoc from the request's pose or on a map calibrated before rotations were."""
    if method is RefineMethod.PNP_MCLOC:
        pnp = detail.get("pnp", {}).get("orientation_accuracy_deg")
        return None if pnp is None else float(pnp) + float(detail.get("turned_deg", 0.0))
    radius = _refine_calibration_radius(manifest, detail, from_candidate, "orientation_accuracy")
    return None if radius is None else float(radius.radius(score))


def _refine_calibration_radius(manifest, detail: dict, from_candidate: bool, key: str) -> AccuracyRadius | None:
    """The map's refine calibration's radius ``key`` (``accuracy``, metres; ``orientation_accuracy``,
    degrees) where it describes this MCLoc refinement, else None: the calibration maps one MCLoc
    schedule's scores to radii (a map built by an older vloc may hold another's), from a
    candidate's pose, so only a refinement by that schedule from such a start may use it."""
    calibration = manifest.calibration.get(Stage.REFINE) or {}
    if from_candidate and key in calibration and calibration.get("schedule") == detail.get("schedule"):
        return AccuracyRadius.from_dict(calibration[key])
    return None


def _revise_after_pnp_refusal(previous: Location | None, pnp_detail: dict) -> str:
    """PnP refused a pose from the previous answer's candidates: revise that answer's confidence
    by the map's measured refusal rates (:func:`_confidence_after_pnp`); the words saying so."""
    acceptance = pnp_detail.get("acceptance")
    if previous is None or not acceptance or not acceptance["right"]["of"]:
        return ""
    stated = previous.confidence
    previous.confidence = _confidence_after_pnp(stated, False, acceptance)
    right, wrong = acceptance["right"], acceptance["wrong"]
    of_wrong = (
        f"{wrong['of'] - wrong['accepted']} of {wrong['of']} wrong candidates"
        if wrong
        else "wrong candidates (taken to be always)"
    )
    return (
        f" at confidence {previous.confidence:.2f} (was {stated:.2f}: PnP refused "
        f"{right['of'] - right['accepted']} of {right['of']} held-out database images and {of_wrong})"
    )


def _confidence_after_pnp(confidence: float, accepted: bool, acceptance: dict | None) -> float:
    """P(the previous answer is right | PnP accepted, or refused, a pose from its candidates), by
    Bayes on the rates the map measured, each by Laplace's rule of succession over its counts
    (``SfmLocalizer``'s ``acceptance``): right candidates are accepted as often as the held-out
    database images' own were, wrong ones as often as the images most like them beyond the
    retrieval radius were. A map built before the wrong rate was measured: a refusal takes wrong
    candidates to be always refused (overstating the evidence against the answer rather than its
    confidence) and an acceptance leaves the confidence as it was."""
    if not acceptance or not acceptance["right"]["of"]:
        return confidence
    wrong = acceptance["wrong"]
    if wrong is None and accepted:
        return confidence

    def accepted_share(counts: dict) -> float:
        return (counts["accepted"] + 1) / (counts["of"] + 2)

    if_right = accepted_share(acceptance["right"])
    if_wrong = accepted_share(wrong) if wrong else 0.0
    if not accepted:
        if_right, if_wrong = 1.0 - if_right, 1.0 - if_wrong
    return confidence * if_right / (confidence * if_right + (1.0 - confidence) * if_wrong)


def _cell_accuracy(cell_m: float, confidence: float) -> float:
    """A cell answer is at best the cell's half-diagonal away; a weak one could be a
    neighbouring cell: widen the radius as agreement drops."""
    return float(cell_m * (np.sqrt(2) / 2) * (1.0 + 2.0 * (1.0 - confidence)))


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 2)
