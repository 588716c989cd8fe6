"""Build step for the refine stage's PnP localizer: a structure-from-motion model of the
database images (``vloc build --sfm``) or an existing COLMAP model (``--colmap-model``), its
geo-registration from the images' GPS, and an accuracy calibration on held-out database images.

``--sfm`` runs COLMAP through pycolmap: SIFT, matching (every pair of a small map; the top
retrieved images by global descriptor above :data:`EXHAUSTIVE_MAX_IMAGES`) with geometric
verification, incremental mapping and bundle adjustment; the largest model is kept and the
rest reported. ``--sfm-features xfeat`` reconstructs from the re-ranking's XFeat instead, as
hloc imports its own features: keypoints and the matcher's raw matches of the same pairs
written into COLMAP's database (:func:`import_features`), then COLMAP's two-view geometric
verification and the same mapping. ``--colmap-model`` keeps the model's poses and cameras and triangulates the
map's own SIFT matches from them (what hloc does with its features on a reference model), so
every 3D point is observed by keypoints whose descriptors the localizer can match.
"""

from __future__ import annotations

import logging
import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from services.common.calibration import conformal_quantile, min_conformal_samples
from services.common.errors import DatasetError, InvalidOption
from services.common.geometry import Camera, Pose, rotation_angle_deg
from services.common.georegistration import (
    GeoRegistration,
    Similarity,
    SimilarityFit,
    fit_similarity_ransac,
    umeyama,
)
from services.common.images import read_image_file
from services.common.manifest import DEFAULT_RADIUS_M, DEFAULT_SFM_FEATURES, SFM_FEATURES, SfmSection
from services.common.mapstore import ImageTable
from services.contracts.stages import IntrinsicsSource
from services.pose.pnp import (
    ACCURACY_LEVEL,
    DATABASE_CAMERA_CALIBRATION,
    DEFAULT_TOP_K,
    MIN_INLIERS,
    SIFT_MAX_SIDE,
    SIGMA_WITH_FOCAL,
    ImageFeatures,
    PnPResult,
    SfmFeatures,
    extract_sift,
    from_pycolmap,
    match_descriptors,
    sift_extractor,
)
from services.pose.sfm_features import SfmFeatureKind, SiftSfmFeatures, localize_photo
from services.pose.sfm_map import sigma_support, uncalibrated_reason

log = logging.getLogger("vloc.sfm")

# every pair is matched up to this many images (45 pairs at 10 images took 9.7 s on the 2-core
# VM, docs/sfm.md); above it, each image is matched to its top retrieved images
EXHAUSTIVE_MAX_IMAGES = 30
RETRIEVAL_PAIRS = 20
GEO_THRESHOLD_M = 10.0  # a camera centre within this of its GPS position agrees with it
POSED_DATABASE = "database poses"  # the source of a model triangulated from the CSV's poses
SCENE_DEPTH = "database poses + scene depth"  # ... of one lifted by the scene mesh's rendered depth
# a keypoint is lifted only where the depth around it is smooth: 4x4 depths around it that spread
# over more than this share of the nearest straddle an occlusion edge (which 3D point is it?)
DEPTH_EDGE_SPREAD = 0.05
DEPTH_RENDER_BATCH = 64  # database views rendered per call (one 320x240 batch is ~30 MB)
CALIBRATION_IMAGES = 10  # held-out database images the accuracy is calibrated on (one re-mapping each)
# ... of a model lifted by depth, whose folds cost a PnP each, not a re-mapping: a finer quantile
DEPTH_CALIBRATION_IMAGES = 20
TRIANGULATION_MAX_ERROR_PX = 4.0
# COLMAP's defaults refuse to start a model from a pair whose median triangulation angle is
# under 16 deg (relaxed by COLMAP itself down to 4), whose motion is mostly along the optical
# axis, or whose tracks are all two-view ones (every track of a two-photo set): the DSC_0410/0411
# pair (median angle 0.8 deg, |t_z| 0.99) fails all three. When the defaults register nothing,
# the mapping is run once more with these gates opened; the points are still filtered at
# COLMAP's 1.5 deg (mapper.filter_min_tri_angle), so every kept point is triangulated at least
# that wide, and the manifest says which initialization built the model (docs/sfm.md).
RELAXED_INIT_MIN_TRI_ANGLE_DEG = 0.5
DEFAULT_INITIALIZATION = "colmap defaults"
RELAXED_INITIALIZATION = (
    f"relaxed: initial pair from a median triangulation angle of {RELAXED_INIT_MIN_TRI_ANGLE_DEG} deg, "
    "any forward motion, two-view tracks kept"
)
MIN_TRIANGULATION_ANGLE_DEG = 1.5


@dataclass
class SfmModel:
    """A model of (some of) the database images: cameras and poses by image-table row, and the
    localizer's features."""

    cameras: dict[int, Camera]
    poses: dict[int, Pose]
    features: SfmFeatures
    reconstruction: pycolmap.Reconstruction
    models: int
    source: str
    initialization: str  # which mapping options built it (DEFAULT_INITIALIZATION or RELAXED_INITIALIZATION)
    # the model rebuilt without one image, in its own frame: (features, poses)
    without: Callable[[int], tuple[SfmFeatures, dict[int, Pose]]]

    def __post_init__(self):
        # the features as a query without intrinsics matches them: each image's camera known
        # (``SfmFeatures.focal_ratios``, the database camera's hypothesis), as the map saves them
        self.features = self.features.with_cameras(self.cameras)

    def fold(self, row: int) -> tuple[SfmFeatures, dict[int, Pose]]:
        """:attr:`without` ``row``, its features knowing their cameras as the full model's do."""
        features, poses = self.without(row)
        return features.with_cameras(self.cameras), poses


