"""Micro-batching: concurrent single-image requests of one network share one forward.

The first caller with a given input shape opens a batch and waits up to ``window_s`` for
others of the same shape (or until ``max_batch`` have joined); it then runs the forward for
all of them and hands each caller its own row. No thread of its own: the opener does the
work, the others wait for their row. A batch whose forward fails is run again one image at a
time, so one bad input fails only its own caller.

A caller that finds nobody else in the batcher does not wait: with one client the window
would only add to every request's latency, and the joiners it waits for come under
concurrency, when other callers are already in flight.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future

import numpy as np
import torch


class _Batch:
    def __init__(self):
        self.tensors: list[torch.Tensor] = []
        self.futures: list[Future] = []
        self.full = threading.Event()


class MicroBatcher:
    def __init__(self, forward: Callable[[torch.Tensor], np.ndarray], max_batch: int = 8, window_s: float = 0.002):
        if max_batch < 1 or window_s < 0:
            raise ValueError(f"max_batch must be >= 1 and window_s >= 0, got {max_batch}, {window_s}")
        self.forward = forward
        self.max_batch = max_batch
        self.window_s = window_s
        self._lock = threading.Lock()
        self._open: dict[tuple[int, ...], _Batch] = {}  # input shape -> the batch still taking joiners
        self._callers = 0  # callers inside __call__: waiting to join, running a forward, or for their row
        self.batch_sizes: list[int] = []  # every forward's size, for the benchmarks and tests

    def __call__(self, tensor: torch.Tensor) -> np.ndarray:
        """``(3, H, W)`` -> this image's ``(D,)`` output."""
        shape = tuple(tensor.shape)
        future: Future = Future()
        with self._lock:
            self._callers += 1
            window_s = self.window_s if self._callers > 1 else 0.0
            batch = self._open.get(shape)
            opener = batch is None
            if opener:
                batch = self._open[shape] = _Batch()
            batch.tensors.append(tensor)
            batch.futures.append(future)
            if len(batch.tensors) >= self.max_batch:
                del self._open[shape]  # the next caller opens a new one
                batch.full.set()
        try:
            if opener:
                batch.full.wait(window_s)
                with self._lock:
                    if self._open.get(shape) is batch:
                        del self._open[shape]
                self._run(batch)
            return future.result()
        finally:
            with self._lock:
                self._callers -= 1

    def _run(self, batch: _Batch) -> None:
        self.batch_sizes.append(len(batch.tensors))
        try:
            rows = self.forward(torch.stack(batch.tensors))
        except Exception as exc:  # noqa: BLE001 - handed to the callers, raised there
            if len(batch.tensors) == 1:
                batch.futures[0].set_exception(exc)
            else:  # which image failed: each alone, so the others still get theirs
                for tensor, future in zip(batch.tensors, batch.futures):
                    self._run_one(tensor, future)
            return
        for row, future in zip(rows, batch.futures):
            future.set_result(row)

    def _run_one(self, tensor: torch.Tensor, future: Future) -> None:
        try:
            future.set_result(self.forward(tensor[None])[0])
        except Exception as exc:  # noqa: BLE001 - handed to its own caller, raised there
            future.set_exception(exc)
