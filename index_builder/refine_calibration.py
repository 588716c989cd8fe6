"""Build step for the refine stage's accuracy: a split-conformal radius over MCLoc's own score.

A converged render-and-compare says nothing about how far it is from the truth: a demo query
came back 42.5 m off stating 1.0 m. What the map can measure about itself: held-out posed
database images, perturbed as queries differ (exposure, colour, blur, noise, an occluder: not
the framing, which would change the intrinsics), each refined from the pose of the nearest
*other* posed database image (where a right retrieval would start it). The distance from the
refined camera centre to the image's true one, against the final score, gives an
:class:`services.common.calibration.AccuracyRadius` per score bin (lower scores are better
matches): the radius a refined pose with that score lies within for ``coverage`` of the runs
that started from the right place. The cascade states it with confidence
``previous confidence x coverage`` (a refinement from a wrong start is only as right as that
start, which the earlier stage's confidence already prices).
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from index_builder.pseudo_queries import apply_perturbation, draw_perturbation
from services.common.calibration import AccuracyRadius
from services.common.errors import InvalidInput
from services.common.geometry import Camera, Pose, pose_errors
from services.common.mapstore import ImageTable

log = logging.getLogger("vloc.build")
REFINE_COVERAGE = 0.8  # with a dozen runs at build time, 0.9 would leave a single score bin
DEFAULT_REFINE_CALIBRATION_RUNS = 0  # each is a full MCLoc run (seconds): opt in (the demo does)
PHOTOMETRIC_STRENGTH = 0.6


def calibrate_refine(
    scene_path: Path,
    up,
    table: ImageTable,
    load,
    runs: int,
    preset: str,
    scale: float,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """``runs`` refinements of held-out posed images (``load(i)`` decodes image ``i``); the
    manifest's ``calibration[Stage.REFINE]``: the radius, its coverage and what it was fit on."""
    from services.pose.mcloc import get_preset, refine
    from services.pose.render import load_scene

    posed = np.flatnonzero([table.has_pose(i) for i in range(len(table))])
    if len(posed) < 2:
        return {"kind": "none", "reason": "refine calibration needs at least two posed database images"}
    scene = load_scene(scene_path, up=up)
    rng = np.random.default_rng(seed)
    centres = np.array([Pose(tuple(table.qvec[i]), tuple(table.tvec[i])).center for i in posed])
    errors, rotation_errors, scores, seconds = [], [], [], []
    chosen = rng.choice(len(posed), size=min(runs, len(posed)), replace=False)
    for k in tqdm(chosen, desc="refine calibration", unit="run", disable=not progress, dynamic_ncols=True):
        i = int(posed[k])
        gaps = np.linalg.norm(centres - centres[k], axis=1)
        gaps[k] = np.inf
        j = int(posed[int(np.argmin(gaps))])
        rgb = load(i)
        p = draw_perturbation(rgb.shape, rng, PHOTOMETRIC_STRENGTH)
        # the framing and resolution stay: the database camera's intrinsics must still hold
        p = replace(p, crop=(0, 0, rgb.shape[1], rgb.shape[0]), scale=1.0)
        query = apply_perturbation(rgb, p, rng)
        camera = Camera.from_dict(table.cameras[i])
        if (camera.width, camera.height) != (query.shape[1], query.shape[0]):
            camera = camera.resized(query.shape[1], query.shape[0])
        start = Pose(tuple(table.qvec[j]), tuple(table.tvec[j]))
        t = time.perf_counter()
        result = refine(query, camera, start, scene, preset=preset, seed=0, scale=scale)
        seconds.append(time.perf_counter() - t)
        if not np.isfinite(result.score):
            continue  # nothing was scored: the cascade reports no refined pose for such a run
        position_error, rotation_error = pose_errors(result.pose, Pose(tuple(table.qvec[i]), tuple(table.tvec[i])))
        errors.append(position_error)
        rotation_errors.append(rotation_error)
        scores.append(float(result.score))
    try:
        radius = AccuracyRadius.fit(
            errors, REFINE_COVERAGE, scores=scores, feature="score", bins=3, higher_is_better=False
        )
        # the same runs' rotation errors (degrees) by the same rule: a converged refinement says
        # nothing of its orientation either (an init pose 140 deg off once came back stating 2 deg)
        orientation = AccuracyRadius.fit(
            rotation_errors, REFINE_COVERAGE, scores=scores, feature="score", bins=3, higher_is_better=False
        )
    except InvalidInput as exc:
        return {"kind": "none", "reason": f"refine calibration: {exc.message}", "runs": len(errors)}
    log.info(
        "refine calibration: %d runs (%.1f s each), errors median %.2f m / %.2f deg, %d%% radii %s m, %s deg",
        len(errors),
        float(np.mean(seconds)),
        float(np.median(errors)),
        float(np.median(rotation_errors)),
        round(100 * REFINE_COVERAGE),
        ", ".join(f"{r:.2f}" for r in radius.radii_m),
        ", ".join(f"{r:.2f}" for r in orientation.radii_m),
    )
    return {
        "kind": "none",
        "reason": "the refine stage's confidence is the previous stage's times the radius's coverage",
        "method": "refinements of perturbed held-out posed database images from their nearest neighbour's pose",
        "preset": preset,
        # the scores are this schedule's: the cascade uses the radii only for refinements by it
        "schedule": get_preset(preset).schedule_key,
        "runs": len(errors),
        "errors_m": [round(e, 3) for e in errors],
        "errors_deg": [round(e, 3) for e in rotation_errors],
        "scores": scores,
        "accuracy": radius.to_dict(),
        "orientation_accuracy": orientation.to_dict(),  # its radii in degrees
    }
