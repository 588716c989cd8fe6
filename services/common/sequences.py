"""Database sequences: which database images form runs of a traversal, and in what order.

The order comes from, in this preference: the images' timestamps (the VPR name's field 13 or a
CSV ``timestamp`` column, seconds), else the dataset's own order (the file order, which is the
travel order of the VPR datasets). A CSV ``sequence`` column keeps different traversals apart.
A run breaks where consecutive frames are further apart than ``gap_m`` metres or ``gap_s``
seconds (a tunnel without GPS, a stop of the recording), so that no window of L frames spans a
jump. Sequences of length L are windows over one run (:meth:`DatabaseRuns.windows`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.datasets import ImageRecord
from services.common.manifest import SequencesSection

DEFAULT_GAP_M = 100.0  # consecutive frames further apart than this are different runs
DEFAULT_GAP_S = 60.0


@dataclass(frozen=True)
class DatabaseRuns:
    """``order[p]``: the database id at travel position ``p``; ``run[p]``: its run; ``step_m``:
    the median distance between consecutive frames of a run (what one position step means)."""

    order: np.ndarray  # (P,) int64 database ids
    run: np.ndarray  # (P,) int64 run index per position
    source: str  # "timestamp" | "file-order"
    step_m: float

    def __len__(self) -> int:
        return len(self.order)

    @property
    def runs(self) -> int:
        return int(self.run.max()) + 1 if len(self.run) else 0

    def window_valid(self, length: int) -> np.ndarray:
        """(P,) booleans: the window of ``length`` positions ending at ``p`` lies in one run."""
        valid = np.zeros(len(self.order), dtype=bool)
        if length <= len(self.order):
            ends = np.arange(length - 1, len(self.order))
            valid[ends] = self.run[ends] == self.run[ends - length + 1]
        return valid

    def windows(self, length: int) -> np.ndarray:
        """(W, length) database ids of every window of ``length`` consecutive frames of a run,
        in travel order (row ``w`` ends at the ``w``-th valid end position)."""
        ends = np.flatnonzero(self.window_valid(length))
        return self.order[ends[:, None] + np.arange(-length + 1, 1)[None, :]]

    def save(self, path: Path) -> None:
        np.savez(path, order=self.order, run=self.run, source=self.source, step_m=self.step_m)

    @classmethod
    def load(cls, path: Path) -> DatabaseRuns:
        data = np.load(path)
        return cls(data["order"], data["run"], str(data["source"]), float(data["step_m"]))


def database_runs(
    records: list[ImageRecord], gap_m: float = DEFAULT_GAP_M, gap_s: float = DEFAULT_GAP_S
) -> DatabaseRuns:
    """The runs of ``records`` (database id = index in ``records``)."""
    count = len(records)
    stamps = np.array([np.nan if r.timestamp is None else r.timestamp for r in records], dtype=np.float64)
    timed = count > 0 and bool(np.isfinite(stamps).all())
    groups = [r.sequence for r in records]
    # a stable sort: by traversal, then by time (or kept in file order)
    keys = (np.arange(count), *((stamps,) if timed else ()), np.unique(groups, return_inverse=True)[1])
    order = np.lexsort(keys) if count else np.zeros(0, dtype=np.int64)
    east = np.array([r.east for r in records])[order]
    north = np.array([r.north for r in records])[order]
    zone = np.array([r.zone for r in records])[order]
    step = np.hypot(np.diff(east), np.diff(north))
    traversal = np.array(groups, dtype=object)[order]
    breaks = (step > gap_m) | (np.diff(zone) != 0) | (traversal[1:] != traversal[:-1])
    if timed:
        breaks |= np.diff(stamps[order]) > gap_s
    run = np.concatenate([[0], np.cumsum(breaks)]).astype(np.int64) if count else np.zeros(0, dtype=np.int64)
    within = step[~breaks]
    return DatabaseRuns(
        order.astype(np.int64),
        run,
        "timestamp" if timed else "file-order",
        float(np.median(within)) if len(within) else 0.0,
    )


def write_runs(directory: Path, records: list[ImageRecord]) -> dict:
    """Write the database's runs into a map being built; returns the manifest section."""
    runs = database_runs(records)
    runs.save(directory / SequencesSection.RUNS_FILE)
    return {
        "source": runs.source,
        "runs": runs.runs,
        "step_m": runs.step_m,
        "gap_m": DEFAULT_GAP_M,
        "gap_s": DEFAULT_GAP_S,
    }