def mapping_options(relaxed: bool, image_names: list[str] | None = None) -> pycolmap.IncrementalPipelineOptions:
    """COLMAP's incremental mapping options (one thread, seeded), with the initialization gates
    of :data:`RELAXED_INITIALIZATION` opened when ``relaxed``. The model-size floor stays
    COLMAP's: it discards a second model under min(10, 0.8 x the images), so a small database
    keeps its small models, and the first model is always kept."""
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads, options.random_seed = 1, 0
    if image_names is not None:
        options.image_names = image_names
    if relaxed:
        options.mapper.init_min_tri_angle = RELAXED_INIT_MIN_TRI_ANGLE_DEG
        options.mapper.init_max_forward_motion = 1.0
        options.triangulation.ignore_two_view_tracks = False
    return options


def incremental_mapping(
    database: Path, root: Path, output: Path, image_names: list[str] | None = None, relaxed: bool | None = None
) -> tuple[dict[int, pycolmap.Reconstruction], bool]:
    """The models COLMAP maps from ``database`` and whether the relaxed initialization made
    them: the defaults first, the relaxed gates only when the defaults register nothing
    (``relaxed`` given: those options only, as the model being re-mapped was built)."""
    for attempt in (False, True) if relaxed is None else (relaxed,):
        folder = output / ("relaxed" if attempt else "default")
        folder.mkdir(parents=True)
        models = pycolmap.incremental_mapping(database, root, folder, mapping_options(attempt, image_names))
        if models:
            return models, attempt
    return {}, attempt


def reconstruct(
    root: Path,
    names: list[str],
    workdir: Path,
    descriptors: np.ndarray | None = None,
    progress: bool = True,
    kind: SfmFeatureKind | None = None,
) -> tuple[pycolmap.Reconstruction, int, Path, bool, Callable[[str], np.ndarray]]:
    """Incremental SfM of ``names`` (paths under ``root``) from ``kind``'s features (None:
    SIFT): the largest model, how many models there were, the COLMAP database (keypoints and
    verified matches of every image), whether the relaxed initialization built it, and the
    descriptors of an image by name."""
    database = workdir / "database.db"
    if kind is not None and kind.name != "sift":
        pairs = image_pairs(names, descriptors)
        with tqdm(total=3, desc="sfm", unit="step", disable=not progress, dynamic_ncols=True) as bar:
            features = import_features(database, root, names, pairs, workdir / "pairs.txt", kind, bar)
            bar.set_postfix_str("incremental mapping + bundle adjustment")
            models, relaxed = incremental_mapping(database, root, workdir / "sparse")
            bar.update()
        return _largest(models, names, relaxed) + (database, relaxed, lambda name: features[name].descriptors)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = SIFT_MAX_SIDE
    extraction.num_threads = 1
    with tqdm(total=3, desc="sfm", unit="step", disable=not progress, dynamic_ncols=True) as bar:
        bar.set_postfix_str(f"SIFT on {len(names)} images")
        pycolmap.extract_features(
            database,
            root,
            image_names=names,
            camera_mode=pycolmap.CameraMode.PER_IMAGE,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        bar.update()
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = 1
        if len(names) <= EXHAUSTIVE_MAX_IMAGES or descriptors is None:
            bar.set_postfix_str(f"matching all {len(names) * (len(names) - 1) // 2} pairs")
            pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
        else:
            pairs = image_pairs(names, descriptors)
            listing = workdir / "pairs.txt"
            write_pairs(listing, names, pairs)
            bar.set_postfix_str(f"matching {len(pairs)} retrieved pairs")
            pycolmap.match_image_pairs(
                database,
                matching_options=matching,
                pairing_options=pycolmap.ImportedPairingOptions(match_list_path=listing),
                device=pycolmap.Device.cpu,
            )
        bar.update()
        bar.set_postfix_str("incremental mapping + bundle adjustment")
        models, relaxed = incremental_mapping(database, root, workdir / "sparse")
        bar.update()
    return _largest(models, names, relaxed) + (database, relaxed, colmap_descriptors(database))


def _largest(models: dict, names: list[str], relaxed: bool) -> tuple[pycolmap.Reconstruction, int]:
    """The model that registered most images and how many models there were; a mapping that
    registered nothing stops the build."""
    if not models:
        raise DatasetError(
            f"structure from motion registered no images of {len(names)} (too little overlap?), "
            "also with the initialization relaxed"
        )
    if relaxed:
        log.warning(
            "SfM: COLMAP's default initialization registered nothing; the model is from the %s", RELAXED_INITIALIZATION
        )
    return max(models.values(), key=lambda r: r.num_reg_images()), len(models)


def colmap_descriptors(database: Path) -> Callable[[str], np.ndarray]:
    """The SIFT descriptors COLMAP stored for an image, by name."""

    def read(name: str) -> np.ndarray:
        db = pycolmap.Database.open(database)
        try:
            return np.asarray(db.read_descriptors(db.read_image_with_name(name).image_id).data)
        finally:
            db.close()

    return read


def image_pairs(names: list[str], descriptors: np.ndarray | None) -> list[tuple[int, int]]:
    """The pairs a reconstruction matches: every pair up to :data:`EXHAUSTIVE_MAX_IMAGES` images
    (or without global descriptors), else each image with its top retrieved ones."""
    if len(names) <= EXHAUSTIVE_MAX_IMAGES or descriptors is None:
        return [(a, b) for a in range(len(names)) for b in range(a + 1, len(names))]
    return retrieval_pairs(descriptors, RETRIEVAL_PAIRS)


def write_pairs(path: Path, names: list[str], pairs: list[tuple[int, int]]) -> None:
    path.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in pairs))


