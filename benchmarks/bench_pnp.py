"""PnP localization on real photos and the demo town.

1. Sacre-Coeur leave-one-out (``--sacre-coeur``): the ten photos of ``../shared/data/landmarks``
   (nine database + the query) reconstructed by pycolmap; each photo localized, with unknown
   intrinsics, against the model re-mapped without it, its error against its pose in the model
   of all ten (aligned by the nine shared cameras), in units of the median camera-to-scene
   distance. Also the SfM build time per image and the per-query PnP time split. With
   ``--sfm-features sift xfeat`` once per feature type, side by side in one run.
2. maupertuis (``--maupertuis``): each of the four drone photos against points triangulated
   from the given poses of the other three, with the given intrinsics; errors against the
   given poses.
3. The demo town (``--town MAPS_DIR``, the maps folder ``vloc demo`` writes: its SfM model lifts
   the renders' SIFT by the town's depth): every demo query through PnP, PnP + MCLoc (the map's
   rule: MCLoc not run where PnP's calibrated radius is finer than it resolves), PnP + MCLoc
   always, and MCLoc alone (from the best candidate's pose), one run each, with the query's true
   intrinsics, errors against the query's true pose and wall time.

    .venv/bin/python benchmarks/bench_pnp.py --sacre-coeur --maupertuis --town demo/maps
    .venv/bin/python benchmarks/bench_pnp.py --sacre-coeur --sfm-features sift xfeat
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from index_builder.eval_pose import leave_one_out  # noqa: E402
from services.common.geometry import rotation_angle_deg  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.common.manifest import DEFAULT_SFM_FEATURES, SFM_FEATURES  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def sacre_coeur(workdir: Path, features: str = DEFAULT_SFM_FEATURES, rerank: str | None = None) -> dict:
    """``rerank``: the map's re-ranking preset, whose XFeat configuration XFeat features take."""
    from services.pose.sfm_features import build_feature_config, sfm_features
    from services.rerank.config import get_preset

    images = workdir / "sacre_coeur"
    images.mkdir(parents=True, exist_ok=True)
    for photo in sorted((SHARED / "landmarks").glob("*/*sacre_coeur*")):
        link = images / photo.name
        if not link.exists():
            link.symlink_to(photo)
    names = sorted(p.name for p in images.iterdir())
    t = time.perf_counter()
    kind = sfm_features(features, build_feature_config(features, get_preset(rerank) if rerank else None))
    results, scale, build_s, registered, points = leave_one_out(images, names, kind=kind)
    total = time.perf_counter() - t
    rows = []
    for r in results:
        rows.append(
            {
                "photo": r.name.split("@")[-2],
                "inliers": r.inliers,
                "correspondences": r.correspondences,
                "position_error_pct": round(100 * r.position_error, 2),
                "angle_deg": round(r.angle_deg, 3),
                "focal_error_pct": round(100 * r.focal_error, 2),
                "predicted_sigma_pct": round(100 * r.predicted_sigma, 3),
                "intrinsics": r.intrinsics,
                "seconds": {k: round(v, 3) for k, v in r.timings.items()},
                "reason": r.reason,
            }
        )
    within = sum(1 for r in results if r.position_error < 0.05 and r.angle_deg < 2.0)
    split = {k: statistics.median(r.timings[k] for r in results if k in r.timings) for k in results[0].timings}
    return {
        "features": kind.name,
        "feature_config": kind.config(),
        "photos": len(names),
        "registered": registered,
        "points3d": points,
        "scene_distance_model_units": scale,
        "within_5pct_and_2deg": within,
        "sfm_build_s": round(build_s["wall"], 1),
        "sfm_build_cpu_s": round(build_s["cpu"], 1),
        "sfm_build_s_per_image": round(build_s["wall"] / len(names), 2),
        "sfm_build_cpu_s_per_image": round(build_s["cpu"] / len(names), 2),
        "pnp_median_seconds": {k: round(v, 4) for k, v in split.items()},
        "total_s": round(total, 1),
        "folds": rows,
    }


def maupertuis() -> dict:
    from index_builder.sfm import KnownPoseTriangulation
    from services.pose.colmap import read_colmap_cameras, read_colmap_images
    from services.pose.pnp import ImageFeatures, localize

    folder = SHARED / "maupertuis"
    cameras = read_colmap_cameras(folder / "reconstruction" / "cameras.txt")
    images = read_colmap_images(folder / "reconstruction" / "images.txt")
    rows = sorted(images)
    t = time.perf_counter()
    triangulation = KnownPoseTriangulation(
        {i: cameras[images[i].camera_id] for i in rows},
        {i: images[i].pose for i in rows},
        {i: read_image_file(folder / "images" / images[i].name) for i in rows},
        progress=False,
    )
    build_s = time.perf_counter() - t
    baseline = max(np.linalg.norm(images[a].pose.center - images[b].pose.center) for a in rows for b in rows)
    out = []
    by_row = {j: cameras[images[j].camera_id] for j in rows}
    for i in rows:
        camera = cameras[images[i].camera_id]
        features = triangulation.features(without=i)
        # with the photo's intrinsics; without, as a map built before it recorded its cameras'
        # focal lengths (estimated alone); and as a map does now (the database camera tried too)
        arms = {"given": (camera, features), "estimated": (None, features)}
        arms["none (serving)"] = (None, features.with_cameras(by_row))
        for arm, (given, arm_features) in arms.items():
            query = ImageFeatures(
                triangulation.keypoints[i], triangulation.descriptors[i], (camera.width, camera.height)
            )
            result = localize(query, given, "request", [j for j in rows if j != i], arm_features)
            row = {
                "photo": images[i].name,
                "intrinsics": arm,
                "kept": result.intrinsics,
                "inliers": result.inliers,
                "correspondences": result.correspondences,
                "trusted": result.trusted,
                "reason": result.reason,
            }
            if result.pose is not None:
                row["position_error"] = round(float(np.linalg.norm(result.pose.center - images[i].pose.center)), 3)
                row["angle_deg"] = round(float(rotation_angle_deg(result.pose.R, images[i].pose.R)), 3)
            out.append(row)
    return {"baseline_model_units": round(float(baseline), 2), "triangulation_s": round(build_s, 1), "queries": out}


