"""A tracking filter for a stream of frames: an HMM over the database's travel positions and
the camera's velocity along them.

The state is "the camera is at database position p, moving v positions per frame" (positions:
:class:`DatabaseRuns`, the map's frames in travel order, runs kept apart; v from
``-max_steps`` to ``max_steps``, negative against the database's direction of travel). Each frame:

1. *predict*: every state moves by its velocity, with a jitter of one position; the velocity
   changes by one with probability ``velocity_change``. A fraction ``kidnap`` of the belief is
   spread over the whole map every frame, so a robot carried elsewhere (the "kidnapped robot")
   is found again when the evidence says so.
2. *update*: the frame's retrieval candidates (database id, cosine similarity) are evidence on
   the position: ``exp((s - s_floor) / temperature)`` at a candidate's position, 1 elsewhere
   (everything not retrieved scored at most the last candidate's ``s_floor``). Odometry (the
   distance travelled since the last frame, metres), when the client sends it, is evidence on
   the speed: a normal around it with a spread of ``odometry_spread`` of it (at least half a
   step); the speeds believed widen to hold the fastest odometry sent.

The answer is the position with the most belief within ``radius_m`` (25 m) around it; its
confidence is that belief (the filter's probability that the answer is right); its accuracy the
smallest radius around it that holds that same belief (so the two describe one claim, as every
other answer's do), plus half a step (the truth lies between database positions).
``relocalized`` is set when the answer jumps further than the motion explains (more than
``relocalize_m`` beyond the odometry).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.sequences import DatabaseRuns


@dataclass(frozen=True)
class TrackerConfig:
    # measured on the corridor with the default model (docs/sequences.md): a cooler temperature
    # trusts single frames too much, a hotter one re-localizes late after a jump
    temperature: float = 0.01  # cosine similarity -> log-likelihood scale
    kidnap: float = 0.02  # belief spread over the whole map per frame
    max_steps: int = 3  # fastest motion believed until odometry says faster: database positions per frame
    velocity_change: float = 0.05
    jitter: float = 0.1  # probability of one position more or less than the velocity says
    odometry_spread: float = 0.25
    radius_m: float = 25.0
    relocalize_m: float = 75.0


@dataclass(frozen=True)
class TrackEstimate:
    image_id: int  # the database image at the answer's position
    position: int
    confidence: float
    accuracy_m: float
    relocalized: bool
    frames: int  # frames the filter has seen


class Tracker:
    def __init__(
        self, runs: DatabaseRuns, east: np.ndarray, north: np.ndarray, config: TrackerConfig = TrackerConfig()
    ):
        if len(runs) == 0:
            raise ValueError("a tracker needs a map with at least one database frame")
        self.runs = runs
        self.config = config
        self.east = np.asarray(east, dtype=np.float64)[runs.order]
        self.north = np.asarray(north, dtype=np.float64)[runs.order]
        self.position_of = np.empty(len(runs.order), dtype=np.int64)
        self.position_of[runs.order] = np.arange(len(runs.order))
        self.step_m = runs.step_m if runs.step_m > 0 else config.radius_m
        self.velocities = np.arange(-config.max_steps, config.max_steps + 1)
        self.belief = np.full((len(self.velocities), len(runs)), 1.0 / (len(self.velocities) * len(runs)))
        self.frames = 0
        self.last: TrackEstimate | None = None

    def _shift(self, row: np.ndarray, s: int) -> np.ndarray:
        """``row`` moved ``s`` positions along its runs (what would leave a run is dropped)."""
        n = len(row)
        out = np.zeros_like(row)
        if abs(s) >= n:
            return out
        src = slice(max(0, -s), n - max(0, s))
        dst = slice(max(0, s), n - max(0, -s))
        out[dst] = np.where(self.runs.run[src] == self.runs.run[dst], row[src], 0.0)
        return out

    def predict(self) -> None:
        c = self.config
        b = self.belief
        # the velocity changes by one with probability velocity_change (reflected at the ends)
        up = np.vstack([b[1:], b[-1:]])
        down = np.vstack([b[:1], b[:-1]])
        b = (1 - c.velocity_change) * b + c.velocity_change / 2 * (up + down)
        moved = np.empty_like(b)
        for i, v in enumerate(self.velocities.tolist()):
            moved[i] = (1 - 2 * c.jitter) * self._shift(b[i], v) + c.jitter * (
                self._shift(b[i], v - 1) + self._shift(b[i], v + 1)
            )
        total = moved.sum()
        moved = moved / total if total > 0 else np.full(b.shape, 1.0 / b.size)
        self.belief = (1.0 - c.kidnap) * moved + c.kidnap / b.size

    def _widen(self, odometry_m: float) -> None:
        """Believe speeds up to the odometry's: a robot going 5 positions a frame, past
        ``max_steps``, had every state contradicted, the odometry thrown away and the track left
        behind. The new speeds start with the position belief shared as the others'."""
        steps = int(math.ceil(odometry_m / self.step_m)) + 1
        if steps <= self.velocities.max():
            return
        grown = np.arange(-steps, steps + 1)
        belief = np.empty((len(grown), self.belief.shape[1]))
        belief[:] = self.belief.sum(axis=0) / len(self.velocities)
        belief[steps - self.velocities.max() : steps + self.velocities.max() + 1] = self.belief
        self.velocities, self.belief = grown, belief / belief.sum()

    def update(self, candidate_ids, similarities, odometry_m: float | None = None) -> None:
        ids = np.asarray(candidate_ids, dtype=np.int64)
        sims = np.asarray(similarities, dtype=np.float64)
        if not np.isfinite(sims).all():
            raise ValueError("candidate similarities must be finite")
        if odometry_m is not None:
            self._widen(odometry_m)
        log_like = np.zeros((len(self.velocities), self.belief.shape[1]))
        if len(ids):  # a frame without candidates: the prediction stands
            position = np.zeros(self.belief.shape[1])
            np.maximum.at(position, self.position_of[ids], (sims - sims.min()) / self.config.temperature)
            log_like += position[None, :]
        if odometry_m is not None:
            spread = max(self.step_m / 2, self.config.odometry_spread * odometry_m)
            speed = np.abs(self.velocities) * self.step_m
            log_like += (-0.5 * ((speed - odometry_m) / spread) ** 2)[:, None]
        posterior = self.belief * np.exp(log_like - log_like.max())
        total = posterior.sum()
        self.belief = posterior / total if total > 0 else self.belief

    def _mass_within(self, position_belief: np.ndarray, radius_m: float) -> np.ndarray:
        """Belief within ``radius_m`` of each position (along its run, by metric distance)."""
        k = max(0, int(radius_m // self.step_m) + 1)
        n = len(position_belief)
        out = np.zeros(n)
        for s in range(-k, k + 1):
            src = slice(max(0, s), n - max(0, -s))
            dst = slice(max(0, -s), n - max(0, s))
            near = np.hypot(self.east[src] - self.east[dst], self.north[src] - self.north[dst]) <= radius_m
            out[dst] += np.where(near & (self.runs.run[src] == self.runs.run[dst]), position_belief[src], 0.0)
        return out

    def estimate(self, moved_m: float = 0.0) -> TrackEstimate:
        """``moved_m``: how far odometry says the camera went since the last answer."""
        belief = self.belief.sum(axis=0)
        mass = self._mass_within(belief, self.config.radius_m)
        position = int(np.argmax(mass))
        confidence = float(min(1.0, mass[position]))
        # the radius holding the belief the confidence states, measured as _mass_within measures
        # (along the answer's run): it held 68 % while the confidence stated the 25 m mass
        distance = np.where(
            self.runs.run == self.runs.run[position],
            np.hypot(self.east - self.east[position], self.north - self.north[position]),
            np.inf,
        )
        order = np.argsort(distance, kind="stable")
        held = np.cumsum(belief[order])
        reached = min(int(np.searchsorted(held, confidence * (1 - 1e-9))), len(order) - 1)
        # the belief sits on database positions and the truth between them: half a step more
        # (at exactly the farthest position's distance, a camera stopped past it was outside)
        accuracy = float(min(distance[order][reached], self.config.radius_m)) + self.step_m / 2
        jumped = self.last is not None and bool(
            np.hypot(
                self.east[position] - self.east[self.last.position],
                self.north[position] - self.north[self.last.position],
            )
            > self.config.relocalize_m + moved_m
        )
        return TrackEstimate(
            int(self.runs.order[position]),
            position,
            confidence,
            accuracy,
            jumped,
            self.frames,
        )

    def step(self, candidate_ids, similarities, odometry_m: float | None = None) -> TrackEstimate:
        """One frame: predict (not before the first), update, answer."""
        if self.frames:
            self.predict()
        self.update(candidate_ids, similarities, odometry_m if self.frames else None)
        self.frames += 1
        self.last = self.estimate(odometry_m or 0.0)
        return self.last