def import_features(
    database: Path,
    root: Path,
    names: list[str],
    pairs: list[tuple[int, int]],
    listing: Path,
    kind: SfmFeatureKind,
    bar,
) -> dict[str, ImageFeatures]:
    """hloc's import into COLMAP: the images with COLMAP's per-image camera priors, each one's
    ``kind`` keypoints (original pixels), the matcher's raw matches of ``pairs`` (written to
    ``listing`` too), then COLMAP's two-view geometric verification of them (seeded). Returns
    every image's features by name (their descriptors are not COLMAP's to keep)."""
    pycolmap.Database.open(database).close()  # import_images writes into an existing database
    pycolmap.import_images(database, root, camera_mode=pycolmap.CameraMode.PER_IMAGE, image_names=names)
    features: dict[str, ImageFeatures] = {}
    db = pycolmap.Database.open(database)
    try:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        for done, name in enumerate(names):
            bar.set_postfix_str(f"{kind.name} on {len(names)} images ({done})")
            rgb = read_image_file(root / name)
            camera = db.read_camera(db.read_image(ids[name]).camera_id)
            if (camera.width, camera.height) != (rgb.shape[1], rgb.shape[0]):
                # COLMAP reads the stored pixels; an EXIF-rotated photo would put the keypoints in another frame
                raise DatasetError(
                    f"{name}: COLMAP reads it as {camera.width}x{camera.height}, the decoder as "
                    f"{rgb.shape[1]}x{rgb.shape[0]} (EXIF orientation?): store it upright for --sfm-features {kind.name}"
                )
            features[name] = kind.extract(rgb)
            db.write_keypoints(ids[name], features[name].keypoints.astype(np.float32))
        bar.update()
        for done, (a, b) in enumerate(pairs):
            if done % 10 == 0:
                bar.set_postfix_str(f"matching {len(pairs)} pairs ({done})")
            matches = kind.match(features[names[a]], features[names[b]])
            db.write_matches(ids[names[a]], ids[names[b]], matches.astype(np.uint32))
    finally:
        db.close()
    write_pairs(listing, names, pairs)
    bar.set_postfix_str(f"verifying {len(pairs)} pairs")
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    pycolmap.verify_matches(database, listing, verification)
    bar.update()
    return features


def retrieval_pairs(descriptors: np.ndarray, k: int) -> list[tuple[int, int]]:
    """Each image with its ``k`` most similar others by global descriptor, each pair once."""
    similarity = descriptors @ descriptors.T
    np.fill_diagonal(similarity, -np.inf)
    top = np.argsort(-similarity, axis=1)[:, :k]
    return sorted({(min(a, b), max(a, b)) for a, row in enumerate(top) for b in row.tolist()})


def incremental_model(
    root: Path,
    names: list[str],
    workdir: Path,
    descriptors: np.ndarray | None = None,
    progress: bool = True,
    kind: SfmFeatureKind | None = None,
) -> SfmModel:
    """:func:`reconstruct`, read into an :class:`SfmModel` (rows: positions in ``names``) whose
    ``without`` re-maps the same features and matches without one image (in ``workdir``, which
    must outlive the model's use)."""
    kind = kind or SiftSfmFeatures
    reconstruction, count, database, relaxed, descriptors_of = reconstruct(
        root, names, workdir, descriptors, progress, kind
    )
    row_of_name = {name: i for i, name in enumerate(names)}
    cameras, poses, features = read_model(reconstruction, descriptors_of, row_of_name, kind)

    def without(row: int) -> tuple[SfmFeatures, dict[int, Pose]]:
        others = [name for i, name in enumerate(names) if i != row]
        models, _ = incremental_mapping(database, root, workdir / f"without-{row}", others, relaxed)
        if not models:
            return _pack([], np.zeros(0, dtype=np.int64), np.zeros((0, 3)), kind), {}
        _, fold_poses, fold_features = read_model(
            max(models.values(), key=lambda r: r.num_reg_images()), descriptors_of, row_of_name, kind
        )
        return fold_features, fold_poses

    initialization = RELAXED_INITIALIZATION if relaxed else DEFAULT_INITIALIZATION
    return SfmModel(
        cameras, poses, features, reconstruction, count, "pycolmap incremental SfM", initialization, without
    )


def read_model(
    reconstruction: pycolmap.Reconstruction,
    descriptors_of: Callable[[str], np.ndarray],
    row_of_name: dict[str, int],
    kind: SfmFeatureKind = SiftSfmFeatures,
) -> tuple[dict[int, Camera], dict[int, Pose], SfmFeatures]:
    """Cameras, poses and, per registered image, the triangulated keypoints with their
    descriptors (``descriptors_of`` an image's name: all its keypoints' ``kind`` descriptors)."""
    cameras, poses, per_image = {}, {}, []
    for image in sorted(reconstruction.images.values(), key=lambda im: row_of_name[im.name]):
        if not image.has_pose:
            continue
        row = row_of_name[image.name]
        rigid = image.cam_from_world()
        poses[row] = Pose.from_rt(rigid.rotation.matrix(), rigid.translation)
        cameras[row] = from_pycolmap(reconstruction.cameras[image.camera_id])
        observed = [(k, p.point3D_id) for k, p in enumerate(image.points2D) if p.has_point3D()]
        indices = np.array([k for k, _ in observed], dtype=np.int64)
        descriptors = descriptors_of(image.name)
        xy = np.array([image.points2D[k].xy for k in indices.tolist()], dtype=np.float32).reshape(-1, 2)
        per_image.append((row, xy, descriptors[indices], np.array([p for _, p in observed], dtype=np.int64)))
    point_ids = np.array(sorted(reconstruction.points3D), dtype=np.int64)
    xyz = np.array([reconstruction.points3D[int(i)].xyz for i in point_ids], dtype=np.float64).reshape(-1, 3)
    # SIFT maps keep their layout; a learned matcher (LighterGlue) reads keypoints against the image size
    sizes = None if kind.name == "sift" else {row: (cameras[row].width, cameras[row].height) for row in cameras}
    return cameras, poses, _pack(per_image, point_ids, xyz, kind, sizes)


