"""MCLoc: render-and-compare pose refinement with a particle filter over pre-trained features.

The filter keeps several independent *beams*. Each step, every beam perturbs its best poses
(Gaussian noise on the camera centre, vertical std a tenth of the horizontal one; a rotation
about a uniformly random axis by a uniform angle), renders the candidates, scores them against
the query with :func:`~services.pose.features.feature_distance` and keeps its best poses (the
kept poses compete with their offspring, so a beam's best score never gets worse). The noise
decays linearly and restarts every ``restart_every`` steps. A schedule of stages goes coarse to
fine: deeper feature levels and low resolution first (wide convergence basin), shallower levels
and higher resolution last (precision). At each stage boundary the beams' poses are pooled,
re-scored at the new level and dealt out again, best first, so weak beams restart from strong
poses. Everything stays in memory; nothing is written between steps.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from services.common.config import Settings
from services.common.errors import InvalidInput, InvalidOption
from services.common.geometry import (
    Camera,
    Pose,
    axis_angle_to_matrix,
    horizontal_basis,
    random_unit_vectors,
    rotation_angle_deg,
)
from services.pose.features import DenseFeatures, feature_distance
from services.pose.openvino_runtime import check_precision_runs_here
from services.pose.render import Scene


@dataclass(frozen=True)
class Stage:
    """One stage of a coarse-to-fine schedule."""

    steps: int
    """Most particle-filter steps in this stage (fewer when it converges first)."""
    candidates: int
    """Poses rendered per step, over all beams (split evenly; the first beams get the remainder)."""
    keep: int
    """Best poses each beam keeps and perturbs from one step to the next."""
    level: str
    """Feature level scored in this stage (e.g. ``layer3``, ``s16``)."""
    translation_std: tuple[float, float, float]
    """Std of the camera-centre noise at full strength along (horizontal, horizontal, up), in
    scene units; multiplied by ``refine(scale=...)``."""
    rotation_deg: float
    """Largest rotation angle at full strength; each candidate turns by U(0, this) degrees."""
    resolution: int
    """Long side, in pixels, of the renders and of the query as resized for this stage."""
    settle_steps: int = 0
    """The stage also ends once its best pose has stopped moving: over the last this many steps
    it moved less than ``settle_fraction`` of the stage's full-strength noise (horizontal
    translation std, rotation angle). The score can keep creeping down by more than the
    preset's ``min_improvement`` while the pose moves by millimetres; 0 turns the test off."""
    settle_fraction: float = 0.25
    feature_precision: str = "f32"
    """``f32``, ``int8`` (the network quantised by NNCF on OpenVINO, ``services/pose/int8.py``)
    or ``bf16`` (OpenVINO's bf16 kernels, on CPUs with AVX512_BF16 or AMX only); part of the
    schedule key, since their scores differ from f32's."""

    def still_within_m(self, scale: float = 1.0) -> float:
        """The move this stage counts as standing still (``settle_fraction`` of its horizontal
        noise): what it resolves. A start already that close to the truth is one it cannot
        improve on."""
        return self.settle_fraction * min(self.translation_std[:2]) * scale


@dataclass(frozen=True)
class Preset:
    """A named refinement schedule."""

    name: str
    backbone: str
    """Feature network: ``efficientnet_lite0`` (weights ship with vloc) or ``resnet18``."""
    beams: int
    """Independent beams."""
    stages: tuple[Stage, ...]
    restart_every: int
    """The noise decays linearly from full strength to ``1/restart_every`` of it over this many
    steps, then restarts (counted within each stage)."""
    patience: int
    """A stage ends early after this many consecutive steps without improvement; when the last
    stage ends so, the refinement has converged."""
    min_improvement: float
    """Relative drop of the best score that counts as an improvement."""
    aim_at_pivot: bool = False
    """Re-aim every moved camera at the point it looked at (at the median depth of the initial
    view) before the random rotation. Not in the thesis: it decouples translation from
    rotation (a sideways step no longer slides the whole view), which a few hundred renders on
    a CPU need; the thesis' thousands of renders find such pairs by chance."""
    description: str = ""

    @property
    def max_renders(self) -> int:
        return sum(s.steps * s.candidates for s in self.stages)

    @property
    def schedule_key(self) -> str:
        """A digest of every field that shapes the refinement and its score (all but the
        name and the description): a map's refine calibration maps this schedule's scores to
        radii, and means nothing for another (a new resolution changes every score)."""
        fields = dataclasses.asdict(self)
        del fields["name"], fields["description"]
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


