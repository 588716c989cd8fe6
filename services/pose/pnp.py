"""PnP localization against a structure-from-motion model (the recipe of hloc): the query's local
features (the map's: SIFT, or XFeat, :mod:`services.pose.sfm_features`) matched to the top
retrieved database images, each match lifted to the 3D point that
database keypoint observes, the 2D-3D correspondences pooled over those images, and the absolute
pose by LO-RANSAC (P3P, or a focal-length search when the intrinsics are unknown) with
non-linear refinement (pycolmap).

The pose's uncertainty comes from the refined solution itself: the covariance of the camera
centre and rotation from the Jacobian of the inliers' reprojections and their residual variance.
The map's held-out database images calibrate it into an accuracy (a split-conformal quantile of
error / predicted sigma), so the radius an answer states is not a constant.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from services.common.geometry import Camera, Pose, axis_angle_to_matrix
from services.contracts.stages import IntrinsicsSource

SIFT_MAX_SIDE = 1600  # the query is downscaled to this long side before SIFT (the build's limit too)
MATCH_RATIO = 0.8  # Lowe's ratio between the first and second nearest database descriptor
DEFAULT_TOP_K = 5  # database images whose matches are pooled
MIN_INLIERS = 15  # fewer RANSAC inliers: the pose is low_confidence and the previous stage stands
MIN_INLIER_RATIO = 0.1  # ... and so is a pose that explains under this share of the correspondences
RANSAC_MAX_ERROR_PX = 12.0  # pycolmap's (and hloc's) default at about 1000 px
ACCURACY_LEVEL = 0.9  # the share of held-out errors an accuracy covers
# what a map's PnP accuracy factor was calibrated on (``sfm.localization.accuracy.sigma``): the
# pose's covariance with an estimated focal length marginalized; a map without it was calibrated
# on the covariance at a fixed focal, smaller, and serving must compute the sigma its factor knows
SIGMA_WITH_FOCAL = "pose covariance with an estimated focal length marginalized"
# the block of ``sfm.localization.accuracy`` that calibrates poses at the database images' focal
# length (the rest of it: poses with the focal length estimated; ``with_intrinsics``: given)
DATABASE_CAMERA_CALIBRATION = "database_camera"
FOCAL_PRIOR = 1.2  # COLMAP's default focal length for unknown intrinsics: 1.2 x the long side
# an estimated focal length outside this many long sides is no camera's (a 5-150 degree field of
# view): the pose that came with it is a degenerate fit
PLAUSIBLE_FOCAL = (0.25, 10.0)
# a query without intrinsics is localized twice: with its focal length estimated, and at the
# focal length of the database images it matched (their cameras' focal over their long side, at
# the query's long side). The database camera's pose is kept when it explains the
# correspondences about as well as the estimated focal length does: at least this share of its
# inliers, with a mean reprojection error at most this factor of its. On the demo town (queries
# from the map's camera) 190 of 192 poses passed and their median error went 0.96 -> 0.62 cm;
# queries zoomed 10 % and 20 % (another camera) passed in 0 of 96 and 0 of 94 (their reprojection
# errors 1.12x the estimated's or more at the 1st percentile)
DATABASE_FOCAL_INLIERS = 0.98
DATABASE_FOCAL_REPROJECTION = 1.1


@dataclass
class ImageFeatures:
    """One image's keypoints (N, 2) in its own pixels (COLMAP's convention, pixel centres at
    +0.5), their descriptors and the image's (width, height)."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    size: tuple[int, int] | None