def _pack(
    per_image,
    point_ids: np.ndarray,
    xyz: np.ndarray,
    kind: SfmFeatureKind = SiftSfmFeatures,
    sizes: dict[int, tuple[int, int]] | None = None,
) -> SfmFeatures:
    counts = [len(ids) for *_, ids in per_image]
    rows = [row for row, *_ in per_image]
    empty = np.zeros((0, kind.descriptor_dim))
    return SfmFeatures(
        image_ids=np.array(rows, dtype=np.int64),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        keypoints=np.concatenate([xy for _, xy, _, _ in per_image] or [np.zeros((0, 2))]).astype(np.float32),
        descriptors=np.concatenate([d for _, _, d, _ in per_image] or [empty]).astype(kind.storage),
        observed_ids=np.concatenate([ids for *_, ids in per_image] or [np.zeros(0)]).astype(np.int64),
        point_ids=point_ids,
        xyz=xyz,
        image_sizes=None if sizes is None else np.array([sizes[r] for r in rows], dtype=np.int64).reshape(-1, 2),
    )


# --------------------------------------------------------------------------- known poses


class KnownPoseTriangulation:
    """Points from SIFT matches between every pair of posed images: mutual ratio-test matches,
    chained into tracks, each track triangulated from all its views (linear, then kept when
    every view reprojects within :data:`TRIANGULATION_MAX_ERROR_PX`, in front of the camera,
    and seen under :data:`MIN_TRIANGULATION_ANGLE_DEG` or more). The matches are kept, so a
    model without one image (the held-out calibration) is a re-triangulation, not a re-match."""

    def __init__(
        self,
        cameras: dict[int, Camera],
        poses: dict[int, Pose],
        images: dict[int, np.ndarray],
        progress: bool = True,
        pairs: list[tuple[int, int]] | None = None,
    ):
        """``pairs``: the image pairs to match (default: every pair)."""
        self.cameras, self.poses, self.rows = cameras, poses, sorted(images)
        extractor = sift_extractor()
        self.keypoints, self.descriptors = {}, {}
        for row in tqdm(self.rows, desc="SIFT", unit="img", disable=not progress, dynamic_ncols=True):
            self.keypoints[row], self.descriptors[row] = extract_sift(images[row], extractor)
        if pairs is None:
            pairs = [(a, b) for i, a in enumerate(self.rows) for b in self.rows[i + 1 :]]
        self.matches = {
            (a, b): match_descriptors(self.descriptors[a], self.descriptors[b])
            for a, b in tqdm(pairs, desc="matching", unit="pair", disable=not progress, dynamic_ncols=True)
        }
        self._points: dict[tuple, np.ndarray | None] = {}  # track (sorted views) -> its point

    def features(self, without: int | None = None) -> SfmFeatures:
        """The points and their observing keypoints; ``without``: as if that image were not in
        the map (tracks chained again without its matches). A track met before is not
        triangulated again: a model without one image re-triangulates only the tracks it changed."""
        rows = [row for row in self.rows if row != without]
        per_image: dict[int, list[tuple[int, int]]] = {row: [] for row in rows}
        xyz = []
        for track in self._chain_tracks(without):
            key = tuple(sorted(track))
            if key not in self._points:
                self._points[key] = self._triangulate_track(track)
            point = self._points[key]
            if point is None:
                continue
            for row, k in track:
                per_image[row].append((k, len(xyz)))
            xyz.append(point)
        packed = []
        for row in rows:
            if not per_image[row]:
                continue
            index = np.array([k for k, _ in per_image[row]], dtype=np.int64)
            ids = np.array([p for _, p in per_image[row]], dtype=np.int64)
            packed.append((row, self.keypoints[row][index], self.descriptors[row][index], ids))
        return _pack(packed, np.arange(len(xyz), dtype=np.int64), np.array(xyz, dtype=np.float64).reshape(-1, 3))

    def _chain_tracks(self, without: int | None) -> list[list[tuple[int, int]]]:
        parent: dict[tuple[int, int], tuple[int, int]] = {}

        def find(node):
            while parent.setdefault(node, node) != node:
                parent[node] = parent[parent[node]]
                node = parent[node]
            return node

        for (a, b), matches in self.matches.items():
            if without in (a, b):
                continue
            for i, j in matches.tolist():
                parent[find((a, i))] = find((b, j))
        tracks: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for node in list(parent):
            tracks.setdefault(find(node), []).append(node)
        # one view, or two keypoints of one image in a track: no consistent point
        return [t for t in tracks.values() if len(t) >= 2 and len({row for row, _ in t}) == len(t)]

    def _triangulate_track(self, track: list[tuple[int, int]]) -> np.ndarray | None:
        return _triangulate(
            [self.cameras[r] for r, _ in track],
            [self.poses[r] for r, _ in track],
            [self.keypoints[r][k] for r, k in track],
        )


def _triangulate(cameras: list[Camera], poses: list[Pose], pixels: list[np.ndarray]) -> np.ndarray | None:
    rows = []
    for camera, pose, (u, v) in zip(cameras, poses, pixels):
        projection = camera.K @ pose.matrix[:3]
        rows += [u * projection[2] - projection[0], v * projection[2] - projection[1]]
    _, _, vt = np.linalg.svd(np.array(rows))
    if abs(vt[-1, 3]) < 1e-12:
        return None
    point = vt[-1, :3] / vt[-1, 3]
    rays = []
    for camera, pose, pixel in zip(cameras, poses, pixels):
        in_camera = pose.transform(point[None])
        if in_camera[0, 2] <= 0:  # behind (or on) the camera: checked before projecting
            return None
        if np.linalg.norm(camera.project(in_camera)[0] - pixel) > TRIANGULATION_MAX_ERROR_PX:
            return None
        rays.append((point - pose.center) / np.linalg.norm(point - pose.center))
    widest = max(math.degrees(math.acos(np.clip(a @ b, -1, 1))) for i, a in enumerate(rays) for b in rays[i + 1 :])
    return point if widest >= MIN_TRIANGULATION_ANGLE_DEG else None