PRESETS: dict[str, Preset] = {
    # The published Cambridge Landmarks schedule (thesis ch. 7, public configuration): about
    # 5,000 renders per query with ResNet-18 features; translation noise in metres.
    "cambridge": Preset(
        name="cambridge",
        backbone="resnet18",
        beams=2,
        stages=(
            Stage(
                steps=40,
                candidates=52,
                keep=2,
                level="layer3",
                translation_std=(1.2, 1.2, 0.1),
                rotation_deg=10.0,
                resolution=320,
            ),
            Stage(
                steps=30,
                candidates=40,
                keep=2,
                level="layer2",
                translation_std=(0.4, 0.4, 0.04),
                rotation_deg=4.0,
                resolution=320,
            ),
            Stage(
                steps=60,
                candidates=32,
                keep=1,
                level="layer2",
                translation_std=(0.15, 0.15, 0.02),
                rotation_deg=1.5,
                resolution=480,
            ),
        ),
        restart_every=20,
        patience=20,
        min_improvement=1e-4,
        description="thesis schedule for Cambridge Landmarks; needs ResNet-18 weights from a local path",
    ),
    # Two CPU cores: at most 784 renders (most at 96 px), EfficientNet-Lite0 (shipped weights).
    # Translation noise is in metres for street-level scenes seen from ~10 m; for other scenes
    # pass scale = (typical camera-to-scene distance) / 10 m.
    "cpu": Preset(
        name="cpu",
        backbone="efficientnet_lite0",
        beams=2,
        stages=(
            Stage(
                steps=20,
                candidates=24,
                keep=2,
                level="s16",
                translation_std=(1.5, 1.5, 0.15),
                rotation_deg=8.0,
                # 96x72 px, a 6x5 map: the coarse stage only has to find the right facade, and
                # each of its steps costs half of what 128 px did (town protocol: the same
                # accuracy, docs/pose.md "Speed, third pass")
                resolution=96,
                # int8 here only: 1.2x faster refines, the same 29 of 36 town cases converged;
                # int8 in the finer stages too lost cases (docs/pose.md "Int8 features")
                feature_precision="int8",
            ),
            Stage(
                steps=10,
                candidates=16,
                keep=2,
                level="s8",
                translation_std=(0.4, 0.4, 0.04),
                rotation_deg=3.0,
                resolution=128,
            ),
            Stage(
                steps=12,
                candidates=12,
                keep=1,
                level="s8",
                translation_std=(0.12, 0.12, 0.012),
                rotation_deg=1.0,
                resolution=192,
                # the finest, costliest steps: stop once the pose stays within 3 cm and 0.25 deg
                # for 4 steps (town protocol: 10 % fewer steps, the same 9 of 12 converged;
                # earlier stages are left to their schedule, their best pose still jumps late)
                settle_steps=4,
            ),
        ),
        restart_every=10,
        patience=8,
        min_improvement=1e-4,
        aim_at_pivot=True,
        description="a few seconds per query on 2 CPU cores; ~1/10 of the thesis' renders",
    ),
}
# The `cpu` schedule with its finer stages' features in bf16, for CPUs that compute bf16
# natively (AVX512_BF16, AMX; refused elsewhere): on the town protocol 1.16-1.26x faster refines
# on a Zen 4 VM, 26 against 27 of 36 cases converged (docs/pose.md "bf16").
PRESETS["cpu-bf16"] = dataclasses.replace(
    PRESETS["cpu"],
    name="cpu-bf16",
    stages=(
        PRESETS["cpu"].stages[0],
        *(dataclasses.replace(stage, feature_precision="bf16") for stage in PRESETS["cpu"].stages[1:]),
    ),
    description="the cpu schedule, its finer stages' features in bf16 (CPUs with native bf16 only)",
)
# An initial pose already within ~0.5 m and ~3 degrees (PnP on verified matches, a previous
# frame): the `cpu` schedule without its coarse s16 stage, 304 renders instead of 784.
PRESETS["cpu-near"] = dataclasses.replace(
    PRESETS["cpu"],
    name="cpu-near",
    stages=PRESETS["cpu"].stages[1:],
    description="the cpu schedule less its coarse stage, for initial poses within ~0.5 m / 3 deg",
)