@dataclass
class SfmFeatures:
    """Per registered database image (``image_ids``: rows of the map's image table), the
    keypoints that observe a 3D point: pixel coordinates, descriptors of the map's SfM features
    (SIFT: (K, 128) uint8, COLMAP's layout; XFeat: (K, 64) float16) and the id of the point; the
    points themselves (``point_ids`` -> ``xyz``); the images' (width, height) where a matcher
    needs them (LighterGlue; absent from SIFT maps)."""

    image_ids: np.ndarray  # (M,) int64
    offsets: np.ndarray  # (M + 1,) int64: image m owns rows offsets[m]:offsets[m + 1]
    keypoints: np.ndarray  # (K, 2) float32
    descriptors: np.ndarray  # (K, D)
    observed_ids: np.ndarray  # (K,) int64 3D point id of each keypoint
    point_ids: np.ndarray  # (P,) int64, sorted
    xyz: np.ndarray  # (P, 3) float64
    image_sizes: np.ndarray | None = None  # (M, 2) int64 width, height
    # (M,) float64: each image's focal length over its long side (maps built before: absent),
    # the camera hypothesis of a query without intrinsics that matches these images
    focal_ratios: np.ndarray | None = None

    def __post_init__(self):
        self._row = {int(i): m for m, i in enumerate(self.image_ids)}

    def with_cameras(self, cameras: dict[int, Camera]) -> SfmFeatures:
        """These features with each image's :attr:`focal_ratios` from ``cameras`` (row ->
        camera, the model's; an image without one: NaN, no hypothesis)."""
        ratios = [
            camera.fx / max(camera.width, camera.height) if (camera := cameras.get(int(i))) else math.nan
            for i in self.image_ids
        ]
        return replace(self, focal_ratios=np.array(ratios, dtype=np.float64))

    def focal_ratio(self, image_ids) -> float | None:
        """The median focal length over long side of these images' cameras (None: unknown)."""
        if self.focal_ratios is None:
            return None
        ratios = [self.focal_ratios[self._row[int(i)]] for i in image_ids if int(i) in self._row]
        ratios = [r for r in ratios if math.isfinite(r)]
        return float(np.median(ratios)) if ratios else None

    def image_features(self, image_id: int) -> tuple[ImageFeatures, np.ndarray]:
        """The image's observing keypoints as a matcher takes them, and their 3D point ids."""
        keypoints, descriptors, observed = self.of_image(image_id)
        size = None if self.image_sizes is None else tuple(int(v) for v in self.image_sizes[self._row[int(image_id)]])
        return ImageFeatures(keypoints, descriptors, size), observed

    def has_image(self, image_id: int) -> bool:
        return int(image_id) in self._row

    def of_image(self, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = self._row[int(image_id)]
        rows = slice(self.offsets[m], self.offsets[m + 1])
        return self.keypoints[rows], self.descriptors[rows], self.observed_ids[rows]

    def points(self, ids: np.ndarray) -> np.ndarray:
        return self.xyz[np.searchsorted(self.point_ids, ids)]

    def save(self, path: Path) -> None:
        optional = {
            name: getattr(self, name) for name in ("image_sizes", "focal_ratios") if getattr(self, name) is not None
        }
        np.savez(
            path,
            image_ids=self.image_ids,
            offsets=self.offsets,
            keypoints=self.keypoints,
            descriptors=self.descriptors,
            observed_ids=self.observed_ids,
            point_ids=self.point_ids,
            xyz=self.xyz,
            **optional,
        )

    @classmethod
    def load(cls, path: Path) -> SfmFeatures:
        with np.load(path) as data:
            return cls(**{name: data[name] for name in data.files})


def sift_extractor() -> pycolmap.FeatureExtractor:
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = 1  # one request, one core: the server runs requests in parallel
    options.max_image_size = SIFT_MAX_SIDE
    return pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)


