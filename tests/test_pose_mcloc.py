"""MCLoc refinement on real meshes: a ground-truth view with changed appearance, refined from
controlled initial errors."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from PIL import Image, ImageFilter

from services.common.errors import InvalidInput, InvalidOption
from services.common.geometry import Camera, Pose, pose_errors
from services.pose.mcloc import PRESETS, Stage, refine
from services.pose.render import load_scene

# a two-stage schedule small enough for behaviour tests (not accuracy)
TINY = dataclasses.replace(
    PRESETS["cpu"],
    name="tiny",
    stages=(Stage(4, 6, 2, "s16", (1.0, 1.0, 0.1), 5.0, 96), Stage(3, 4, 1, "s8", (0.3, 0.3, 0.03), 2.0, 96)),
)


def change_appearance(rgb: np.ndarray, seed: int = 0) -> np.ndarray:
    """What a real query differs in: exposure, white balance, sensor noise, focus."""
    rng = np.random.default_rng(seed)
    image = rgb.astype(np.float64) * 1.2 * np.array([1.0, 0.92, 0.8]) + 12.0
    image += rng.normal(0.0, 8.0, image.shape)
    image = Image.fromarray(np.clip(image, 0, 255).astype(np.uint8))
    return np.asarray(image.filter(ImageFilter.GaussianBlur(1.0)))


@pytest.fixture(scope="module")
def cow_setup(shared_data):
    scene = load_scene(shared_data / "meshes" / "cow" / "cow.obj", up=(0, 1, 0))
    camera = Camera.pinhole(320, 240, 300.0)
    distance = 0.6 * scene.extent
    direction = np.array([0.5, 0.4, 1.0]) / np.linalg.norm([0.5, 0.4, 1.0])
    truth = Pose.look_at(scene.origin + direction * distance, scene.origin, scene.up)
    query = change_appearance(scene.render(camera, truth).color[0])
    return scene, camera, truth, query, distance


@pytest.mark.slow
def test_cow_refines_from_10_and_25_percent_and_5_and_10_degrees(cow_setup):
    scene, camera, truth, query, distance = cow_setup
    errors = []
    for index, (fraction, degrees) in enumerate([(0.10, 5.0), (0.10, 10.0), (0.25, 5.0), (0.25, 10.0)]):
        init = truth.offset(np.random.default_rng(100 + index), fraction * distance, degrees)
        # an object seen from all sides has no preferred vertical: isotropic translation noise
        result = refine(query, camera, init, scene, preset="cpu", seed=index, scale=distance / 10, vertical_ratio=1.0)
        assert result.status == "ok"
        # every case ends nearer the truth than it started, in both translation and rotation, and
        # scores better than its start where both are scored (the last stage)
        translation, rotation = pose_errors(result.pose, truth)
        start_translation, start_rotation = pose_errors(init, truth)
        assert translation < start_translation and rotation < start_rotation, (index, translation, rotation)
        assert result.score < result.initial_score, (index, result.score, result.initial_score)
        errors.append((translation / distance, rotation))
    median_translation, median_rotation = np.median(errors, axis=0)
    assert median_translation < 0.02, errors
    assert median_rotation < 2.0, errors


def test_same_seed_same_pose_and_other_seed_other_pose(cow_setup):
    scene, camera, truth, query, distance = cow_setup
    init = truth.offset(np.random.default_rng(1), 0.1 * distance, 5.0)
    kwargs = dict(preset=TINY, scale=distance / 10, vertical_ratio=1.0)
    first = refine(query, camera, init, scene, seed=3, **kwargs)
    again = refine(query, camera, init, scene, seed=3, **kwargs)
    other = refine(query, camera, init, scene, seed=4, **kwargs)
    assert first.pose == again.pose and first.score == again.score
    assert other.pose != first.pose
    assert first.renders == 1 + sum(h.renders for h in first.stages)
    assert [h.level for h in first.stages] == ["s16", "s8"]
    # elitism: within a stage the best score never gets worse
    for history in first.stages:
        assert all(b <= a for a, b in zip(history.best_scores, history.best_scores[1:]))


def test_the_start_is_scored_where_the_answer_is(cow_setup):
    """``score <= initial_score`` must mean the refinement improved on its start, so both are the
    last stage's; the first stage scores the start at another level, on another scale."""
    scene, camera, truth, query, distance = cow_setup
    init = truth.offset(np.random.default_rng(1), 0.1 * distance, 5.0)

    def start_scored_by(stage: Stage) -> float:  # a stage of no steps only scores its pool, the start
        alone = dataclasses.replace(TINY, stages=(dataclasses.replace(stage, steps=0),))
        return refine(query, camera, init, scene, preset=alone, scale=distance / 10).score

    result = refine(query, camera, init, scene, preset=TINY, seed=0, scale=distance / 10, vertical_ratio=1.0)
    assert result.initial_score == pytest.approx(start_scored_by(TINY.stages[-1]), rel=1e-6)
    assert result.stages[0].start_score == pytest.approx(start_scored_by(TINY.stages[0]), rel=1e-6)
    assert abs(result.initial_score - result.stages[0].start_score) > 0.01