@dataclass
class StageHistory:
    level: str
    resolution: int
    steps: int = 0
    renders: int = 0
    start_score: float = float("nan")
    end_score: float = float("nan")
    best_scores: list[float] = field(default_factory=list)
    """Best score after each step (the rescored pool first)."""
    ended_by: str = "schedule"
    """``schedule`` (all steps run), ``converged`` (patience ran out), ``settled`` (the best pose
    stopped moving, ``Stage.settle_steps``) or ``timeout``."""
    seconds: float = 0.0
    render_s: float = 0.0
    features_s: float = 0.0
    scoring_s: float = 0.0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class RefineResult:
    pose: Pose
    """Best pose found (the initial pose when status is ``failed``)."""
    score: float
    """Its feature distance at the last stage's level (lower is better)."""
    initial_score: float
    """The initial pose's feature distance at the same level and resolution as ``score`` (the
    last stage that scored), so ``score <= initial_score`` says the refinement improved on its
    start."""
    status: str
    """``ok`` (schedule finished or converged), ``timeout`` (budget spent, or the caller gone,
    first: the pose is the best so far), ``failed`` (the scene is not visible from the initial
    pose)."""
    converged: bool
    message: str
    steps: int
    renders: int
    elapsed_s: float
    stages: list[StageHistory]

    def to_dict(self) -> dict:
        return {
            "pose": self.pose.to_dict(),
            "score": self.score,
            "initial_score": self.initial_score,
            "status": self.status,
            "converged": self.converged,
            "message": self.message,
            "steps": self.steps,
            "renders": self.renders,
            "elapsed_s": self.elapsed_s,
            "stages": [s.to_dict() for s in self.stages],
        }


_extractor_lock = threading.Lock()
_extractors: dict[tuple[str, str | None, str, str], DenseFeatures] = {}


def feature_extractor(backbone: str, weights_path: str | Path | None = None) -> DenseFeatures:
    """A shared :class:`DenseFeatures` per (backbone, weights, runtime, device) so repeated
    queries load once; the runtime and device are the settings' ``VLOC_RUNTIME`` and
    ``VLOC_DEVICE``, as for the descriptor network."""
    settings = Settings()
    key = (backbone, None if weights_path is None else str(weights_path), settings.runtime, settings.device)
    with _extractor_lock:
        if key not in _extractors:
            _extractors[key] = DenseFeatures(backbone, weights_path, runtime=settings.runtime, device=settings.device)
        return _extractors[key]


def prepare_features(preset: str | Preset, camera: Camera, weights_path: str | Path | None = None) -> None:
    """Ready the preset's feature network for queries seen by ``camera`` (or any camera of its
    aspect ratio): OpenVINO converts one graph per stage size, seconds each, which a map's
    loader pays here rather than its first query's time budget."""
    preset = get_preset(preset)
    extractor = feature_extractor(preset.backbone, weights_path)
    for stage in preset.stages:
        small = camera.scaled_to(stage.resolution)
        extractor.prepare(stage.level, small.height, small.width, stage.feature_precision)


def check_preset_runs_here(preset: str | Preset) -> Preset:
    """The preset, if this machine can run every stage of it (bf16 stages need a CPU with native
    bf16 on the OpenVINO runtime); else InvalidOption saying why."""
    preset = get_preset(preset)
    if Settings().runtime == "openvino":
        for stage in preset.stages:
            check_precision_runs_here(stage.feature_precision)
    return preset