def posed_database_model(
    root: Path, names: list[str], table: ImageTable, descriptors: np.ndarray, progress: bool = True
) -> SfmModel:
    """A database whose CSV gives every image's pose and camera (a rendered one, or one posed by
    other means): the map's SIFT triangulated from those poses, in their frame."""
    rows = list(range(len(names)))
    cameras = {r: Camera.from_dict(table.cameras[r]) for r in rows}
    poses = {r: Pose(tuple(table.qvec[r]), tuple(table.tvec[r])) for r in rows}
    pairs = None if len(rows) <= EXHAUSTIVE_MAX_IMAGES else retrieval_pairs(descriptors, RETRIEVAL_PAIRS)
    images = {r: read_image_file(root / names[r]) for r in rows}
    triangulation = KnownPoseTriangulation(cameras, poses, images, progress, pairs)

    def without(row: int) -> tuple[SfmFeatures, dict[int, Pose]]:
        return triangulation.features(without=row), {r: p for r, p in poses.items() if r != row}

    reconstruction = pycolmap.Reconstruction()  # the poses are the CSV's: no COLMAP model to keep
    return SfmModel(cameras, poses, triangulation.features(), reconstruction, 1, POSED_DATABASE, "given poses", without)


def scene_depth_model(root: Path, names: list[str], table: ImageTable, scene, progress: bool = True) -> SfmModel:
    """A posed database with a mesh of its scene (the demo town): each database image's SIFT
    keypoints lifted to 3D by the depth the mesh renders at that image's pose, instead of
    triangulated from matches between images. Every keypoint on smooth, drawn depth becomes its
    own point (320x240 renders: ~290 per image, where triangulation kept a few dozen), and a
    model without one image is the others' points as they are (their depth does not depend on
    it). ``scene``: the loaded mesh (:class:`services.pose.render.MeshScene`)."""
    rows = list(range(len(names)))
    cameras = {r: Camera.from_dict(table.cameras[r]) for r in rows}
    poses = {r: Pose(tuple(table.qvec[r]), tuple(table.tvec[r])) for r in rows}
    extractor = sift_extractor()
    lifted = {}
    bar = tqdm(total=len(rows), desc="SIFT + depth", unit="img", disable=not progress, dynamic_ncols=True)
    for start in range(0, len(rows), DEPTH_RENDER_BATCH):
        batch = rows[start : start + DEPTH_RENDER_BATCH]
        by_camera: dict[Camera, list[int]] = {}
        for r in batch:
            by_camera.setdefault(cameras[r], []).append(r)
        for camera, group in by_camera.items():
            depths = scene.render(camera, [poses[r] for r in group], depth=True).depth
            for r, depth in zip(group, depths):
                keypoints, descriptors = extract_sift(read_image_file(root / names[r]), extractor)
                xyz, keep = lift_by_depth(keypoints, depth, camera, poses[r])
                lifted[r] = (keypoints[keep], descriptors[keep], xyz)
                bar.update()
    bar.close()
    offsets = np.cumsum([0] + [len(lifted[r][2]) for r in rows])
    xyz = np.concatenate([lifted[r][2] for r in rows]).reshape(-1, 3)

    def features(without: int | None = None) -> SfmFeatures:
        per_image = [
            (r, lifted[r][0], lifted[r][1], np.arange(offsets[r], offsets[r + 1]))
            for r in rows
            if r != without and len(lifted[r][2])
        ]
        return _pack(per_image, np.arange(len(xyz), dtype=np.int64), xyz)

    def without(row: int) -> tuple[SfmFeatures, dict[int, Pose]]:
        return features(without=row), {r: p for r, p in poses.items() if r != row}

    return SfmModel(cameras, poses, features(), pycolmap.Reconstruction(), 1, SCENE_DEPTH, "given poses", without)


def lift_by_depth(
    keypoints: np.ndarray, depth: np.ndarray, camera: Camera, pose: Pose
) -> tuple[np.ndarray, np.ndarray]:
    """World points (K, 3) of the keypoints (COLMAP pixels: centres at +0.5) that sit on smooth,
    drawn depth (camera z, 0 where nothing was drawn), and the (N,) mask of those keypoints.
    The depth is interpolated bilinearly between the four pixel centres around the keypoint."""
    height, width = depth.shape
    x = np.clip(keypoints[:, 0] - 0.5, 0, width - 1)  # pixel-index coordinates
    y = np.clip(keypoints[:, 1] - 0.5, 0, height - 1)
    col, row = np.floor(x).astype(int), np.floor(y).astype(int)
    padded = np.pad(depth, 2, mode="edge")
    window = np.stack([padded[row + 2 + dy, col + 2 + dx] for dy in (-1, 0, 1, 2) for dx in (-1, 0, 1, 2)])
    low, high = window.min(axis=0), window.max(axis=0)
    keep = (low > 0) & (high - low < DEPTH_EDGE_SPREAD * low)
    fx, fy = x - col, y - row
    c0, c1 = np.minimum(col + 1, width - 1), np.minimum(row + 1, height - 1)
    z = (
        depth[row, col] * (1 - fx) * (1 - fy)
        + depth[row, c0] * fx * (1 - fy)
        + depth[c1, col] * (1 - fx) * fy
        + depth[c1, c0] * fx * fy
    )
    rays = np.c_[keypoints[keep], np.ones(int(keep.sum()))] @ np.linalg.inv(camera.K).T
    in_camera = rays * z[keep, None]
    return (in_camera - pose.t) @ pose.R, keep


