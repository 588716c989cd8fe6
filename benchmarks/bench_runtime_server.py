"""``/localize`` to retrieval p50 with each descriptor runtime, two embedded servers side by
side (one ``VLOC_RUNTIME=torch``, one ``openvino``, same map, caches off), requests alternated
between them so the machine's load hits both alike.

    nice -n 5 .venv/bin/python benchmarks/bench_runtime_server.py --maps-dir MAPS --map corridor \\
        --queries ../shared/data/corridor/queries --requests 20 --out docs/bench/runtime_server.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_distributed import free_port, post, start, wait  # noqa: E402

RUNTIMES = ("torch", "openvino")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--requests", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("bench_runtime_server.json"))
    args = parser.parse_args()
    images = sorted(args.queries.glob("*.jpg"))
    ports = {runtime: free_port() for runtime in RUNTIMES}
    env = {"VLOC_MAPS_DIR": str(args.maps_dir), "VLOC_CACHE_TTL_S": "0"}
    procs = [start(["serve", "--port", str(port)], {**env, "VLOC_RUNTIME": rt}) for rt, port in ports.items()]
    try:
        urls = {rt: f"http://127.0.0.1:{port}" for rt, port in ports.items()}
        for url in urls.values():
            wait(lambda url=url: httpx.get(f"{url}/readyz", timeout=2).status_code == 200)
        times: dict[str, list[float]] = {rt: [] for rt in RUNTIMES}
        for url in urls.values():
            post(url, images[0], args.map)  # warm
        for i in range(args.requests):
            for rt, url in urls.items():
                times[rt].append(post(url, images[i % len(images)], args.map))
        result = {
            "machine": f"{os.cpu_count()} cores",
            "load_average_at_end": os.getloadavg(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "requests": args.requests,
            "p50_ms": {rt: round(statistics.median(ts), 1) for rt, ts in times.items()},
        }
        result["p50_ratio_torch_over_openvino"] = round(result["p50_ms"]["torch"] / result["p50_ms"]["openvino"], 2)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
