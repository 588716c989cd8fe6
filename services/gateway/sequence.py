"""Sequences of frames from one client (a gRPC ``LocalizeSequence`` stream, a REST
``POST /localize/sequence`` request or session): the rules a frame must follow, and what is
answered beside each frame's own cascade answer.

* the **track**: a :class:`services.sequence.tracker.Tracker` (an HMM over the map's database
  positions in travel order) fed with each frame's retrieval candidates and the client's
  odometry; per frame a location with an accuracy and a confidence, and ``relocalized`` when the
  track jumped further than the motion explains (the kidnapped robot found again). It needs the
  map's database runs (``manifest.sequences``); a map built before them gets no track and says so.
* the **fused** location: late fusion of the single-frame answers (:class:`SequenceFusion`).

A frame's ``index`` must increase, its timestamp (when sent) must not go back, odometry must be
finite and at most ``MAX_ODOMETRY_M``, and a sequence holds at most ``Settings.max_sequence_frames``.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from services.common.errors import InvalidSequence, SequenceTooLong
from services.common.geo import haversine_m, latlon_to_utm
from services.common.georegistration import ecef_to_geodetic, geodetic_to_ecef
from services.common.manifest import DEFAULT_RADIUS_M
from services.common.registry import MapRegistry
from services.common.sequences import DatabaseRuns
from services.contracts.options import MAX_ODOMETRY_M
from services.contracts.stages import FUSED_STAGE, TRACK_STAGE
from services.sequence.tracker import Tracker, TrackerConfig


@dataclass
class FusedLocation:
    lat: float
    lon: float
    accuracy_m: float
    confidence: float
    frames: int


class SequenceFusion:
    """Late fusion over the most recent frames: when the last ``window`` answers (at least 2)
    all lie within ``agreement_m`` of the latest one, their confidence-weighted mean position
    (averaged in Earth-centred coordinates: longitudes either side of the antimeridian average
    to it, not to the other side of the Earth).

    Its accuracy is a radius that holds every agreeing answer's own: the largest of each one's
    accuracy plus its distance from the mean (the triangle inequality; the frames see nearly
    the same place, so their errors are not independent and averaging does not earn a tighter
    radius, and a moving camera leaves the mean behind the latest frame: taking the worst
    accuracy alone said 1 cm for a mean 10 m from every frame). Its confidence is their mean."""

    def __init__(self, window: int = 5, agreement_m: float = DEFAULT_RADIUS_M):
        self.agreement_m = agreement_m
        self.history: deque[dict] = deque(maxlen=window)

    def add(self, location: dict | None) -> FusedLocation | None:
        if location is None:
            self.history.clear()  # a frame without an answer breaks the run of agreeing frames
            return None
        self.history.append(location)
        latest = self.history[-1]
        agreeing = []
        for loc in reversed(self.history):  # the run of consecutive frames that agree with the latest
            if haversine_m(latest["lat"], latest["lon"], loc["lat"], loc["lon"]) > self.agreement_m:
                break
            agreeing.append(loc)
        if len(agreeing) < 2:
            return None
        weights = np.asarray([max(loc["confidence"], 1e-3) for loc in agreeing])
        points = geodetic_to_ecef([loc["lat"] for loc in agreeing], [loc["lon"] for loc in agreeing], 0.0)
        lat, lon, _ = ecef_to_geodetic(np.average(points, axis=0, weights=weights))[0]
        accuracy = max(loc["accuracy_m"] + float(haversine_m(lat, lon, loc["lat"], loc["lon"])) for loc in agreeing)
        return FusedLocation(
            float(lat), float(lon), accuracy, float(np.mean([loc["confidence"] for loc in agreeing])), len(agreeing)
        )

    def location(self, fused: FusedLocation) -> dict:
        return {
            "lat": fused.lat,
            "lon": fused.lon,
            "utm": latlon_to_utm(fused.lat, fused.lon).to_dict(),
            "accuracy_m": fused.accuracy_m,
            "confidence": fused.confidence,
            "stage": FUSED_STAGE,
            "frames": fused.frames,
        }


class TrackMaps:
    """Per map version, what a tracker needs from the map (its runs and coordinates), loaded
    once and shared by every stream on that version."""

    def __init__(self, registry: MapRegistry):
        self.registry = registry
        self._lock = threading.Lock()
        self._maps: dict[tuple[str, str], tuple | None] = {}

    def tracker(self, name: str, version: str) -> Tracker | None:
        key = (name, version)
        with self._lock:
            if key not in self._maps:
                # a republished map's older versions: their streams restart on the new one (add)
                for old in [k for k in self._maps if k[0] == name]:
                    del self._maps[old]
                artifact = self.registry.get(name, version)
                section = artifact.manifest.sequences
                if section is None:
                    self._maps[key] = None
                else:
                    runs = DatabaseRuns.load(artifact.path(section.RUNS_FILE))
                    table = artifact.images
                    radius = artifact.manifest.retrieval_radius_m
                    self._maps[key] = (runs, table, TrackerConfig(radius_m=radius, relocalize_m=3 * radius))
            loaded = self._maps[key]
        if loaded is None:
            return None
        runs, table, config = loaded
        return Tracker(runs, table.east, table.north, config)


def _finite(name: str, value: float | None) -> float | None:
    if value is not None and not math.isfinite(value):
        raise InvalidSequence(f"{name} must be a finite number, got {value}")
    return value


class SequenceSession:
    """One client's sequence: checks each frame's order and odometry, keeps the track."""

    def __init__(self, maps: TrackMaps, max_frames: int):
        self.maps = maps
        self.max_frames = max_frames
        self.frames = 0
        self.last_index: int | None = None
        self.last_time: float | None = None
        self.fusion = SequenceFusion()
        self.tracker: Tracker | None = None
        self.tracked_map: tuple[str, str] | None = None

    def check(self, index: int, timestamp_s: float | None, odometry_m: float | None) -> float | None:
        """Before a frame is localized: refuse it if it breaks the sequence's rules; returns the
        time since the previous frame (seconds) when both carry timestamps."""
        if self.frames >= self.max_frames:
            raise SequenceTooLong(
                f"a sequence holds at most {self.max_frames} frames; start a new one", limit=self.max_frames
            )
        if self.last_index is not None and index <= self.last_index:
            raise InvalidSequence(
                f"frame index {index} came after {self.last_index}: frames must be sent in order, "
                "each with a larger index"
            )
        _finite("timestamp_s", timestamp_s)
        _finite("odometry distance", odometry_m)
        if odometry_m is not None and not 0 <= odometry_m <= MAX_ODOMETRY_M:
            raise InvalidSequence(
                f"odometry distance {odometry_m} m is outside [0, {MAX_ODOMETRY_M:g}] m between two frames"
            )
        if timestamp_s is not None and self.last_time is not None and timestamp_s < self.last_time:
            raise InvalidSequence(f"timestamp {timestamp_s} s is before the previous frame's {self.last_time} s")
        return timestamp_s - self.last_time if timestamp_s is not None and self.last_time is not None else None

    def check_frames(self, indices, timestamps_s, odometry_m) -> None:
        """:meth:`check` for several frames at once, before any is localized (a REST request's):
        one the rules refuse fails them all, before the first one's work, and leaves the
        session as it was."""
        if self.frames + len(indices) > self.max_frames:
            raise SequenceTooLong(
                f"these {len(indices)} frames after the sequence's {self.frames} would make "
                f"{self.frames + len(indices)}; a sequence holds at most {self.max_frames} frames: start a new one",
                limit=self.max_frames,
            )
        saved = self.frames, self.last_index, self.last_time
        try:
            for index, timestamp, odometry in zip(indices, timestamps_s, odometry_m, strict=True):
                self.check(index, timestamp, odometry)
                self._advance(index, timestamp)
        finally:
            self.frames, self.last_index, self.last_time = saved

    def _advance(self, index: int, timestamp_s: float | None) -> None:
        """The sequence after a frame that passed :meth:`check`."""
        self.frames += 1
        self.last_index = index
        if timestamp_s is not None:
            self.last_time = timestamp_s

    def add(self, body: dict, index: int, timestamp_s: float | None = None, odometry_m: float | None = None) -> dict:
        """The frame's answer (``app.to_response``'s body) into the sequence; returns
        ``{"track": location | None, "track_reason": str, "fused": location | None}``."""
        self.check(index, timestamp_s, odometry_m)
        self._advance(index, timestamp_s)
        map_key = (body["map"]["name"], body["map"]["version"])
        restarted = ""
        if map_key != self.tracked_map:  # the first frame, or the map was republished mid-sequence
            if self.tracked_map is not None:
                # another map's positions and ids: nothing of the belief or the fused frames carries over
                restarted = (
                    f"map {self.tracked_map[0]}/{self.tracked_map[1]} was replaced by {map_key[0]}/{map_key[1]}: "
                    "the track and the fusion started again from this frame"
                )
                self.fusion = SequenceFusion()
            self.tracker = self.maps.tracker(*map_key)
            self.tracked_map = map_key
        fused = self.fusion.add(body["location"])
        out = {"fused": self.fusion.location(fused) if fused else None, "track": None, "track_reason": restarted}
        if self.tracker is None:
            out["track_reason"] = (
                f"map {map_key[0]}/{map_key[1]} has no database sequences (built before vloc knew them); "
                "rebuild it with vloc build to get a track"
            )
            return out
        ids = [c["image_id"] for c in body["candidates"]]
        scores = [c["score"] for c in body["candidates"]]
        estimate = self.tracker.step(ids, scores, odometry_m)
        table = self.maps.registry.get(*map_key).images
        i = estimate.image_id
        out["track"] = {
            "lat": float(table.lat[i]),
            "lon": float(table.lon[i]),
            "utm": {
                "east": float(table.east[i]),
                "north": float(table.north[i]),
                "zone": int(table.zone[i]),
                "letter": table.letter[i],
            },
            "accuracy_m": estimate.accuracy_m,
            "confidence": estimate.confidence,
            "stage": TRACK_STAGE,
            "image_id": i,
            "relocalized": estimate.relocalized or bool(restarted),
            "frames": estimate.frames,
        }
        return out
