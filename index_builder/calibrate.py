"""``vloc calibrate``: re-fit a map's confidence calibrations on geotagged queries.

The build calibrates on pseudo-queries of the map's own images (docs/calibration.md); it cannot
see where a deployed server's queries will stand or under which season, so on some maps its
confidences are off (the demo town's retrieval under-confident by 0.27, Nordland's winter
queries over-confident). Queries taken apart from the database (another traversal, other
photographers, another season) are what a deployed server sees; fitted on them, the confidences
say how often the answer is right.

Each stage's new curve is fit on the queries with the map's curve as its prior
(:meth:`services.common.calibration.Calibration.updated`): the map's curve counts as some number
of extra queries, chosen by cross-validation on the queries themselves, so ten queries that agree
with the build leave its curve nearly as it was and many that disagree replace it.

The result is a new map version, published like a build: the source version's files are
hard-linked into it (nothing is re-extracted), ``dnc.npz`` is rewritten with the new D&C
calibration, and the manifest records where each calibration came from and how much the map's
curve weighed. The source version stays as it was, so a bad calibration is undone by pointing
``CURRENT`` back.

Re-fitted: retrieval (margin -> P(top image within 25 m)), D&C (agreement, margin -> P(top cell
within 25 m)) and, where the map has local features, re-ranking (inliers of the best verified
candidate and its place margin -> P(within 25 m), the radius the stage then states). Re-ranking
extracts each query's local features: the slow part.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from index_builder.build import POSITIVE_RADIUS_M, extract_dataset
from index_builder.evaluate import query_cell_distances, query_margins, run_retrieval, verify_top_k
from services.common.calibration import Calibration, is_calibration
from services.common.datasets import Dataset, load_dataset
from services.common.errors import InvalidInput
from services.common.manifest import DnCSection
from services.common.mapstore import MapArtifact, MapWriter
from services.contracts.stages import Stage
from services.descriptor.service import extractor_for
from services.index.dnc import DnCModel, confidence_features
from services.rerank.calibration import RERANK_TRANSFORMS, evidence_columns

log = logging.getLogger("vloc.calibrate")
RETRIEVAL_K = 20  # candidates the margin looks at, as the build's leave-one-out calibration
MIN_QUERIES = 10  # fewer cannot fit even the two retrieval parameters with any trust


@dataclass
class StageCalibration:
    stage: Stage
    queries: int
    right: float  # fraction of the queries whose answer was within the radius
    mean_before: float  # mean confidence under the map's calibration
    mean_after: float  # ... under the re-fitted one (in-sample: evaluate on other queries)
    calibration: dict
    # the queries were all one outcome, so the map's curve stays as it is (as built, or as an
    # earlier `vloc calibrate` left it, whose prior_weight its calibration still carries)
    kept: bool = False


@dataclass
class CalibrationResult:
    artifact: MapArtifact  # the new version
    source_version: str
    stages: list[StageCalibration]

    def format(self) -> str:
        lines = [
            f"map {self.artifact.name}: {self.source_version} -> {self.artifact.version}",
            "| stage | queries | right | mean confidence before | after (in-sample) | map's curve weighed as |",
            "|---|---|---|---|---|---|",
        ]

        def shown(value: float) -> str:
            return "no curve" if np.isnan(value) else f"{value:.2f}"

        def weighed(stage: StageCalibration) -> str:
            return "its curve kept" if stage.kept else f"{stage.calibration['prior_weight']:g} queries"

        lines += [
            f"| {s.stage} | {s.queries} | {100 * s.right:.0f}% | {shown(s.mean_before)} | {shown(s.mean_after)} "
            f"| {weighed(s)} |"
            for s in self.stages
        ]
        return "\n".join(lines)


def _refit(
    map_curve: Calibration | None,
    features: dict[str, np.ndarray],
    right: np.ndarray,
    source: str,
    transforms: dict[str, str] | None = None,
) -> tuple[Calibration, dict]:
    """The queries' curve with the map's own as its prior (:meth:`Calibration.updated`), or
    fit on them alone on a map whose stage has none; and what the manifest says of it."""
    if map_curve is None:
        curve, strength = Calibration.fit(features, right, transforms), 0.0
        prior = "the map had no curve for this stage"
    else:
        curve, strength = map_curve.updated(features, right, transforms)
        prior = f"the map's curve weighed as {strength:g} of them (chosen by cross-validation on them)"
    return curve, {"method": f"{len(right)} geotagged queries ({source}); {prior}", "prior_weight": strength}


@dataclass
class QueryEvidence:
    """One stage's evidence on geotagged queries, by its calibration's feature names, and whether
    each query's answer was right: what a curve is fit on, and judged on."""

    features: dict[str, np.ndarray]
    right: np.ndarray

    def take(self, rows) -> QueryEvidence:
        return QueryEvidence({k: v[rows] for k, v in self.features.items()}, self.right[rows])