def sift_input(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The grayscale image COLMAP's SIFT runs on (long side at most :data:`SIFT_MAX_SIDE`) and
    the (x, y) factors that take its pixels back to ``rgb``'s: one per axis, since each side is
    rounded on its own (one factor put the bottom row of a 4000x3001 photo a pixel off)."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    scale = np.ones(2)
    if max(gray.shape) > SIFT_MAX_SIDE:
        factor = max(gray.shape) / SIFT_MAX_SIDE
        size = (round(gray.shape[1] / factor), round(gray.shape[0] / factor))
        scale = np.array([gray.shape[1] / size[0], gray.shape[0] / size[1]])
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(gray), scale


def sift_of_gray(gray: np.ndarray, extractor: pycolmap.FeatureExtractor) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (N, 2) in ``gray``'s pixels and descriptors (N, 128) uint8."""
    keypoints, descriptors = extractor.extract_from_uint8_array(gray)
    return pycolmap.keypoints_to_matrix(keypoints)[:, :2].astype(np.float64), np.asarray(descriptors.data, np.uint8)


def extract_sift(rgb: np.ndarray, extractor: pycolmap.FeatureExtractor | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SIFT of an RGB image as COLMAP computes it for the map: keypoints (N, 2) in the image's
    own pixels (COLMAP's convention, pixel centres at +0.5) and descriptors (N, 128) uint8.
    In this thread, which it holds the GIL for throughout (a server extracts in
    :mod:`services.pose.sift_workers`)."""
    gray, scale = sift_input(rgb)
    xy, descriptors = sift_of_gray(gray, extractor or sift_extractor())
    return xy * scale, descriptors


def match_descriptors(query: np.ndarray, database: np.ndarray, ratio: float = MATCH_RATIO) -> np.ndarray:
    """Mutual nearest neighbours that pass the ratio test: (M, 2) rows of (query, database)."""
    if len(query) == 0 or len(database) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    q = query.astype(np.float32)
    d = database.astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True) + 1e-9
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-9
    similarity = q @ d.T
    top2 = np.argpartition(-similarity, 1, axis=1)[:, :2]
    first = np.take_along_axis(similarity, top2, axis=1)
    order = np.argsort(-first, axis=1)
    best = np.take_along_axis(top2, order[:, :1], axis=1)[:, 0]
    s1, s2 = np.take_along_axis(first, order, axis=1).T
    # distances of unit vectors: ||a - b||^2 = 2 - 2 a.b
    d1, d2 = np.sqrt(np.maximum(2 - 2 * s1, 0)), np.sqrt(np.maximum(2 - 2 * s2, 0))
    passes = d1 < ratio * d2
    mutual = np.argmax(similarity, axis=0)[best] == np.arange(len(q))
    keep = np.flatnonzero(passes & mutual)
    return np.stack([keep, best[keep]], axis=1)


def match_sift(query: ImageFeatures, database: ImageFeatures) -> np.ndarray:
    """SIFT's matcher: :func:`match_descriptors` (the descriptors alone decide)."""
    return match_descriptors(query.descriptors, database.descriptors)


Matcher = Callable[[ImageFeatures, ImageFeatures], np.ndarray]  # (M, 2) rows of (query, database)


def to_pycolmap(camera: Camera) -> pycolmap.Camera:
    return pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height, params=list(camera.params))


def from_pycolmap(camera: pycolmap.Camera) -> Camera:
    return Camera(camera.model.name, int(camera.width), int(camera.height), [float(v) for v in camera.params])


@dataclass
class PnPResult:
    pose: Pose | None  # world-to-camera in the model frame; None when no pose was found
    camera: Camera  # the intrinsics used (refined when they were estimated)
    intrinsics: str  # where they came from
    correspondences: int
    inliers: int
    reprojection_error_px: float = math.nan
    position_sigma: float = math.nan  # RMS 3D std of the camera centre, model units
    orientation_sigma_deg: float = math.nan
    reason: str = ""  # why the pose is not to be trusted ("" when it is)
    seconds: dict[str, float] = field(
        default_factory=dict
    )  # the extraction (by feature name), matching, lifting, ransac
    per_image: dict[int, int] = field(default_factory=dict)  # database image -> 2D-3D matches
    points2d: np.ndarray | None = None  # inlier correspondences, for the picture
    points3d: np.ndarray | None = None
    point_ids: np.ndarray | None = None  # the inliers' 3D point ids (which database keypoints observe them)
    # a query without intrinsics: the pose of the camera hypothesis not kept (estimated, or the
    # database's focal length), which the build calibrates too
    other: PnPResult | None = None

    @property
    def other_intrinsics(self) -> dict | None:
        """The hypothesis not kept, as an answer reports it: its source, focal length and fit."""
        if self.other is None:
            return None
        other = self.other
        return {
            "source": other.intrinsics,
            "focal_px": round(other.camera.fx, 2),
            "inliers": other.inliers,
            "reprojection_error_px": round(other.reprojection_error_px, 3) if other.pose is not None else None,
            "reason": other.reason or None,
        }

    @property
    def trusted(self) -> bool:
        return self.pose is not None and not self.reason


def lift_matches(
    query: ImageFeatures, candidate_ids, features: SfmFeatures, match: Matcher = match_sift
) -> tuple[np.ndarray, np.ndarray, dict[int, int]]:
    """2D-3D correspondences pooled over the candidates: (N, 2) query pixels, (N,) point ids,
    each (query keypoint, 3D point) once; and how many each database image gave."""
    pairs, per_image = set(), {}
    for image_id in candidate_ids:
        if not features.has_image(image_id):
            continue
        database, observed = features.image_features(image_id)
        matches = match(query, database)
        per_image[int(image_id)] = len(matches)
        pairs.update(zip(matches[:, 0].tolist(), observed[matches[:, 1]].tolist()))
    if not pairs:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64), per_image
    rows = np.array(sorted(pairs), dtype=np.int64)
    return query.keypoints[rows[:, 0]], rows[:, 1], per_image


def localize(
    query: ImageFeatures,
    camera: Camera | None,
    intrinsics_source: str,
    candidate_ids,
    features: SfmFeatures,
    min_inliers: int = MIN_INLIERS,
    seed: int = 0,
    match: Matcher = match_sift,
    focal_in_sigma: bool = True,
) -> PnPResult:
    """The query's pose from its features (``match``: the matcher of the map's SfM features;
    ``query.size`` is needed). ``camera`` None: unknown intrinsics, a SIMPLE_PINHOLE whose focal
    length RANSAC searches and the refinement adjusts, and, where ``features`` know their
    cameras, the pose at the matched database images' focal length instead when it explains the
    correspondences as well (:func:`explains_as_well`). ``focal_in_sigma``: an estimated focal
    length is in the pose's covariance (:func:`pose_uncertainty`); False for a map whose accuracy
    factor was calibrated on sigmas without it (built before :data:`SIGMA_WITH_FOCAL`)."""
    seconds = {}
    t = time.perf_counter()
    points2d, ids, per_image = lift_matches(query, candidate_ids, features, match)
    seconds["matching"] = time.perf_counter() - t
    t = time.perf_counter()
    points3d = features.points(ids) if len(ids) else np.zeros((0, 3))
    seconds["lifting"] = time.perf_counter() - t
    width, height = query.size
    if camera is not None:
        return _solve(points2d, points3d, ids, camera, intrinsics_source, min_inliers, seed, seconds, per_image)
    # unknown intrinsics: the focal length searched by RANSAC and refined with the pose; the
    # pose's covariance marginalizes it at the database's focal length too, an assumption
    prior = Camera("SIMPLE_PINHOLE", width, height, [FOCAL_PRIOR * max(width, height), width / 2, height / 2])
    source = IntrinsicsSource.ESTIMATED.value
    estimated = _solve(
        points2d, points3d, ids, prior, source, min_inliers, seed, seconds, per_image, True, focal_in_sigma
    )
    ratio = features.focal_ratio(per_image)
    if ratio is None or len(ids) < 4:
        return estimated
    database = Camera("SIMPLE_PINHOLE", width, height, [ratio * max(width, height), width / 2, height / 2])
    source = IntrinsicsSource.DATABASE_CAMERA.value
    at_database = _solve(
        points2d, points3d, ids, database, source, min_inliers, seed, {}, per_image, False, focal_in_sigma
    )
    seconds["ransac"] += at_database.seconds["ransac"]
    kept, other = (at_database, estimated) if explains_as_well(at_database, estimated) else (estimated, at_database)
    kept.seconds, kept.other = seconds, other
    return kept


def explains_as_well(at_database: PnPResult, estimated: PnPResult) -> bool:
    """Whether the pose at the database images' focal length is to be kept over the estimated
    one: it is trusted, and the estimated one is not or fits hardly better (at least
    :data:`DATABASE_FOCAL_INLIERS` of its inliers, its mean reprojection error within
    :data:`DATABASE_FOCAL_REPROJECTION` of it). One focal length fewer to fit: where the
    geometry cannot tell the focal length (a street seen down its length), an estimated one
    wanders with the noise and takes the pose along the view with it (a demo-town query 1.69 m
    off, its 82 inliers at 0.4 px; the database's camera: 81 inliers, 1.5 cm off)."""
    if not at_database.trusted:
        return False
    if not estimated.trusted:
        return True
    return (
        at_database.inliers >= DATABASE_FOCAL_INLIERS * estimated.inliers
        and at_database.reprojection_error_px <= DATABASE_FOCAL_REPROJECTION * estimated.reprojection_error_px
    )


def _solve(
    points2d: np.ndarray,
    points3d: np.ndarray,
    ids: np.ndarray,
    camera: Camera,
    intrinsics_source: str,
    min_inliers: int,
    seed: int,
    seconds: dict[str, float],
    per_image: dict[int, int],
    estimate_focal: bool = False,
    focal_in_sigma: bool = False,
) -> PnPResult:
    """LO-RANSAC and refinement of the pose from the 2D-3D correspondences at ``camera``
    (``estimate_focal``: its focal length the initial guess of a search), and the checks that
    decide whether it is trusted; ``focal_in_sigma``: the focal length is marginalized in the
    pose's covariance (estimated now or assumed)."""
    width, height = camera.width, camera.height
    result = PnPResult(None, camera, intrinsics_source, len(ids), 0, seconds=seconds, per_image=per_image)
    if len(ids) < 4:
        result.reason = f"{len(ids)} 2D-3D correspondences from {len(per_image)} database image(s): too few for a pose"
        return result
    t = time.perf_counter()
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = estimate_focal
    estimation.ransac.max_error = RANSAC_MAX_ERROR_PX * max(width, height) / 1000.0
    estimation.ransac.random_seed = seed
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = estimate_focal
    colmap_camera = to_pycolmap(camera)
    answer = pycolmap.estimate_and_refine_absolute_pose(points2d, points3d, colmap_camera, estimation, refinement)
    seconds["ransac"] = time.perf_counter() - t
    if answer is None:
        result.reason = f"RANSAC found no pose among {len(ids)} correspondences"
        return result
    mask = np.asarray(answer["inlier_mask"], dtype=bool)
    rigid = answer["cam_from_world"]
    pose = Pose.from_rt(rigid.rotation.matrix(), rigid.translation)
    refined = from_pycolmap(colmap_camera) if estimate_focal else camera
    result.pose, result.camera, result.inliers = pose, refined, int(mask.sum())
    result.points2d, result.points3d, result.point_ids = points2d[mask], points3d[mask], ids[mask]
    errors = np.linalg.norm(project(refined, pose, points3d[mask]) - points2d[mask], axis=1)
    result.reprojection_error_px = float(errors.mean())
    result.position_sigma, result.orientation_sigma_deg = pose_uncertainty(
        pose, refined, points2d[mask], points3d[mask], focal_estimated=focal_in_sigma
    )
    focal_ratio = refined.fx / max(width, height)
    if result.inliers < min_inliers:
        result.reason = f"{result.inliers} RANSAC inliers of {len(ids)} correspondences (a pose needs {min_inliers})"
    elif result.inliers < MIN_INLIER_RATIO * len(ids):
        result.reason = (
            f"{result.inliers} inliers are {result.inliers / len(ids):.0%} of {len(ids)} correspondences "
            f"(under {MIN_INLIER_RATIO:.0%}: most matches disagree with the pose)"
        )
    elif estimate_focal and not PLAUSIBLE_FOCAL[0] <= focal_ratio <= PLAUSIBLE_FOCAL[1]:
        result.reason = f"the estimated focal length is {focal_ratio:.3g} x the image's long side: a degenerate fit"
    return result


def project(camera: Camera, pose: Pose, points3d: np.ndarray) -> np.ndarray:
    """Pixels of world points seen by ``camera`` at ``pose`` (its distortion applied)."""
    return to_pycolmap(camera).img_from_cam(pose.transform(points3d), check_cheirality=False)


def pose_uncertainty(
    pose: Pose, camera: Camera, points2d: np.ndarray, points3d: np.ndarray, focal_estimated: bool = False
) -> tuple[float, float]:
    """First-order covariance of the camera centre and rotation: sigma^2 (J^T J)^-1 with J the
    Jacobian of the inliers' reprojections in (rotation about the centre, centre) and sigma^2
    their residual variance. Returns the centre's RMS 3D std (model units) and the rotation's
    std (degrees); infinite when the geometry leaves the pose unconstrained.

    ``focal_estimated``: the focal length was fit with the pose, so it is a seventh parameter and
    the pose's covariance is its marginal. A street seen down its length fits nearly as well from
    a step back with a longer focal length (a dolly zoom): with the focal held fixed, a demo-town
    query 1.69 m off stated 4.4 cm (its sigma 1.9 cm)."""
    n = len(points2d)
    unknowns = 7 if focal_estimated else 6
    if 2 * n <= unknowns:
        return math.inf, math.inf
    center, rotation = pose.center, pose.R

    def reproject(params: np.ndarray, colmap_camera=to_pycolmap(camera)) -> np.ndarray:
        angle = np.linalg.norm(params[:3])
        delta = axis_angle_to_matrix(params[:3] / angle, angle) if angle > 0 else np.eye(3)
        cam = (points3d - (center + params[3:])) @ (rotation @ delta).T
        return colmap_camera.img_from_cam(cam, check_cheirality=False).reshape(-1)

    base = reproject(np.zeros(6))
    step = np.array([1e-6] * 3 + [1e-6 * max(np.linalg.norm(points3d - center, axis=1).mean(), 1e-9)] * 3)
    columns = [(reproject(np.eye(6)[k] * step[k]) - base) / step[k] for k in range(6)]
    if focal_estimated:  # the seventh: the focal length's relative change
        zoom = 1e-6
        longer = Camera(camera.model, camera.width, camera.height, (camera.fx * (1 + zoom), *camera.params[1:]))
        columns.append((reproject(np.zeros(6), to_pycolmap(longer)) - base) / zoom)
    jacobian = np.stack(columns, axis=1)
    residual = base - points2d.reshape(-1)
    variance = float(residual @ residual) / max(2 * n - unknowns, 1)
    try:
        covariance = variance * np.linalg.inv(jacobian.T @ jacobian)
    except np.linalg.LinAlgError:
        return math.inf, math.inf
    position = math.sqrt(max(np.trace(covariance[3:6, 3:6]), 0.0))
    orientation = math.degrees(math.sqrt(max(np.trace(covariance[:3, :3]), 0.0)))
    return position, orientation