def test_a_spent_budget_returns_the_best_pose_so_far_with_status_timeout(cow_setup):
    scene, camera, truth, query, distance = cow_setup
    init = truth.offset(np.random.default_rng(1), 0.1 * distance, 5.0)
    result = refine(query, camera, init, scene, preset="cpu", budget_s=0.3, scale=distance / 10)
    assert result.status == "timeout" and not result.converged
    assert result.steps < sum(s.steps for s in PRESETS["cpu"].stages)
    assert result.stages[-1].ended_by == "timeout"


class LeavingAfter:
    """``scene``, whose caller goes away (``gone`` set) once ``renders`` renders were made."""

    def __init__(self, scene, renders: int):
        self.scene, self.renders, self.made, self.gone = scene, renders, 0, threading.Event()

    def render(self, *args, **kwargs):
        self.made += 1
        if self.made == self.renders:
            self.gone.set()
        return self.scene.render(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.scene, name)


def test_a_caller_gone_stops_the_refinement_before_its_next_step(cow_setup):
    """Nobody waits for the pose any more (the request was cancelled, its connection closed):
    MCLoc takes no further step, whatever budget is left, and says why."""
    scene, camera, truth, query, distance = cow_setup
    init = truth.offset(np.random.default_rng(1), 0.1 * distance, 5.0)
    schedule = sum(s.steps for s in PRESETS["cpu"].stages)
    # gone during the first stage: the coverage render, the start's scoring, one step
    leaving = LeavingAfter(scene, renders=3)
    result = refine(
        query, camera, init, leaving, preset="cpu", budget_s=600, scale=distance / 10, cancelled=leaving.gone
    )
    assert result.status == "timeout" and not result.converged
    assert result.steps == 1 and schedule == 42, (result.steps, schedule)
    assert result.message == "the caller went away; returning the best pose so far"
    assert result.stages[0].ended_by == "timeout" and len(result.stages) == 1
    assert np.isfinite(result.score) and result.score <= result.initial_score
    # gone before it started: not one step, no pose but the start
    gone = threading.Event()
    gone.set()
    result = refine(query, camera, init, scene, preset="cpu", budget_s=600, scale=distance / 10, cancelled=gone)
    assert result.status == "timeout" and result.steps == 0 and not np.isfinite(result.score)
    assert result.message == "the caller went away before the first step"
    # an event nobody sets changes nothing: the same pose as without one
    kept = refine(query, camera, init, scene, preset=TINY, scale=distance / 10, cancelled=threading.Event())
    plain = refine(query, camera, init, scene, preset=TINY, scale=distance / 10)
    assert kept.status == plain.status == "ok" and kept.steps == plain.steps
    np.testing.assert_array_equal(kept.pose.qvec, plain.pose.qvec)
    np.testing.assert_array_equal(kept.pose.tvec, plain.pose.tvec)


def test_an_initial_pose_that_sees_nothing_fails_honestly(cow_setup):
    scene, camera, truth, query, _ = cow_setup
    looking_away = truth.moved(np.zeros(3), np.diag([-1.0, 1.0, -1.0]))  # turned by 180 degrees
    result = refine(query, camera, looking_away, scene, preset=TINY)
    assert result.status == "failed" and "not visible" in result.message
    assert result.pose == looking_away


