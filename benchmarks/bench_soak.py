"""Soak: tens of thousands of requests against one embedded server; its memory sampled as they go.

    .venv/bin/python benchmarks/bench_soak.py --maps-dir MAPS --map corridor \
        --queries ../shared/data/corridor/queries [--requests 20000] [--clients 4] [--out docs/bench/soak.json]

A real localization costs ~150 ms of CPU here, so tens of thousands of them would take hours on
two cores; the soak instead drives the whole request path (multipart parsing, limits, the answer
cache, decoding, errors, logging, metrics) at its own speed with a mix that repeats: every
``--fresh-every``-th request a photo the cache has not seen (the full cascade, so the models and
indexes stay in play), the rest repeated photos (answer-cache hits) and hostile uploads (400s).
The server's resident memory (/proc/PID/status VmRSS) is sampled every ``--sample-every``
requests; reported: RSS after warm-up, at the end, the growth, and the least-squares slope per
10k requests over the second half (target: flat).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.servers import free_port  # noqa: E402


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--requests", type=int, default=20_000)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--fresh-every", type=int, default=200)
    parser.add_argument("--sample-every", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=Path("bench_soak.json"))
    args = parser.parse_args()
    photos = [p.read_bytes() for p in sorted(args.queries.glob("*.jpg"))]
    hostile = [b"", b"not an image" * 10, photos[0][: len(photos[0]) // 2], b"\x89PNG\r\n\x1a\n" + b"\x00" * 64]
    port = free_port()
    env = {**os.environ, "VLOC_MAPS_DIR": str(args.maps_dir), "VLOC_LOG_LEVEL": "WARNING"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "index_builder.cli", "serve", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    statuses: dict[str, int] = {}
    samples: list[tuple[int, float]] = []
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError("server not ready")
            time.sleep(0.3)

        def one(i: int) -> int:
            if i % args.fresh_every == 0:  # a photo changed by one pixel: a cache miss, the whole cascade
                rgb_bytes = bytearray(photos[i % len(photos)])
                rgb_bytes[-3] = (rgb_bytes[-3] + i) % 256  # inside the JPEG's entropy data: still decodes
                data, params = bytes(rgb_bytes), {"map": args.map, "until": "retrieve"}
            elif i % 10 == 1:
                data, params = hostile[i % len(hostile)], {"map": args.map}
            else:
                data, params = photos[i % len(photos)], {"map": args.map, "until": "retrieve"}
            with httpx.Client(timeout=60) as client:
                return client.post(f"{url}/localize", params=params, files={"image": ("q.jpg", data)}).status_code

        start = time.perf_counter()
        with ThreadPoolExecutor(args.clients) as pool:
            for begin in range(0, args.requests, args.sample_every):
                for status in pool.map(one, range(begin, min(args.requests, begin + args.sample_every))):
                    statuses[str(status)] = statuses.get(str(status), 0) + 1
                samples.append((min(args.requests, begin + args.sample_every), round(rss_mib(proc.pid), 1)))
                print(f"{samples[-1][0]:>6} requests: RSS {samples[-1][1]:.1f} MiB, statuses {statuses}", flush=True)
        elapsed = time.perf_counter() - start
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    counts, rss = np.array([s[0] for s in samples], float), np.array([s[1] for s in samples])
    half = len(samples) // 2
    slope = float(np.polyfit(counts[half:], rss[half:], 1)[0] * 10_000) if len(samples) - half >= 2 else None
    result = {
        "machine": f"{os.cpu_count()} cores",
        "requests": args.requests,
        "clients": args.clients,
        "seconds": round(elapsed, 1),
        "requests_per_s": round(args.requests / elapsed, 1),
        "statuses": statuses,
        "fresh_every": args.fresh_every,
        "rss_mib": samples,
        "rss_after_warm_up_mib": samples[0][1],
        "rss_end_mib": samples[-1][1],
        "growth_mib": round(samples[-1][1] - samples[0][1], 1),
        "second_half_slope_mib_per_10k": None if slope is None else round(slope, 2),
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "rss_mib"}, indent=2))


if __name__ == "__main__":
    main()
