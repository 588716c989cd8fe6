"""Pose evaluation of the PnP localizer: leave-one-out on a set of photos (each localized
against a model built from the others, compared with its pose in the model of all, the two
models aligned by their shared cameras), and pose recall at the field's thresholds."""

from __future__ import annotations

import logging
import math
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from index_builder.sfm import incremental_model, localize_held_out, scene_distance
from services.common.geometry import Pose, pose_errors
from services.common.images import read_image_file
from services.contracts.stages import Stage
from services.pose.sfm_features import SfmFeatureKind, SiftSfmFeatures

log = logging.getLogger("vloc.eval_pose")

# (metres, degrees): the thresholds of the visual localization benchmarks (Aachen, Cambridge)
POSE_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def pose_recall(errors: list[tuple[float, float]], thresholds=POSE_THRESHOLDS) -> dict[str, float]:
    """Share of (position m, angle deg) errors within each threshold pair; a failed query
    (``nan``) counts as outside every one."""
    values = np.array(errors, dtype=np.float64).reshape(-1, 2)
    out = {}
    for metres, degrees in thresholds:
        inside = (values[:, 0] <= metres) & (values[:, 1] <= degrees)
        out[f"{metres:g}m_{degrees:g}deg"] = float(inside.mean()) if len(values) else 0.0
    return out


@dataclass
class LeaveOneOut:
    name: str
    inliers: int
    correspondences: int
    position_error: float  # in units of the median camera-to-scene distance of the full model
    angle_deg: float
    focal_error: float  # relative to the full model's focal length
    predicted_sigma: float  # the pose's own position std, same units
    reason: str = ""
    # extraction (by feature name), matching, lifting, ransac, fold and fold_cpu (s)
    timings: dict[str, float] = field(default_factory=dict)
    intrinsics: str = ""  # the camera hypothesis PnP kept: estimated, or the database camera's


def leave_one_out(
    root: Path,
    names: list[str],
    folds: list[str] | None = None,
    progress: bool = True,
    kind: SfmFeatureKind | None = None,
):
    """The model of all ``names`` (paths under ``root``) from ``kind``'s features (None: SIFT),
    then for each of ``folds`` (default: all) the model of the others (same features and matches, mapping restricted to them) and
    the held-out photo localized in it by PnP, unknown intrinsics, every other image a
    candidate; errors against its pose in the model of all, the two aligned by their shared
    cameras. Returns (results, scene distance in model units, the wall and CPU seconds that built
    the model of all as ``{"wall", "cpu"}``, the images it registered, its 3D points)."""
    with tempfile.TemporaryDirectory(prefix="vloc-loo-") as work:
        t, cpu = time.perf_counter(), time.process_time()
        kind = kind or SiftSfmFeatures()
        model = incremental_model(root, names, Path(work), progress=progress, kind=kind)
        build_s = {"wall": time.perf_counter() - t, "cpu": time.process_time() - cpu}
        scale = scene_distance(model)
        results = []
        for name in tqdm(folds or names, desc="leave-one-out", unit="fold", disable=not progress):
            row = names.index(name)
            t, cpu = time.perf_counter(), time.process_time()
            if row not in model.poses:
                results.append(
                    LeaveOneOut(name, 0, 0, math.nan, math.nan, math.nan, math.nan, "not in the model of all")
                )
                continue
            others = [i for i in range(len(names)) if i != row]
            held = localize_held_out(model, row, read_image_file(root / name), others, len(others), kind)
            result = held.result
            timings = {
                **(result.seconds if result else {}),
                "fold": time.perf_counter() - t,
                "fold_cpu": time.process_time() - cpu,
            }
            if held.reason:
                results.append(
                    LeaveOneOut(
                        name,
                        result.inliers if result else 0,
                        result.correspondences if result else 0,
                        math.nan,
                        math.nan,
                        math.nan,
                        math.nan,
                        held.reason,
                        timings,
                    )
                )
                continue
            true_focal = model.cameras[row].fx
            results.append(
                LeaveOneOut(
                    name,
                    result.inliers,
                    result.correspondences,
                    held.position_error / scale,
                    held.angle_deg,
                    abs(result.camera.fx - true_focal) / true_focal,
                    result.position_sigma * held.units / scale,
                    "",
                    timings,
                    result.intrinsics,
                )
            )
        return results, scale, build_s, len(model.poses), len(model.features.point_ids)


