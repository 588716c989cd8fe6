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
    assert STEP_M / 2 <= estimate.accuracy_m <= 25.0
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