def retrieval_evidence(artifact: MapArtifact, run) -> QueryEvidence:
    """The retrieve stage's: its similarity margin, right = top image within 25 m."""
    rows, margins = query_margins(artifact.images, run, POSITIVE_RADIUS_M)
    return QueryEvidence({"margin": margins}, run.distances[rows, 0] <= POSITIVE_RADIUS_M)


def dnc_evidence(model: DnCModel, queries, descriptors: np.ndarray) -> QueryEvidence:
    """D&C's: agreement and margin, right = the top cell's centre within its localized radius."""
    prediction = model.predict(descriptors, top_n=1)
    distances = query_cell_distances(model, prediction.cells, queries)
    return QueryEvidence(
        confidence_features(prediction.agreement, prediction.margin, model.cells.n_groups),
        distances[:, 0] <= model.config.localized_radius_m,
    )


def rerank_evidence_of(artifact: MapArtifact, queries, run, progress: bool) -> QueryEvidence:
    """As the cascade does: verify the top ``default_k`` candidates, the best verified one is the
    answer. The list's evidence (the best's inliers, its margin over the best rival place), right
    = the best within 25 m (the radius the stage states, so its accuracy_m and confidence agree)."""
    evidence, right = [], []
    for row, ids, result in verify_top_k(artifact, queries, run, artifact.manifest.rerank.default_k, progress):
        best = result.candidates[0]
        evidence.append(result.detail["evidence"])
        right.append(float(run.distances[row, ids.index(best.image_id)]) <= POSITIVE_RADIUS_M)
    return QueryEvidence(evidence_columns(evidence), np.asarray(right, dtype=bool))


def _fit_retrieval(artifact: MapArtifact, run, source: str) -> StageCalibration:
    seen = retrieval_evidence(artifact, run)
    features, right = seen.features, seen.right
    old = artifact.manifest.calibration.get(Stage.RETRIEVE, {})
    map_curve = Calibration.from_dict(old) if is_calibration(old) else None
    fitted, said = _refit(map_curve, features, right, source)
    new = {**fitted.to_dict(), **said, "radius_m": POSITIVE_RADIUS_M}
    before = map_curve.probability(**features) if map_curve is not None else np.nan
    return StageCalibration(
        Stage.RETRIEVE,
        len(right),
        float(right.mean()),
        float(np.mean(before)),
        float(np.mean(fitted.probability(**features))),
        new,
    )


def _fit_dnc(model: DnCModel, queries, descriptors: np.ndarray, source: str) -> StageCalibration:
    seen = dnc_evidence(model, queries, descriptors)
    before = model.calibration.probability(**seen.features) if model.calibration is not None else np.nan
    new, said = _refit(model.calibration, seen.features, seen.right, source)
    model.calibration = new
    model.report["calibrated_on"] = source
    return StageCalibration(
        Stage.CLASSIFY,
        len(seen.right),
        float(seen.right.mean()),
        float(np.mean(before)),
        float(np.mean(new.probability(**seen.features))),
        {**new.to_dict(), **said},
    )