def pose_report(artifact, queries, results) -> dict | None:
    """Pose errors of the cascade's refined answers against the queries' poses (COLMAP
    world-to-camera columns of the query CSV, in the map's frame): recall at
    :data:`POSE_THRESHOLDS` in a metric (geo-registered) frame; in an SfM model's own frame,
    errors relative to the model's median camera-to-scene distance. None without query poses."""
    posed = [(q, r) for q, r in zip(queries.records, results) if q.qvec is not None and q.tvec is not None]
    if not posed:
        return None
    sfm = artifact.manifest.sfm
    metric = sfm is None or sfm.registered
    unit = 1.0 if metric else float(sfm.localization["scene_distance"])
    errors, per_query = [], []
    for q, result in posed:
        if result.pose is None:
            errors.append((math.nan, math.nan))
            per_query.append({"query": q.path, "method": None})
            continue
        w2c = result.pose["world_to_camera"]
        position, angle = pose_errors(Pose(tuple(w2c["qvec"]), tuple(w2c["tvec"])), Pose(q.qvec, q.tvec))
        errors.append((position / unit, angle))
        refine = result.report(Stage.REFINE).detail or {}  # a pose is the refine stage's
        per_query.append(
            {
                "query": q.path,
                "method": result.pose.get("method"),
                # the camera the pose assumed: the request's, EXIF, the database's, or estimated
                "intrinsics": refine.get("intrinsics_source"),
                "error": position / unit,
                "angle_deg": angle,
            }
        )
    report = {
        "queries": len(posed),
        "refined": sum(e[0] == e[0] for e in errors),
        "frame": "metres" if metric else "relative to the median camera-to-scene distance",
        "intrinsics": dict(Counter(e["intrinsics"] for e in per_query if e.get("intrinsics"))),
        "per_query": per_query,
    }
    if metric:
        report["recall"] = pose_recall(errors)
    else:
        report["recall"] = pose_recall(errors, thresholds=((0.05, 2.0), (0.1, 5.0)))
    return report


def draw_pose_queries(artifact, queries, results, report: dict, out_dir: Path) -> None:
    """A PNG per posed query answered by PnP (``out_dir/pose/NNN.png``, ``png`` in the report's
    per-query entry): the query, the candidate that shares the most PnP inliers, and the inliers
    reprojected. The PnP estimate is re-run offline on what the answer used (its candidates,
    its intrinsics; RANSAC is seeded, so it is the answer's PnP pose); for ``pnp+mcloc`` the
    picture is of the PnP pose MCLoc started from."""
    from index_builder.plots import plot_pnp_inliers
    from services.common.images import read_photo_file
    from services.contracts.stages import IntrinsicsSource, RefineMethod
    from services.pose.pnp import project
    from services.pose.sfm_map import SfmLocalizer, pnp_intrinsics

    localizer = SfmLocalizer(artifact)
    folder = Path(out_dir) / "pose"
    folder.mkdir(parents=True, exist_ok=True)
    image_root = Path(artifact.manifest.source.get("path", ""))
    entries = iter(report["per_query"])  # one per posed query, in the order of the records
    for row, (q, result) in enumerate(zip(queries.records, results)):
        if q.qvec is None or q.tvec is None:
            continue
        entry = next(entries)
        refine = result.report(Stage.REFINE)
        method = (refine.detail or {}).get("method") if refine else None
        if method not in (RefineMethod.PNP, RefineMethod.PNP_MCLOC) or result.pose is None:
            continue
        pnp = refine.detail["pnp"] if method == RefineMethod.PNP_MCLOC else refine.detail
        rgb = read_photo_file(queries.root / q.path).rgb
        # the answer's own intrinsics again; estimated ones are searched again, as the answer's were
        estimated = pnp["intrinsics_source"] == IntrinsicsSource.ESTIMATED
        intrinsics = None if estimated else pnp_intrinsics(pnp, rgb.shape[1], rgb.shape[0])
        estimate, _ = localizer.estimate(rgb, pnp["candidates"], intrinsics)
        if estimate.pose is None:
            continue
        shared = {}
        for candidate in pnp["candidates"]:
            xy, _, ids = localizer.features.of_image(candidate)
            first = dict(zip(ids.tolist(), xy))  # a point is observed once per image
            shared[candidate] = [(k, first[i]) for k, i in enumerate(estimate.point_ids.tolist()) if i in first]
        best = max(shared, key=lambda c: len(shared[c]))
        order = [k for k, _ in shared[best]]
        observed = estimate.points2d[order]
        reprojected = project(estimate.camera, estimate.pose, estimate.points3d[order])
        errors = np.linalg.norm(reprojected - observed, axis=1)
        database_path = image_root / artifact.images.path[best]
        database = read_image_file(database_path) if database_path.is_file() else None
        png = folder / f"{row:03d}.png"
        plot_pnp_inliers(
            png,
            rgb,
            database,
            observed,
            reprojected,
            np.array([xy for _, xy in shared[best]]).reshape(-1, 2),
            f"{Path(q.path).name[-40:]}\n{method}: {estimate.inliers} PnP inliers, "
            f"{len(order)} shared with the image beside, reprojected {np.mean(errors):.2f} px mean",
            f"database image {best}: {Path(artifact.images.path[best]).name[-40:]}",
        )
        entry["png"] = str(png)
        entry["png_inliers"] = {"image": int(best), "shared": len(order), "reprojection_px": float(np.mean(errors))}