def town(maps_dir: Path) -> dict:
    """Each demo query: PnP alone, PnP then MCLoc (by the map's rule, and always), MCLoc alone
    from the best candidate."""
    from index_builder.demo import MAP_NAME, QUERY_POSES_FILE
    from services.common.datasets import read_vpr_folder
    from services.common.geometry import Pose
    from services.common.mapstore import MapArtifact
    from services.common.registry import MapRegistry
    from services.contracts.options import LocalizeOptions
    from services.embedded import in_process_stages
    from services.gateway.cascade import Cascade
    from services.pose.service import MapPose

    registry = MapRegistry(maps_dir)
    artifact = MapArtifact.open(maps_dir, MAP_NAME)
    queries = maps_dir.parent / "queries"
    truth = json.loads((maps_dir.parent / QUERY_POSES_FILE).read_text())
    cascade = Cascade(registry, in_process_stages(registry))
    pose_map = MapPose(artifact)
    resolves_m = pose_map.mcloc_resolves_m

    def pnp_then_mcloc(rgb, candidates, intrinsics, skip_when_finer: bool):
        # the map's rule (MCLoc not run where PnP's radius is finer than it resolves), or MCLoc always
        pose_map.mcloc_resolves_m = resolves_m if skip_when_finer else 0.0
        return pose_map.refine(rgb, candidates[0], None, intrinsics, 30.0, False, candidates)

    rows = []
    for record in read_vpr_folder(queries).records:
        rgb = read_image_file(queries / record.path)
        true_pose = Pose(tuple(truth[record.path]["qvec"]), tuple(truth[record.path]["tvec"]))
        until_rerank = cascade.localize(rgb, LocalizeOptions(map=MAP_NAME, until="rerank", budget_ms=30_000))
        candidates = [c.image_id for c in until_rerank.candidates]
        intrinsics = truth[record.path]["camera"]
        row = {"query": record.path}
        for label, run in (
            ("pnp", lambda: pose_map.sfm.localize(rgb, candidates, intrinsics)[0]),
            ("pnp+mcloc", lambda: pnp_then_mcloc(rgb, candidates, intrinsics, skip_when_finer=True)),
            ("pnp+mcloc always", lambda: pnp_then_mcloc(rgb, candidates, intrinsics, skip_when_finer=False)),
            ("mcloc", lambda: pose_map.scene.refine(rgb, candidates[0], None, intrinsics, 30.0, False)),
        ):
            t = time.perf_counter()
            out = run()
            seconds = time.perf_counter() - t
            entry = {"seconds": round(seconds, 3), "method": out.detail.get("method"), "status": out.status}
            pnp = out.detail.get("pnp", out.detail)  # PnP's own report, also under MCLoc's from its pose
            if "correspondences" in pnp:
                entry.update(inliers=pnp["inliers"], correspondences=pnp["correspondences"])
            if "mcloc" in out.detail:  # PnP's pose answered: MCLoc's scores, or why it did not run
                entry["mcloc"] = out.detail["mcloc"]
            if out.status != "ok":
                entry["reason"] = out.detail.get("message")
            if out.status in ("ok", "timeout") and math.isfinite(out.score):
                pose = Pose(out.qvec, out.tvec)
                entry["position_error_m"] = round(float(np.linalg.norm(pose.center - true_pose.center)), 3)
                entry["angle_deg"] = round(float(rotation_angle_deg(pose.R, true_pose.R)), 3)
            row[label] = entry
        rows.append(row)
    return {"queries": rows}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sacre-coeur", action="store_true")
    parser.add_argument(
        "--sfm-features",
        nargs="+",
        choices=SFM_FEATURES,
        default=[DEFAULT_SFM_FEATURES],
        help="--sacre-coeur: reconstruct and localize with these features, one after the other",
    )
    parser.add_argument(
        "--rerank", metavar="PRESET", help="--sacre-coeur: the map's re-ranking preset (XFeat takes its configuration)"
    )
    parser.add_argument("--maupertuis", action="store_true")
    parser.add_argument("--town", type=Path, metavar="MAPS_DIR", help="maps folder of a demo town built with --sfm")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/vloc-bench-pnp"))
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    figures = {}
    if args.sacre_coeur:
        runs = {name: sacre_coeur(args.workdir, name, args.rerank) for name in args.sfm_features}
        figures["sacre_coeur"] = runs if len(runs) > 1 else runs[args.sfm_features[0]]
    if args.maupertuis:
        figures["maupertuis"] = maupertuis()
    if args.town:
        figures["town"] = town(args.town)
    text = json.dumps(figures, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
