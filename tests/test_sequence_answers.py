"""What a sequence's per-frame answers promise: the track's confidence is the probability of
being within the accuracy it states, and the fused location's radius holds every answer it
fuses, a moving camera's included."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.geo import haversine_m
from services.common.georegistration import GeoRegistration
from services.common.sequences import DatabaseRuns
from services.gateway.sequence import SequenceFusion
from services.sequence.tracker import Tracker

STEP_M = 10.0


def test_the_tracks_confidence_is_its_belief_within_the_accuracy_it_states():
    """A 100-frame line (10 m apart, as the corridor) and a sharp retrieval around the truth:
    the answer's radius used to hold 68 % of the belief (5 m) while its confidence (0.999) was
    the belief within 25 m."""
    n = 100
    east = np.arange(n) * STEP_M
    tracker = Tracker(DatabaseRuns(np.arange(n), np.zeros(n, np.int64), "file-order", STEP_M), east, np.zeros(n))
    for frame in range(10):
        ids = np.arange(max(0, frame - 2), min(n, frame + 3))
        estimate = tracker.step(ids, 0.8 - 0.01 * np.abs(ids - frame), STEP_M)
    assert estimate.image_id == 9
    belief = tracker.belief.sum(axis=0)  # over velocities, per position (here: per image)
    within = belief[np.abs(east - east[estimate.position]) <= estimate.accuracy_m].sum()
    assert within >= estimate.confidence - 1e-9
    assert STEP_M / 2 <= estimate.accuracy_m <= 25.0 + STEP_M / 2
    assert estimate.accuracy_m > 5.0 and estimate.confidence > 0.99  # what the 68 % radius understated


def test_the_fused_radius_holds_each_frame_of_a_moving_camera():
    """Each frame refined to 1 cm, the camera 10 m on per frame: the mean of three lies 10 m
    from the oldest and the latest, and said 1 cm."""
    geo = GeoRegistration(59.33, 18.06)
    fusion = SequenceFusion()
    for frame in range(3):
        lat, lon, _ = geo.to_latlon([[STEP_M * frame, 0.0, 0.0]])[0]
        fused = fusion.add({"lat": lat, "lon": lon, "accuracy_m": 0.01, "confidence": 0.95})
    assert fused.frames == 3
    to_latest = float(haversine_m(fused.lat, fused.lon, lat, lon))  # a sphere's: within 0.5 % of the 10 m
    assert to_latest == pytest.approx(STEP_M, rel=5e-3)
    assert fused.accuracy_m >= to_latest + 0.01 - 1e-9 and fused.accuracy_m == pytest.approx(to_latest + 0.01)
    assert fused.confidence == pytest.approx(0.95)


def test_answers_either_side_of_the_antimeridian_fuse_on_it():
    fusion = SequenceFusion()
    fusion.add({"lat": -16.8, "lon": 179.99995, "accuracy_m": 2.0, "confidence": 0.9})
    fused = fusion.add({"lat": -16.8, "lon": -179.99995, "accuracy_m": 2.0, "confidence": 0.9})
    # a mean of the degrees is 0.0, on the Greenwich meridian
    assert abs(abs(fused.lon) - 180.0) < 1e-6 and fused.accuracy_m < 2.0 + 6.0


def line_tracker(n: int = 100) -> Tracker:
    east = np.arange(n) * STEP_M
    return Tracker(DatabaseRuns(np.arange(n), np.zeros(n, np.int64), "file-order", STEP_M), east, np.zeros(n))


def test_a_robot_faster_than_three_positions_a_frame_is_followed_with_its_odometry():
    """Five positions (50 m) a frame: beyond max_steps, every state contradicted the odometry,
    which was thrown away; the track fell behind by 10-20 m a frame (370 m after 23 frames on
    the corridor, within its radius 3 times of 23)."""
    tracker = line_tracker()
    for frame, truth in enumerate(range(0, 100, 5)):
        ids = np.arange(max(0, truth - 2), min(100, truth + 3))
        estimate = tracker.step(ids, 0.8 - 0.01 * np.abs(ids - truth), 5 * STEP_M if frame else None)
        if frame >= 2:
            assert abs(estimate.image_id - truth) <= 1, (frame, truth, estimate.image_id)
    assert tracker.velocities.max() >= 6


def test_kept_rest_sessions_are_bounded_and_an_idle_one_makes_room():
    """1,502 sessions were kept in 0.2 s, each with a track's belief (56 bytes per map image)."""
    import time

    from services.common.admission import Overloaded
    from services.gateway.sequence_api import NEW_SESSION, Sessions

    sessions = Sessions(maps=None, idle_s=0.3, max_frames=10, max_sessions=2)
    kept = [sessions.open(NEW_SESSION)[0] for _ in range(2)]
    with pytest.raises(Overloaded, match="2 sequence sessions are kept, this server's limit"):
        sessions.open(NEW_SESSION)
    assert sessions.open(None)[0] is None  # a request's own sequence is not kept: always served
    time.sleep(0.4)
    assert sessions.open(NEW_SESSION)[0] not in kept


class _Images:
    def __init__(self, n):
        self.east, self.north = np.arange(n) * STEP_M, np.zeros(n)
        self.lat, self.lon = 45.0 + self.east * 1e-5, np.full(n, 9.0)
        self.zone, self.letter = np.full(n, 32), ["T"] * n


class _Maps:
    """TrackMaps' two calls, over a 100-frame line, for any version."""

    def __init__(self):
        from types import SimpleNamespace

        self.registry = SimpleNamespace(get=lambda name, version: SimpleNamespace(images=_Images(100)))

    def tracker(self, name, version):
        return line_tracker()


def _answer(version: str, image_id: int) -> dict:
    return {
        "map": {"name": "line", "version": version},
        "location": {"lat": 45.0, "lon": 9.0, "accuracy_m": 25.0, "confidence": 0.8},
        "candidates": [{"image_id": image_id, "score": 0.8}],
        "stages": [{"stage": "retrieve", "confidence": 0.8}],
    }


def test_a_map_republished_mid_sequence_restarts_the_track_and_says_so():
    """At the new version the track went back to one frame and a low confidence with
    `relocalized` false and no reason: a client could not tell a restart from its robot lost."""
    from services.gateway.sequence import SequenceSession

    session = SequenceSession(_Maps(), max_frames=100)
    for i in range(5):
        out = session.add(_answer("v1", 10 + i), i, odometry_m=STEP_M if i else None)
    assert out["track"]["frames"] == 5 and out["track_reason"] == "" and out["fused"] is not None
    out = session.add(_answer("v2", 15), 5, odometry_m=STEP_M)
    assert out["track"]["frames"] == 1 and out["track"]["relocalized"] is True
    assert (
        out["track_reason"]
        == "map line/v1 was replaced by line/v2: the track and the fusion started again from this frame"
    )
    assert out["fused"] is None  # the fusion too: one frame of the new version