def get_preset(preset: str | Preset) -> Preset:
    if isinstance(preset, Preset):
        return preset
    if preset not in PRESETS:
        raise InvalidOption(f"unknown refinement preset {preset!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[preset]


def _resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    if image.shape[1] == width and image.shape[0] == height:
        return image
    # PIL's bilinear filter widens its support when shrinking, i.e. it low-passes like a camera would
    return np.asarray(Image.fromarray(image).resize((width, height), Image.BILINEAR))


class _Scorer:
    """Renders poses and scores them against the query at one level and resolution."""

    def __init__(
        self,
        scene: Scene,
        extractor: DenseFeatures,
        query: np.ndarray,
        camera: Camera,
        stage: Stage,
        history: StageHistory,
    ):
        self.scene, self.extractor, self.level, self.history = scene, extractor, stage.level, history
        self.precision = stage.feature_precision
        self.camera = camera.scaled_to(stage.resolution)
        query_small = _resize(query, self.camera.width, self.camera.height)
        self.query_features = extractor(query_small, self.level, precision=self.precision)[self.level]

    def __call__(self, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        renders = self.scene.render(self.camera, (rotations, translations)).color
        t1 = time.perf_counter()
        features = self.extractor(renders, self.level, precision=self.precision)[self.level]
        t2 = time.perf_counter()
        scores = feature_distance(self.query_features, features).numpy().astype(np.float64)
        t3 = time.perf_counter()
        h = self.history
        h.render_s += t1 - t0
        h.features_s += t2 - t1
        h.scoring_s += t3 - t2
        h.renders += len(rotations)
        return scores


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotations (N, 3, 3) turning unit vectors ``a`` onto unit vectors ``b``."""
    axis = np.cross(a, b)
    sin = np.linalg.norm(axis, axis=1)
    cos = np.einsum("ni,ni->n", a, b)
    axis = np.where(sin[:, None] > 1e-12, axis / np.maximum(sin, 1e-12)[:, None], np.array([1.0, 0.0, 0.0]))
    return axis_angle_to_matrix(axis, np.arctan2(sin, cos))


def _perturb(
    rng: np.random.Generator,
    rotations: np.ndarray,
    centers: np.ndarray,
    count: int,
    basis: np.ndarray,
    translation_std: np.ndarray,
    rotation_deg: float,
    pivot_depth: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` children of the parents (cycled): world-to-camera rotations and centres.

    With ``pivot_depth``, a moved camera is first re-aimed so that the point ``pivot_depth``
    ahead of its parent stays on the same ray, then turned by the random rotation."""
    parent = np.arange(count) % len(rotations)
    noise = rng.normal(size=(count, 3)) * translation_std  # along (e1, e2, up)
    new_centers = centers[parent] + noise @ basis
    base = rotations[parent]
    if pivot_depth is not None:
        pivots = centers[parent] + pivot_depth * base[:, 2]  # row 2 of R: the viewing direction
        seen_from_child = np.einsum("nij,nj->ni", base, pivots - new_centers)
        seen_from_child /= np.linalg.norm(seen_from_child, axis=1, keepdims=True)
        base = _align(seen_from_child, np.array([[0.0, 0.0, 1.0]]).repeat(count, 0)) @ base
    axes = random_unit_vectors(rng, count)
    angles = np.radians(rng.uniform(0.0, rotation_deg, size=count))
    # turn each camera about its own centre: R' = dR R (a random axis, so the frame does not matter)
    return axis_angle_to_matrix(axes, angles) @ base, new_centers


def _best_pose(beams: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and centre of the best pose over all beams (each beam is sorted best first)."""
    winner = min(range(len(beams)), key=lambda b: beams[b][2][0])
    return beams[winner][0][0], beams[winner][1][0]


def _translations(rotations: np.ndarray, centers: np.ndarray) -> np.ndarray:
    return -np.einsum("nij,nj->ni", rotations, centers)


def refine(
    query_rgb: np.ndarray,
    camera: Camera,
    init_pose: Pose,
    scene: Scene,
    preset: str | Preset = "cpu",
    seed: int = 0,
    budget_s: float | None = None,
    scale: float = 1.0,
    up: Sequence[float] | None = None,
    vertical_ratio: float | None = None,
    extractor: DenseFeatures | None = None,
    weights_path: str | Path | None = None,
    cancelled: threading.Event | None = None,
) -> RefineResult:
    """Refine ``init_pose`` of the query image (H, W, 3 uint8 RGB, ``camera`` its intrinsics) by
    render-and-compare against ``scene``.

    ``scale`` multiplies the preset's translation noise (the scene's size relative to the one
    the preset was tuned for); ``up`` overrides ``scene.up`` (which direction is vertical);
    ``vertical_ratio`` overrides the preset's vertical-to-horizontal noise ratio (about 1/10:
    cameras of street-level and aerial maps move little in height; use 1 for objects seen
    from all sides, where no direction is special);
    ``budget_s`` stops the refinement, with status ``timeout``, once that many seconds are
    spent (checked before each step, so one step may overrun it); ``cancelled``, set when nobody
    waits for the answer any more (the caller went away), stops it the same way. ``extractor`` or
    ``weights_path`` choose the features (default: the preset's backbone). Same inputs and
    ``seed``, same result.
    """
    started = time.perf_counter()
    preset = get_preset(preset)
    query_rgb = np.asarray(query_rgb)
    if query_rgb.ndim != 3 or query_rgb.shape[2] != 3 or query_rgb.dtype != np.uint8:
        raise InvalidInput(f"the query must be an HxWx3 uint8 RGB image, got {query_rgb.shape} {query_rgb.dtype}")
    height, width = query_rgb.shape[:2]
    camera.check_describes(width, height)
    if not scale > 0:
        raise InvalidInput(f"scale must be positive, got {scale}")
    if budget_s is not None and not budget_s > 0:
        raise InvalidInput(f"budget_s must be positive, got {budget_s}")
    extractor = extractor or feature_extractor(preset.backbone, weights_path)
    for stage in preset.stages:
        extractor.check_level(stage.level)
    if vertical_ratio is not None and not vertical_ratio >= 0:
        raise InvalidInput(f"vertical_ratio must be non-negative, got {vertical_ratio}")
    basis = horizontal_basis(scene.up if up is None else up)
    rng = np.random.default_rng(seed)

    def elapsed() -> float:
        return time.perf_counter() - started

    def caller_gone() -> bool:
        return cancelled is not None and cancelled.is_set()

    def out_of_time() -> bool:
        return (budget_s is not None and elapsed() > budget_s) or caller_gone()

    coverage_camera = camera.scaled_to(preset.stages[0].resolution)
    coverage = scene.render(coverage_camera, init_pose, depth=True).depth[0]
    if not (coverage > 0).any():
        return RefineResult(
            init_pose,
            float("nan"),
            float("nan"),
            "failed",
            False,
            "the scene model is not visible from the initial pose",
            0,
            1,
            elapsed(),
            [],
        )
    pivot_depth = float(np.median(coverage[coverage > 0])) if preset.aim_at_pivot else None

    # each beam: (rotations (k,3,3), centres (k,3), scores (k,)), sorted best first
    pool_rotations, pool_centers = init_pose.R[None], init_pose.center[None]
    beams: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    histories: list[StageHistory] = []
    initial_score = float("nan")
    scored_stage = -1  # the last stage whose scorer ranked the beams
    status, converged, total_steps = "ok", False, 0

    for stage_index, stage in enumerate(preset.stages):
        history = StageHistory(stage.level, stage.resolution)
        histories.append(history)
        stage_started = time.perf_counter()
        if out_of_time():
            history.ended_by, status = "timeout", "timeout"
            break
        score = _Scorer(scene, extractor, query_rgb, camera, stage, history)
        pool_scores = score(pool_rotations, _translations(pool_rotations, pool_centers))
        scored_stage = stage_index
        order = np.argsort(pool_scores, kind="stable")
        if stage_index == 0:  # the first pool is the initial pose alone
            initial_score = float(pool_scores[0])
        # deal the pool out best first: beam b gets ranks b, b + B, ... (all share a lone pose)
        beams = []
        for b in range(preset.beams):
            ranks = order[b :: preset.beams] if len(order) >= preset.beams else order
            ranks = ranks[: stage.keep]
            beams.append((pool_rotations[ranks], pool_centers[ranks], pool_scores[ranks]))
        best = min(float(s[0]) for _, _, s in beams)
        history.start_score = best
        history.best_scores.append(best)
        stale = 0
        # the stage's best pose after each step, for the settle test
        settle_t = stage.still_within_m(scale)
        settle_r = stage.settle_fraction * stage.rotation_deg
        trail = [_best_pose(beams)]
        per_beam = [
            stage.candidates // preset.beams + (b < stage.candidates % preset.beams) for b in range(preset.beams)
        ]
        for step in range(stage.steps):
            if out_of_time():
                history.ended_by, status = "timeout", "timeout"
                break
            strength = 1.0 - (step % preset.restart_every) / preset.restart_every
            t_std = np.asarray(stage.translation_std, dtype=np.float64) * scale * strength
            if vertical_ratio is not None:
                t_std[2] = vertical_ratio * 0.5 * (t_std[0] + t_std[1])
            children = [
                _perturb(rng, r, c, n, basis, t_std, stage.rotation_deg * strength, pivot_depth)
                for (r, c, _), n in zip(beams, per_beam)
            ]
            rotations = np.concatenate([r for r, _ in children])
            centers = np.concatenate([c for _, c in children])
            scores = score(rotations, _translations(rotations, centers))
            offset = 0
            for b, ((r, c, s), n) in enumerate(zip(beams, per_beam)):
                all_r = np.concatenate([r, rotations[offset : offset + n]])
                all_c = np.concatenate([c, centers[offset : offset + n]])
                all_s = np.concatenate([s, scores[offset : offset + n]])
                top = np.argsort(all_s, kind="stable")[: stage.keep]
                beams[b] = (all_r[top], all_c[top], all_s[top])
                offset += n
            history.steps += 1
            total_steps += 1
            new_best = min(float(s[0]) for _, _, s in beams)
            stale = 0 if new_best < best * (1.0 - preset.min_improvement) else stale + 1
            best = new_best
            history.best_scores.append(best)
            if stale >= preset.patience:
                history.ended_by = "converged"
                break
            trail.append(_best_pose(beams))
            if stage.settle_steps and len(trail) > stage.settle_steps:
                (r_then, c_then), (r_now, c_now) = trail[-1 - stage.settle_steps], trail[-1]
                if np.linalg.norm(c_now - c_then) < settle_t and rotation_angle_deg(r_now, r_then) < settle_r:
                    history.ended_by = "settled"
                    break
        history.end_score = best
        history.seconds = time.perf_counter() - stage_started
        pool_rotations = np.concatenate([r for r, _, _ in beams])
        pool_centers = np.concatenate([c for _, c, _ in beams])
        if status == "timeout":
            break
        converged = history.ended_by in ("converged", "settled") and stage_index == len(preset.stages) - 1

    spent = "the caller went away" if caller_gone() else f"time budget of {budget_s} s spent"
    if not beams:  # the budget ran out (or the caller went) before the first stage scored anything
        return RefineResult(
            init_pose,
            float("nan"),
            initial_score,
            "timeout",
            False,
            f"{spent} before the first step",
            0,
            1,
            elapsed(),
            histories,
        )
    rot, center = _best_pose(beams)
    best_score = min(float(s[0]) for _, _, s in beams)
    if scored_stage > 0:
        # stages differ in level and resolution, so their scores are not commensurable: the start
        # is scored by the stage that scored the answer. When the answer is the start itself,
        # that score is the answer's (a new render could differ in the last bits: OpenVINO
        # splits a batch of one otherwise than the pool's, and a tie would look like a win)
        is_start = np.array_equal(rot, init_pose.R) and np.array_equal(center, init_pose.center)
        initial_score = best_score if is_start else float(score(init_pose.R[None], init_pose.t[None])[0])
    renders = 1 + sum(h.renders for h in histories)
    message = {
        "ok": "converged" if converged else "schedule finished",
        "timeout": f"{spent}; returning the best pose so far",
    }[status]
    return RefineResult(
        Pose.from_center(rot, center),
        best_score,
        initial_score,
        status,
        converged,
        message,
        total_steps,
        renders,
        elapsed(),
        histories,
    )