def colmap_model(path: Path, dataset_root: Path, table: ImageTable, progress: bool = True) -> SfmModel:
    """An existing COLMAP model (text or binary): its cameras and poses, matched to the map's
    images by file name, re-triangulated from the map's own SIFT."""
    if not path.is_dir():
        raise DatasetError(f"--colmap-model {path} is not a folder with cameras/images/points3D (.txt or .bin)")
    try:
        reconstruction = pycolmap.Reconstruction(path)
    except Exception as exc:  # pycolmap raises its own error types, all with COLMAP's message
        raise DatasetError(f"--colmap-model {path}: not a COLMAP model ({exc})") from None
    by_name = {Path(p).name: i for i, p in enumerate(table.path)}
    cameras, poses, images = {}, {}, {}
    for image in reconstruction.images.values():
        row = by_name.get(Path(image.name).name)
        if row is None or not image.has_pose:
            continue
        rigid = image.cam_from_world()
        poses[row] = Pose.from_rt(rigid.rotation.matrix(), rigid.translation)
        cameras[row] = from_pycolmap(reconstruction.cameras[image.camera_id])
        images[row] = read_image_file(dataset_root / table.path[row])
    if len(poses) < 2:
        raise DatasetError(
            f"--colmap-model {path}: {len(poses)} of its {reconstruction.num_images()} images are among the map's "
            "database images (matched by file name); at least 2 are needed"
        )
    triangulation = KnownPoseTriangulation(cameras, poses, images, progress)

    def without(row: int) -> tuple[SfmFeatures, dict[int, Pose]]:
        return triangulation.features(without=row), {r: p for r, p in poses.items() if r != row}

    source = f"colmap model {path}"
    return SfmModel(cameras, poses, triangulation.features(), reconstruction, 1, source, "given poses", without)


# --------------------------------------------------------------------------- registration


def scene_distance(model: SfmModel) -> float:
    """Median over cameras of the median distance from the camera centre to the points it sees."""
    distances = []
    for row, pose in model.poses.items():
        if model.features.has_image(row):
            _, _, ids = model.features.of_image(row)
            distances.append(float(np.median(np.linalg.norm(model.features.points(ids) - pose.center, axis=1))))
    return float(np.median(distances))


def georegister(model: SfmModel, table: ImageTable, anchor: GeoRegistration | None = None) -> tuple[dict, dict | None]:
    """The similarity from the model frame to an ENU frame (``anchor``, else one at the images'
    mean GPS position), and that frame (None with the reason when the GPS cannot fix it)."""
    rows = sorted(model.poses)
    lat, lon = table.lat[rows].astype(np.float64), table.lon[rows].astype(np.float64)
    anchor = anchor or GeoRegistration(float(lat.mean()), float(lon.mean()), 0.0)
    targets = anchor.from_latlon(lat, lon, np.full(len(rows), anchor.height))
    # GPS has no useful height: the fit is made in 3D with every target at height 0, so the
    # model's up axis comes out vertical only if the cameras are roughly at one height
    centres = np.array([model.poses[r].center for r in rows])
    if model.source in (POSED_DATABASE, SCENE_DEPTH) and anchor is not None:
        # the CSV's poses are the scene's frame already (what a scene model requires): no fit,
        # only how far the GPS is from them horizontally (GPS carries no useful height)
        similarity = Similarity(1.0, np.eye(3), np.zeros(3))
        residuals = np.linalg.norm((centres - targets)[:, :2], axis=1)
        fit = SimilarityFit(similarity, inliers=residuals < GEO_THRESHOLD_M, residuals_m=residuals)
        return {**fit.report(), "note": "the database poses are in the scene's ENU frame"}, {
            "type": "enu",
            **anchor.to_dict(),
        }
    fit = fit_similarity_ransac(centres, targets, GEO_THRESHOLD_M)
    report = fit.report()
    if fit.similarity is None:
        log.warning("SfM model stays in its own frame: %s", fit.reason)
        return report, None
    log.info(
        "SfM model geo-registered: %d of %d camera centres within %.0f m of their GPS (median residual %.2f m)",
        report["inliers"],
        len(rows),
        GEO_THRESHOLD_M,
        report["residual_median_m"],
    )
    return report, {"type": "enu", **anchor.to_dict()}


@dataclass
class HeldOut:
    """One posed image localized (unknown intrinsics, as a query) against the model rebuilt
    without it; errors in the full model's frame and units."""

    row: int
    result: PnPResult
    position_error: float = math.nan
    angle_deg: float = math.nan
    units: float = 1.0  # full-model units per unit of the held-out model (the alignment's scale)
    reason: str = ""
    other: HeldOut | None = None  # the camera hypothesis PnP did not keep (``result.other``), judged too

    def way(self, source: str) -> HeldOut:
        """This image as the pose made with ``source`` intrinsics (an
        :class:`~services.contracts.stages.IntrinsicsSource`) came out, kept or not: what that
        way's accuracy factor is fit on. An image PnP did not get to try that way on failed it
        for the kept one's reason."""
        for held in (self, self.other):
            if held is not None and held.result is not None and held.result.intrinsics == source:
                return held
        return HeldOut(self.row, None, reason=self.reason or f"PnP did not try {source} intrinsics")

    def report(self) -> dict:
        if self.reason:
            return {"image": self.row, "reason": self.reason}
        return {
            "image": self.row,
            "error": round(self.position_error, 5),
            "angle_deg": round(self.angle_deg, 3),
            "sigma": round(self.result.position_sigma * self.units, 5),
            "inliers": self.result.inliers,
        }


