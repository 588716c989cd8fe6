"""A relative pose of two photos that owes nothing to COLMAP's mapper: OpenCV SIFT, ratio-test
matches, the five-point essential matrix in RANSAC and its decomposition (``recoverPose``),
with given intrinsics. The test oracle for the pose between two images of an SfM model
(``tests/test_sfm_pnp.py``, ``benchmarks/bench_sfm_pair.py``)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.common.geometry import Camera, rotation_angle_deg

RATIO = 0.8
RANSAC_THRESHOLD_PX = 1.0
RANSAC_CONFIDENCE = 0.9999


@dataclass
class TwoView:
    rotation: np.ndarray  # camera 2 from camera 1
    direction: np.ndarray  # unit translation of camera 2 from camera 1 (t, not the centre)
    inliers: int


def distortion(camera: Camera) -> np.ndarray:
    """OpenCV's (k1, k2, p1, p2) of a COLMAP camera (SIMPLE_RADIAL's k is OpenCV's k1)."""
    if camera.model in ("SIMPLE_RADIAL", "RADIAL"):
        return np.array((list(camera.params[3:]) + [0.0, 0.0, 0.0])[:4], dtype=np.float64)
    if camera.model == "OPENCV":
        return np.array(camera.params[4:8], dtype=np.float64)
    return np.zeros(4)


def normalized_matches(
    gray1: np.ndarray, gray2: np.ndarray, camera1: Camera, camera2: Camera
) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test SIFT matches as undistorted normalized image coordinates, (N, 2) each."""
    sift = cv2.SIFT_create()
    k1, d1 = sift.detectAndCompute(gray1, None)
    k2, d2 = sift.detectAndCompute(gray2, None)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < RATIO * n.distance]
    p1 = np.float64([k1[m.queryIdx].pt for m in good]).reshape(-1, 1, 2)
    p2 = np.float64([k2[m.trainIdx].pt for m in good]).reshape(-1, 1, 2)
    n1 = cv2.undistortPoints(p1, camera1.K, distortion(camera1)).reshape(-1, 2)
    n2 = cv2.undistortPoints(p2, camera2.K, distortion(camera2)).reshape(-1, 2)
    return n1, n2


def essential_pose(n1: np.ndarray, n2: np.ndarray, focal_px: float) -> TwoView:
    """The five-point RANSAC pose of normalized matches (inlier threshold 1 px at ``focal_px``)."""
    essential, mask = cv2.findEssentialMat(
        n1, n2, np.eye(3), cv2.RANSAC, RANSAC_CONFIDENCE, RANSAC_THRESHOLD_PX / focal_px
    )
    _, rotation, t, chirality = cv2.recoverPose(essential[:3], n1, n2, np.eye(3), mask=mask.copy())
    return TwoView(rotation, t.ravel() / np.linalg.norm(t), int((chirality.ravel() > 0).sum()))


def relative_pose(gray1: np.ndarray, gray2: np.ndarray, camera1: Camera, camera2: Camera) -> TwoView:
    n1, n2 = normalized_matches(gray1, gray2, camera1, camera2)
    return essential_pose(n1, n2, np.sqrt(camera1.fx * camera2.fx))


def pose_errors(rotation: np.ndarray, direction: np.ndarray, reference: TwoView) -> tuple[float, float]:
    """(rotation angle, translation direction angle) in degrees; the direction's sign counts,
    so a pose with the cameras swapped is 180 deg off, not 0."""
    cosine = float(np.clip(direction @ reference.direction, -1.0, 1.0))
    return float(rotation_angle_deg(rotation, reference.rotation)), float(np.degrees(np.arccos(cosine)))