def _fit_rerank(artifact: MapArtifact, queries, run, source: str, progress: bool) -> StageCalibration:
    seen = rerank_evidence_of(artifact, queries, run, progress)
    features, right = seen.features, seen.right
    old = artifact.manifest.calibration.get(Stage.RERANK, {})
    map_curve = Calibration.from_dict(old) if is_calibration(old) else None
    before = map_curve.probability(**features) if map_curve is not None else np.nan
    if right.min() == right.max():  # a curve needs both outcomes: keep the map's as it is
        log.warning(
            "rerank: all %d answers were %s; its calibration stays as the map has it",
            len(right),
            "right" if right[0] else "wrong",
        )
        mean = float(np.mean(before))
        return StageCalibration(Stage.RERANK, len(right), float(right.mean()), mean, mean, old, kept=True)
    # the build's report stays; its curve (and "reason": why it had none) is replaced
    kept = {
        key: value for key, value in old.items() if key not in ("reason", "kind", "intercept", "slope", "num_samples")
    }
    fitted, said = _refit(map_curve, features, right, source, RERANK_TRANSFORMS)
    new = {
        **kept,
        **fitted.to_dict(),
        **said,
        "samples": len(right),
        "top1_correct": float(right.mean()),
        "accuracy_m": POSITIVE_RADIUS_M,
    }
    after = Calibration.from_dict(new).probability(**features)
    return StageCalibration(
        Stage.RERANK, len(right), float(right.mean()), float(np.mean(before)), float(np.mean(after)), new
    )


def _link_or_copy(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)  # map files are never modified in place, so sharing them is safe
    except OSError:  # a filesystem without hard links: same bytes, more disk
        shutil.copy2(source, target)


def calibrate_map(
    maps_dir: Path,
    name: str,
    queries_path: Path | Dataset,
    version: str | None = None,
    progress: bool = True,
    publish: bool = True,
) -> CalibrationResult:
    artifact = MapArtifact.open(maps_dir, name, version)
    queries = load_dataset(queries_path)
    if isinstance(queries_path, Dataset):  # a caller's selection of a folder's or a CSV's queries
        queries_path = f"a selection of {queries.root}"
    for problem in queries.problems:
        log.warning("skipped query %s", problem)
    if len(queries) < MIN_QUERIES:
        raise InvalidInput(
            f"{queries_path}: {len(queries)} usable geotagged queries; calibration needs at least {MIN_QUERIES}",
            queries=len(queries),
        )
    source = f"{queries_path}, against {artifact.version}"
    descriptors = extract_dataset(queries, extractor_for(artifact), progress, desc="queries")
    run = run_retrieval(artifact, queries, descriptors, RETRIEVAL_K, POSITIVE_RADIUS_M)
    stages = [_fit_retrieval(artifact, run, source)]
    model = (
        DnCModel.load(artifact.path(DnCSection.MODEL_FILE))
        if artifact.manifest.stages[Stage.CLASSIFY].available
        else None
    )
    if model is not None:
        stages.append(_fit_dnc(model, queries, descriptors, source))
    if artifact.manifest.stages[Stage.RERANK].available:
        stages.append(_fit_rerank(artifact, queries, run, source, progress))
    for stage in stages:
        if stage.right in (0.0, 1.0):
            log.warning(
                "%s: every query was %s, so the calibration cannot learn when the answer fails; add queries "
                "of the other kind",
                stage.stage,
                "right" if stage.right else "wrong",
            )

    fields = artifact.manifest.model_dump(exclude={"name", "version", "created_at", "files"})
    # classify's calibration lives in dnc.npz (and the manifest's dnc section), written below
    fields["calibration"] = {
        **fields["calibration"],
        **{s.stage: s.calibration for s in stages if s.stage in (Stage.RETRIEVE, Stage.RERANK)},
    }
    fields["source"] = {
        **fields.get("source", {}),
        "calibrated": {"from_version": artifact.version, "queries": str(queries_path), "count": len(queries)},
    }
    with MapWriter(maps_dir, name) as writer:
        for relpath in artifact.manifest.files:
            if not (model is not None and relpath == DnCSection.MODEL_FILE):
                _link_or_copy(artifact.path(relpath), writer.dir / relpath)
        if model is not None:
            fields["dnc"] = {**fields["dnc"], **model.save(writer.dir / DnCSection.MODEL_FILE)}
        writer.publish(fields, make_current=publish)
    new = MapArtifact.open(maps_dir, name, writer.version)
    log.info("published %s/%s: calibrations re-fitted on %d queries", name, new.version, len(queries))
    return CalibrationResult(new, artifact.version, stages)
