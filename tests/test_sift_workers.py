"""COLMAP's SIFT in worker processes (services/pose/sift_workers.py): the same features as in
this thread, this process's other threads kept running meanwhile, and a dead worker replaced."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.common.errors import StageUnavailable
from services.common.images import read_image_file
from services.pose.pnp import extract_sift
from services.pose.sift_workers import SiftWorkers


@pytest.fixture(scope="module")
def workers():
    pool = SiftWorkers(1)
    yield pool
    pool.close()


@pytest.fixture(scope="module")
def photos(shared_data):
    paths = sorted((shared_data / "landmarks" / "database").iterdir())[:3]
    return [read_image_file(p) for p in paths]


def test_a_worker_extracts_what_this_thread_extracts(workers, photos):
    for rgb in photos:
        here, there = extract_sift(rgb), workers.extract(rgb)
        assert len(here[0]) > 500
        assert np.array_equal(here[0], there[0]) and np.array_equal(here[1], there[1])


def longest_stall(call) -> tuple[float, float]:
    """(seconds ``call`` took, the longest a Python thread sleeping 1 ms at a time went unrun)."""
    gaps, done = [], threading.Event()

    def probe():
        last = time.perf_counter()
        while not done.is_set():
            time.sleep(0.001)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now

    thread = threading.Thread(target=probe)
    thread.start()
    time.sleep(0.05)
    start = time.perf_counter()
    call()
    took = time.perf_counter() - start
    done.set()
    thread.join()
    return took, max(gaps)


def test_the_other_threads_run_while_a_worker_extracts(workers, photos):
    """The reason the workers exist: pycolmap holds the GIL for a whole extraction, so in this
    thread the probe stands still about as long as the extraction takes; through a worker it
    does not (margins of several times either way: a 2-core machine under load)."""
    rgb = max(photos, key=lambda p: p.size)
    workers.extract(rgb)  # the worker has started and imported pycolmap
    here, stalled_here = longest_stall(lambda: extract_sift(rgb))
    assert here > 0.1 and stalled_here > 0.5 * here, (here, stalled_here)
    _, stalled_there = longest_stall(lambda: workers.extract(rgb))
    assert stalled_there < 0.1 * here, (here, stalled_there)


def test_a_dead_worker_fails_its_extraction_and_is_replaced(workers, photos):
    rgb = photos[1]
    expected = extract_sift(rgb)
    (worker,) = workers._all
    worker.process.kill()
    worker.process.wait()
    with pytest.raises(StageUnavailable, match="SIFT worker process .* failed .* a new one replaces it"):
        workers.extract(rgb)
    got = workers.extract(rgb)
    assert workers._all[0] is not worker
    assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])