def test_invalid_requests_are_rejected(cow_setup):
    scene, camera, truth, query, _ = cow_setup
    with pytest.raises(InvalidOption, match="cpu"):
        refine(query, camera, truth, scene, preset="fastest")
    with pytest.raises(InvalidInput, match="aspect"):
        refine(query[:, :200], camera, truth, scene, preset=TINY)
    with pytest.raises(InvalidInput, match="uint8"):
        refine(query.astype(np.float32), camera, truth, scene, preset=TINY)


def test_cambridge_preset_is_the_published_schedule():
    cambridge = PRESETS["cambridge"]
    assert cambridge.beams == 2 and cambridge.backbone == "resnet18" and cambridge.restart_every == 20
    published = [
        (40, 52, 2, "layer3", (1.2, 1.2, 0.1), 10.0, 320),
        (30, 40, 2, "layer2", (0.4, 0.4, 0.04), 4.0, 320),
        (60, 32, 1, "layer2", (0.15, 0.15, 0.02), 1.5, 480),
    ]
    assert [dataclasses.astuple(s)[:7] for s in cambridge.stages] == published
    assert all(s.settle_steps == 0 for s in cambridge.stages)  # the thesis stops on patience only


def test_a_stage_ends_once_its_best_pose_stops_moving(cow_setup):
    scene, camera, truth, query, distance = cow_setup
    init = truth.offset(np.random.default_rng(1), 0.1 * distance, 5.0)

    def ran(settle_fraction):
        last = Stage(8, 4, 1, "s8", (0.3, 0.3, 0.03), 2.0, 96, settle_steps=2, settle_fraction=settle_fraction)
        preset = dataclasses.replace(TINY, stages=(TINY.stages[0], last), patience=100)
        return refine(query, camera, init, scene, preset=preset, seed=0, scale=distance / 10, vertical_ratio=1.0)

    # any move counts as standing still: the stage stops as soon as it has two steps to compare
    still = ran(settle_fraction=1e9)
    assert (still.stages[-1].steps, still.stages[-1].ended_by) == (2, "settled")
    assert still.converged and still.status == "ok"
    # no move is small enough: the stage runs its schedule
    moving = ran(settle_fraction=0.0)
    assert (moving.stages[-1].steps, moving.stages[-1].ended_by) == (8, "schedule")
    assert not moving.converged
    # the first stage (no settle test) is the same run in both
    assert still.stages[0].best_scores == moving.stages[0].best_scores


def test_a_schedule_key_names_what_shapes_the_scores_and_nothing_else():
    """A map's refine calibration is kept with the key of the schedule it was fit on: the same
    schedule under another name or description keeps it, one stage's resolution changes it."""
    cpu = PRESETS["cpu"]
    renamed = dataclasses.replace(cpu, name="mine", description="the same schedule")
    smaller = dataclasses.replace(cpu, stages=(*cpu.stages[:-1], dataclasses.replace(cpu.stages[-1], resolution=160)))
    assert renamed.schedule_key == cpu.schedule_key
    assert len({cpu.schedule_key, smaller.schedule_key, PRESETS["cpu-near"].schedule_key}) == 3


def test_the_bf16_preset_is_the_cpu_schedule_with_bf16_finer_stages_and_says_where_it_cannot_run(cpu_without_bf16):
    from services.pose.mcloc import check_preset_runs_here

    cpu, bf16 = PRESETS["cpu"], PRESETS["cpu-bf16"]
    assert [s.feature_precision for s in bf16.stages] == ["int8", "bf16", "bf16"]
    as_f32 = [dataclasses.replace(s, feature_precision=c.feature_precision) for s, c in zip(bf16.stages, cpu.stages)]
    assert tuple(as_f32) == cpu.stages and bf16.schedule_key != cpu.schedule_key  # its scores differ
    assert check_preset_runs_here("cpu") is cpu
    with pytest.raises(InvalidOption, match="bf16 features need a CPU that computes bf16 natively"):
        check_preset_runs_here("cpu-bf16")
