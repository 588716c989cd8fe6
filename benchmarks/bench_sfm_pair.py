"""The pair fixtures (``../shared/data/pairs``) as two-photo ``--sfm`` databases: whether they
reconstruct (and with which initialization), and for DSC_0410/0411 the relative pose between the
two cameras of the model against OpenCV's five-point estimate on its own SIFT matches with the
model's refined cameras (``tests/two_view_oracle.py``), with the oracle's own spread (bootstrap
resamples of its matches) beside it.

    .venv/bin/python benchmarks/bench_sfm_pair.py --out docs/bench/sfm_pair.json
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from index_builder.sfm import incremental_model  # noqa: E402
from services.common.errors import DatasetError  # noqa: E402
from tests.two_view_oracle import essential_pose, normalized_matches, pose_errors  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
PAIRS = {"DSC_0410/0411": ["DSC_0410.JPG", "DSC_0411.JPG"], "sacre_coeur1/2": ["sacre_coeur1.jpg", "sacre_coeur2.jpg"]}


def triangulation_angles(model) -> np.ndarray:
    xyz = model.features.xyz
    rays = [
        (xyz - model.poses[r].center) / np.linalg.norm(xyz - model.poses[r].center, axis=1, keepdims=True)
        for r in (0, 1)
    ]
    return np.degrees(np.arccos(np.clip(np.sum(rays[0] * rays[1], axis=1), -1, 1)))


def pair(names: list[str], bootstraps: int) -> dict:
    root = SHARED / "pairs"
    with tempfile.TemporaryDirectory() as work:
        t = time.perf_counter()
        try:
            model = incremental_model(root, names, Path(work), progress=False)
        except DatasetError as exc:
            return {"reconstructed": False, "reason": str(exc), "seconds": round(time.perf_counter() - t, 1)}
        seconds = time.perf_counter() - t
    first, second = model.poses[0], model.poses[1]
    rotation = second.R @ first.R.T
    direction = second.t - rotation @ first.t
    direction /= np.linalg.norm(direction)
    gray = [cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE) for name in names]
    n1, n2 = normalized_matches(gray[0], gray[1], model.cameras[0], model.cameras[1])
    focal = float(np.sqrt(model.cameras[0].fx * model.cameras[1].fx))
    direct = essential_pose(n1, n2, focal)
    rng = np.random.default_rng(0)
    spread = []
    for _ in range(bootstraps):
        sample = rng.integers(0, len(n1), len(n1))
        resampled = essential_pose(n1[sample], n2[sample], focal)
        spread.append(pose_errors(resampled.rotation, resampled.direction, direct))
    spread = np.array(spread)
    angles = triangulation_angles(model)
    rotation_error, direction_error = pose_errors(rotation, direction, direct)
    swapped = pose_errors(rotation.T, -rotation.T @ direction, direct)
    return {
        "reconstructed": True,
        "initialization": model.initialization,
        "seconds": round(seconds, 1),
        "points3d": int(len(model.features.point_ids)),
        "cameras": [list(model.cameras[r].params) for r in (0, 1)],
        "triangulation_angle_deg": {"min": float(angles.min()), "median": float(np.median(angles))},
        "map_rotation_deg": float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1)))),
        "map_direction": direction.tolist(),
        "direct": {"matches": len(n1), "inliers": direct.inliers, "direction": direct.direction.tolist()},
        "rotation_error_deg": rotation_error,
        "direction_error_deg": direction_error,
        "oracle_bootstrap": {
            "n": bootstraps,
            "rotation_deg_median_p95": np.percentile(spread[:, 0], [50, 95]).tolist(),
            "direction_deg_median_p95": np.percentile(spread[:, 1], [50, 95]).tolist(),
        },
        "swapped_cameras_errors_deg": list(swapped),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bootstraps", type=int, default=200)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    report = {name: pair(names, args.bootstraps) for name, names in PAIRS.items()}
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