def localize_held_out(
    model: SfmModel,
    row: int,
    rgb: np.ndarray,
    ranked: list[int],
    top_k: int,
    kind: SfmFeatureKind | None = None,
    camera: Camera | None = None,
    fold: tuple[SfmFeatures, dict[int, Pose]] | None = None,
) -> HeldOut:
    """``ranked``: the other images, most similar first (what retrieval would give); ``kind``:
    the model's features, extracted from the image and matched as the pose stage does (None:
    SIFT); ``camera``: the image's intrinsics as a request would give them (None: searched, as
    for a query without any); ``fold``: ``model.fold(row)`` when already made."""
    features, poses = fold or model.fold(row)
    shared = [r for r in poses if r in model.poses and r != row]
    if len(shared) < 3:
        return HeldOut(
            row, None, reason=f"the model without it registers {len(shared)} images (3 are needed to align it)"
        )
    align = umeyama([poses[r].center for r in shared], [model.poses[r].center for r in shared])
    candidates = [r for r in ranked if r in poses][:top_k]
    result, _ = localize_photo(kind or SiftSfmFeatures(), rgb, camera, IntrinsicsSource.REQUEST, candidates, features)

    def judged(result: PnPResult) -> HeldOut:
        if not result.trusted:
            return HeldOut(row, result, reason=result.reason)
        estimate, truth = align.transform_pose(result.pose), model.poses[row]
        return HeldOut(
            row,
            result,
            float(np.linalg.norm(estimate.center - truth.center)),
            float(rotation_angle_deg(estimate.R, truth.R)),
            align.scale,
        )

    held = judged(result)
    held.other = judged(result.other) if result.other is not None else None
    return held


def calibrate_accuracy(
    model: SfmModel,
    descriptors: np.ndarray,
    images: dict[int, np.ndarray],
    top_k: int,
    progress: bool = True,
    count: int = CALIBRATION_IMAGES,
    known_cameras: bool = False,
    kind: SfmFeatureKind | None = None,
    table: ImageTable | None = None,
) -> dict:
    """Up to ``count`` registered database images, each localized against the model rebuilt
    without it (retrieval by global descriptor, as at serve time), and the split-conformal
    factor from the predicted sigma to the error against its pose. ``known_cameras`` (a posed
    database, whose cameras a query from the same rig shares): each is also localized with its
    own intrinsics, a second factor (``with_intrinsics``) for requests that give theirs.
    ``kind``: the model's features (None: SIFT), what the held-out images are localized with.

    ``table`` (the images' GPS): each held-out image is also localized against the images it
    is most like among those farther than the retrieval radius, the candidates a wrong
    retrieval would hand PnP, and how many of those poses PnP would have accepted is recorded
    (``wrong_candidates``): with the held-out images' own acceptance, what PnP accepting or
    refusing a pose says about its candidates (the gateway's Bayes, ``_confidence_after_pnp``)."""
    rows = sorted(model.poses)
    if len(rows) > count:
        rows = [rows[i] for i in np.linspace(0, len(rows) - 1, count).round().astype(int)]
    kind = kind or SiftSfmFeatures()
    held, held_known, wrong, wrong_known = [], [], [], []
    for row in tqdm(rows, desc="PnP calibration", unit="img", disable=not progress, dynamic_ncols=True):
        ranked = [r for r in np.argsort(-(descriptors @ descriptors[row])).tolist() if r != row]
        far = _farther_than_radius(table, row, ranked) if table is not None else []
        fold = model.fold(row)
        # as a query without intrinsics, and (a posed database) with the image's own
        settings = [(held, wrong, None)] + ([(held_known, wrong_known, model.cameras[row])] if known_cameras else [])
        for right_out, wrong_out, camera in settings:
            right_out.append(localize_held_out(model, row, images[row], ranked, top_k, kind, camera, fold))
            if far:
                wrong_out.append(localize_held_out(model, row, images[row], far, top_k, kind, camera, fold))

    # each way PnP poses a query without intrinsics has its own factor: at the database's focal
    # length the errors are smaller against the same (focal-marginal) sigma than with it
    # estimated, and one factor for both had the town's queries from another camera (zoomed
    # 1.25x) within their radius 104 times of 180 against 0.89 promised
    def way(held_out: list[HeldOut], source: IntrinsicsSource) -> list[HeldOut]:
        return [h.way(source) for h in held_out]

    estimated, database = IntrinsicsSource.ESTIMATED, IntrinsicsSource.DATABASE_CAMERA
    accuracy = {
        **_factors(way(held, estimated), way(wrong, estimated)),
        "sigma": SIGMA_WITH_FOCAL,
        DATABASE_CAMERA_CALIBRATION: _factors(way(held, database), way(wrong, database)),
    }
    if known_cameras:
        accuracy["with_intrinsics"] = _factors(held_known, wrong_known)
    return accuracy


def _farther_than_radius(table: ImageTable, row: int, ranked: list[int]) -> list[int]:
    """``ranked`` less the images within the retrieval radius of ``row``: the places a wrong
    retrieval answer would be (metres as the retrieval calibration measures them)."""
    d = table.distances_m(row, ranked)
    return [r for r, distance in zip(ranked, d) if distance > DEFAULT_RADIUS_M]


