"""Which native calls on a query's path keep the GIL, and so stop a server's other threads.

For each call, a probe thread in the same process sleeps 1 ms at a time; the longest it goes
unrun while the call runs is how long the call held the GIL without letting go (CPython hands
the GIL over every 5 ms to a thread that asks, unless C code holds it throughout). A call that
releases it shows gaps of a few milliseconds whatever its length; one that does not shows a gap
as long as the call. Real photos: a landmarks photo, whole and at the demo town queries'
320x240, and a corridor frame.

    .venv/bin/python benchmarks/bench_gil.py --repeats 5 --out docs/bench/gil.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


class Probe:
    """A thread that sleeps 1 ms at a time and records when it ran."""

    def __init__(self):
        self.times: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            time.sleep(0.001)
            self.times.append(time.perf_counter())

    def longest_gap(self, start: float, end: float) -> float:
        inside = [t for t in self.times if start <= t <= end + 0.05]
        marks = [start, *inside]
        return max(b - a for a, b in zip(marks, marks[1:])) if len(marks) > 1 else end - start

    def stop(self):
        self._stop.set()
        self._thread.join()


def measure(probe: Probe, call, repeats: int) -> dict:
    call()  # warm: models loaded, workers started
    took, gaps = [], []
    for _ in range(repeats):
        time.sleep(0.02)
        start = time.perf_counter()
        call()
        end = time.perf_counter()
        took.append(end - start)
        gaps.append(probe.longest_gap(start, end))
    return {"call_ms": round(1000 * statistics.median(took), 1), "longest_gap_ms": round(1000 * max(gaps), 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()

    import cv2

    from services.common.images import read_image_file
    from services.pose.pnp import extract_sift, sift_extractor
    from services.pose.sift_workers import shared_workers
    from services.rerank.config import get_preset
    from services.rerank.features import XFeatExtractor, make_extractor

    corridor = read_image_file(sorted((args.shared / "corridor" / "queries").glob("*.jpg"))[0])
    landmark = read_image_file(sorted((args.shared / "landmarks" / "database").iterdir())[0])
    small = cv2.resize(landmark, (320, 240), interpolation=cv2.INTER_AREA)  # the demo town's query size

    sift = sift_extractor()
    workers = shared_workers()
    xfeat = XFeatExtractor(get_preset("xfeat-mnn"))
    opencv_sift = make_extractor(get_preset("sift"))
    calls = {
        "pycolmap SIFT, this thread, landmark photo at 320x240": lambda: extract_sift(small, sift),
        "pycolmap SIFT, worker process, landmark photo at 320x240": lambda: workers.extract(small),
        f"pycolmap SIFT, this thread, landmark photo {landmark.shape[1]}x{landmark.shape[0]}": lambda: extract_sift(
            landmark, sift
        ),
        f"pycolmap SIFT, worker process, landmark photo {landmark.shape[1]}x{landmark.shape[0]}": lambda: (
            workers.extract(landmark)
        ),
        f"OpenCV SIFT (re-ranking), landmark photo {landmark.shape[1]}x{landmark.shape[0]}": lambda: opencv_sift(
            landmark
        ),
        "XFeat (re-ranking, torch), landmark photo at 320x240": lambda: xfeat(small),
        "OpenCV resize, corridor photo to 640x480": lambda: cv2.resize(corridor, (640, 480)),
    }
    probe = Probe()
    rows = {}
    for name, call in calls.items():
        rows[name] = measure(probe, call, args.repeats)
        print(f"{name:70s} call {rows[name]['call_ms']:7.1f} ms  longest stall {rows[name]['longest_gap_ms']:7.1f} ms")
    probe.stop()
    if args.out:
        machine = {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "python": platform.python_version(),
        }
        report = {"command": " ".join(sys.argv), "machine": machine, "repeats": args.repeats, "calls": rows}
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
