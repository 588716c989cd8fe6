"""COLMAP's SIFT for a server: in worker processes, so that it does not stop the server's threads.

pycolmap's extractor holds the GIL for the whole extraction, about 150 ms for a 640x480 query on
a 2-core VM (``benchmarks/bench_gil.py``): in a process that serves concurrent queries, every other
Python thread (the HTTP server, the other queries' cascades, health checks) stands still for that
long. Worker processes, one per core and each with an extractor of its own, extract instead: a
query's grayscale pixels go down a pipe (at most 1600 x 1600 bytes), its keypoints and
descriptors come back. The workers are shared by every map of the process, started when the
first map with a SIFT model loads (each imports pycolmap in about a second, beside the server's
own start) and stopped when the process exits or closes their pipe.

They are plain ``python -m services.pose.sift_workers`` processes, not ``multiprocessing``'s:
a spawned ``multiprocessing`` child re-imports the parent's main script, which breaks any
program that embeds vloc without an ``if __name__ == "__main__"`` guard.

A worker that dies (killed, out of memory) fails the extraction it was running with
:class:`StageUnavailable`: the refine stage reports itself failed, the previous answer stands,
and the next extraction starts a new worker in its place.
"""

from __future__ import annotations

import atexit
import logging
import os
import queue
import select
import signal
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from services.common.errors import StageUnavailable
from services.common.threads import usable_cores
from services.pose.pnp import sift_input

log = logging.getLogger("vloc.pose")

# an extraction takes well under a second; a worker silent for this long is stuck, and is replaced
EXTRACTION_TIMEOUT_S = 60.0
DESCRIPTOR_BYTES = 128
_SIZE = struct.Struct("<II")  # request: height, width (then the pixels)
_COUNT = struct.Struct("<i")  # answer: keypoints (then xy float64, descriptors uint8), or -1 and an error
_PROJECT_ROOT = Path(__file__).resolve().parents[2]  # the folder that holds the `services` package


def _read_exactly(stream, size: int) -> bytes:
    data = stream.read(size)
    if len(data) != size:
        raise EOFError(f"the pipe closed after {len(data)} of {size} bytes")
    return data


class _Worker:
    def __init__(self):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_PROJECT_ROOT), env.get("PYTHONPATH")) if p)
        self.process = subprocess.Popen(
            [sys.executable, "-m", "services.pose.sift_workers"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )

    def extract(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        height, width = gray.shape
        self.process.stdin.write(_SIZE.pack(height, width) + gray.tobytes())
        self.process.stdin.flush()
        answer = self.process.stdout
        ready, _, _ = select.select([answer], [], [], EXTRACTION_TIMEOUT_S)
        if not ready:
            raise TimeoutError(f"no answer in {EXTRACTION_TIMEOUT_S:g} s")
        (count,) = _COUNT.unpack(_read_exactly(answer, _COUNT.size))
        if count < 0:
            (length,) = _COUNT.unpack(_read_exactly(answer, _COUNT.size))
            raise RuntimeError(_read_exactly(answer, length).decode())
        xy = np.frombuffer(_read_exactly(answer, count * 16), np.float64).reshape(count, 2)
        descriptors = np.frombuffer(_read_exactly(answer, count * DESCRIPTOR_BYTES), np.uint8)
        return xy, descriptors.reshape(count, DESCRIPTOR_BYTES)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait()
        self.process.stdin.close()
        self.process.stdout.close()


class SiftWorkers:
    """``extract(rgb)``: :func:`services.pose.pnp.extract_sift`'s answer, computed by whichever
    worker is free (a caller waits while all are busy)."""

    def __init__(self, count: int):
        self.count = count
        self._idle: queue.SimpleQueue[_Worker] = queue.SimpleQueue()
        self._all: list[_Worker] = []
        self._lock = threading.Lock()
        for _ in range(count):
            self._add()

    def _add(self) -> None:
        worker = _Worker()
        with self._lock:
            self._all.append(worker)
        self._idle.put(worker)

    def _drop(self, worker: _Worker) -> None:
        with self._lock:
            self._all.remove(worker)
        worker.stop()

    def extract(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gray, scale = sift_input(rgb)
        worker = self._idle.get()
        try:
            xy, descriptors = worker.extract(gray)
        except RuntimeError as exc:  # the worker answered with an error: it is fine, the image was not
            self._idle.put(worker)
            raise StageUnavailable(f"SIFT extraction failed: {exc}") from None
        except (OSError, EOFError, TimeoutError) as exc:
            code = worker.process.poll()
            self._drop(worker)
            self._add()
            said = f"exit status {code}" if code is not None else str(exc)
            log.error("a SIFT worker process failed (%s); a new one replaces it", said)
            raise StageUnavailable(
                f"the SIFT worker process extracting this query failed ({said}); a new one replaces it"
            ) from None
        self._idle.put(worker)
        return xy * scale, descriptors

    def close(self) -> None:
        with self._lock:
            workers, self._all = self._all, []
        for worker in workers:
            worker.stop()


_shared: SiftWorkers | None = None
_shared_lock = threading.Lock()


def shared_workers() -> SiftWorkers:
    """The process's workers, started on the first call."""
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = SiftWorkers(usable_cores())
            atexit.register(_shared.close)
            log.info("SIFT extraction in %d worker processes", _shared.count)
        return _shared


def _serve(requests, answers) -> None:
    """A worker's loop: one grayscale image in, its SIFT out, until the pipe closes."""
    from services.pose.pnp import sift_extractor, sift_of_gray

    extractor = sift_extractor()
    while header := requests.read(_SIZE.size):
        height, width = _SIZE.unpack(header)
        gray = np.frombuffer(_read_exactly(requests, height * width), np.uint8).reshape(height, width)
        try:
            xy, descriptors = sift_of_gray(gray, extractor)
        except Exception as exc:  # COLMAP refused this image: say why, keep serving
            message = f"{type(exc).__name__}: {exc}".encode()
            answers.write(_COUNT.pack(-1) + _COUNT.pack(len(message)) + message)
        else:
            count = len(xy)
            answers.write(_COUNT.pack(count) + np.ascontiguousarray(xy, np.float64).tobytes())
            answers.write(np.ascontiguousarray(descriptors, np.uint8).reshape(count, DESCRIPTOR_BYTES).tobytes())
        answers.flush()


if __name__ == "__main__":
    # Ctrl-C reaches the whole process group: the server decides, and closes the pipe as it exits
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the answers keep the pipe; whatever a library prints goes to stderr, not into the protocol
    answers = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    _serve(sys.stdin.buffer, answers)