def _factors(held: list[HeldOut], wrong: list[HeldOut]) -> dict:
    localized = [h for h in held if not h.reason]
    position = [h.position_error / (h.result.position_sigma * h.units) for h in localized]
    orientation = [h.angle_deg / h.result.orientation_sigma_deg for h in localized]
    # the serving check (SfmLocalizer), on the support as the map stores it: a pose less
    # certain than every held-out one is refused
    reports = [h.report() for h in held]
    support = sigma_support(reports)
    support = math.inf if support is None else support
    accepted = [not h.reason and h.result.position_sigma * h.units <= support for h in wrong]
    return {
        "position": _factor(position),
        "orientation": _factor(orientation),
        "held_out": reports,
        "wrong_candidates": {
            "radius_m": DEFAULT_RADIUS_M,
            "accepted": sum(accepted),
            "of": len(wrong),
            "images": [{**h.report(), "accepted": a} for h, a in zip(wrong, accepted)],
        },
    }


def _factor(ratios: list[float]) -> dict:
    """The split-conformal factor from a pose's predicted sigma to its error at
    :data:`ACCURACY_LEVEL` coverage (None when there are too few held-out images for one)."""
    finite = [r for r in ratios if math.isfinite(r)]
    factor = conformal_quantile(finite, ACCURACY_LEVEL) if finite else math.inf
    return {
        "factor": factor if math.isfinite(factor) else None,
        "n": len(finite),
        "coverage": ACCURACY_LEVEL,
        "needs": min_conformal_samples(ACCURACY_LEVEL),
    }


def is_posed(table: ImageTable) -> bool:
    """Whether the CSV gave every database image its pose and camera (then nothing is reconstructed)."""
    return bool(np.isfinite(table.qvec).all() and all(table.cameras))


def check_sfm_features(name: str, table: ImageTable, colmap_model_path: Path | None) -> None:
    """Refuse, before the build's work, features other than SIFT where the model is not
    reconstructed: a posed database and a ``--colmap-model`` are triangulated (or lifted by
    depth) from SIFT only. An unknown name (a queued job's options are not the CLI's) too."""
    if name not in SFM_FEATURES:
        raise InvalidOption(f"unknown SfM features {name!r}; use {', '.join(SFM_FEATURES)}")
    if name == DEFAULT_SFM_FEATURES:
        return
    if colmap_model_path is not None or is_posed(table):
        given = "--colmap-model" if colmap_model_path is not None else "a CSV with every pose"
        raise DatasetError(
            f"--sfm-features {name} applies to a reconstruction (--sfm on photos without poses); {given} is "
            f"triangulated from {DEFAULT_SFM_FEATURES} features only"
        )


def write_sfm(
    directory: Path,
    dataset,
    table: ImageTable,
    descriptors: np.ndarray,
    colmap_model_path: Path | None,
    anchor: GeoRegistration | None = None,
    top_k: int = DEFAULT_TOP_K,
    progress: bool = True,
    scene_mesh: tuple[Path, list[float]] | None = None,
    kind: SfmFeatureKind | None = None,
) -> dict:
    """Build (or import) the model, geo-register and calibrate it, write its files into the
    map folder and return the manifest section. ``anchor``: the ENU frame to register into (the
    map's scene frame, so MCLoc can refine a PnP pose), else one at the images' mean GPS. A
    database with poses in its CSV is lifted by the depth of ``scene_mesh`` (file, up axis) when
    the map has one, else triangulated from the poses; otherwise it is reconstructed, from
    ``kind``'s features (None: SIFT; another is refused by :func:`check_sfm_features` first)."""
    kind = kind or SiftSfmFeatures()
    names = [record.path for record in dataset.records]
    posed = is_posed(table)
    calibration_images = CALIBRATION_IMAGES
    scene = None
    if posed and scene_mesh is not None:
        from services.pose.render import load_scene  # the GL renderer loads only for maps with a scene

        scene = load_scene(*scene_mesh)
    with tempfile.TemporaryDirectory(prefix="vloc-sfm-") as work:
        if colmap_model_path is not None:
            model = colmap_model(Path(colmap_model_path), dataset.root, table, progress)
        elif scene is not None and scene.kind == "mesh":  # a point cloud's splats give no exact depth
            model = scene_depth_model(dataset.root, names, table, scene, progress)
            calibration_images = DEPTH_CALIBRATION_IMAGES
        elif posed:
            model = posed_database_model(dataset.root, names, table, descriptors, progress)
        else:
            model = incremental_model(dataset.root, names, Path(work), descriptors, progress, kind)
        registered = len(model.poses)
        log.info(
            "SfM: %d of %d database images registered, %d model(s) (the largest kept), %d 3D points with features",
            registered,
            len(names),
            model.models,
            len(model.features.point_ids),
        )
        if len(model.features.point_ids) == 0:
            raise DatasetError(
                "the SfM model has no 3D point observed by the map's features: nothing to localize against"
            )
        georegistration, geo = georegister(model, table, anchor)
        images = {row: read_image_file(dataset.root / names[row]) for row in model.poses}
        accuracy = calibrate_accuracy(
            model, descriptors, images, top_k, progress, calibration_images, posed, kind, table
        )
        if accuracy["position"]["factor"] is None:
            log.warning(
                "SfM: %s; until then its PnP poses are reported beside the previous stage's answer, "
                "which stays the location",
                uncalibrated_reason(accuracy["position"]),
            )
    model_dir = directory / SfmSection.MODEL_DIR
    model_dir.mkdir(parents=True)
    model.reconstruction.write_binary(str(model_dir))
    model.features.save(directory / SfmSection.FEATURES_FILE)
    return {
        "features": kind.name,
        "feature_config": kind.config(),
        "source": model.source,
        "images": len(names),
        "registered_images": registered,
        "models": model.models,
        "initialization": model.initialization,
        "points3d": int(len(model.features.point_ids)),
        "georegistration": georegistration,
        "geo": geo,
        "localization": {
            "top_k": top_k,
            "min_inliers": MIN_INLIERS,
            "accuracy": accuracy,
            "scene_distance": scene_distance(model),  # model units: the scale of the held-out errors
        },
    }
