"""Embedded vs distributed: latency of the same request, gRPC overhead per hop, throughput.

    .venv/bin/python benchmarks/bench_distributed.py --maps-dir MAPS --map corridor \
        --queries ../shared/data/corridor/queries [--requests 20] [--seconds 20]

Starts an embedded gateway, and the descriptor + index services with a distributed gateway,
as processes on loopback (caches off, so every request does the work); prints a table and
writes JSON next to ``--out``. Results are in docs/distributed.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common.grpc_service import check_health  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.common.registry import MapRegistry  # noqa: E402
from services.contracts.stages import MapRef  # noqa: E402
from services.descriptor.service import DescriptorService  # noqa: E402
from services.gateway.remote import RemoteDescriptor, RemoteIndex, StageClient  # noqa: E402
from services.index.service import IndexService  # noqa: E402
from tests.servers import free_port  # noqa: E402


def start(args: list[str], env: dict) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "index_builder.cli", *args],
        env={**os.environ, **env},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def wait(check, timeout_s=180):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if check():
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise TimeoutError("server not ready")


def post(url: str, image: Path, map_name: str) -> float:
    start = time.perf_counter()
    with open(image, "rb") as handle:
        r = httpx.post(
            f"{url}/localize",
            params={"map": map_name, "until": "retrieve"},
            files={"image": (image.name, handle)},
            timeout=120,
        )
    r.raise_for_status()
    return (time.perf_counter() - start) * 1000


def latency(url, image, map_name, n) -> float:
    post(url, image, map_name)  # warm
    return statistics.median(post(url, image, map_name) for _ in range(n))


def throughput(url, images, map_name, clients, seconds) -> float:
    stop = time.monotonic() + seconds

    def client(i):
        done = 0
        while time.monotonic() < stop:
            post(url, images[(i * 7 + done) % len(images)], map_name)
            done += 1
        return done

    start = time.monotonic()
    with ThreadPoolExecutor(clients) as pool:
        total = sum(pool.map(client, range(clients)))
    return total / (time.monotonic() - start)


def hop_overhead(maps_dir, map_name, image, ports, n) -> dict:
    """Client-side time of one remote call minus the same call in-process, per stage."""
    registry = MapRegistry(maps_dir)
    version = registry.resolve(map_name)
    ref = MapRef(map_name, version)
    rgb = read_image_file(image)
    local_d, local_i = DescriptorService(registry), IndexService(registry)
    remote_d = RemoteDescriptor(StageClient("descriptor", f"127.0.0.1:{ports['descriptor']}"))
    remote_i = RemoteIndex(StageClient("index", f"127.0.0.1:{ports['index']}"))
    vector = local_d.extract(ref, rgb)

    def median_ms(fn):
        fn()
        times = []
        for _ in range(n):
            t = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t) * 1000)
        return statistics.median(times)

    out = {}
    for stage, local, remote in (
        ("descriptor", lambda: local_d.extract(ref, rgb), lambda: remote_d.extract(ref, rgb, 30)),
        ("index", lambda: local_i.search(ref, vector, 10), lambda: remote_i.search(ref, vector, 10, None, 30)),
    ):
        in_process, over_grpc = median_ms(local), median_ms(remote)
        out[stage] = {
            "in_process_ms": round(in_process, 2),
            "grpc_ms": round(over_grpc, 2),
            "overhead_ms": round(over_grpc - in_process, 2),
        }
    out["image_bytes"] = int(np.prod(rgb.shape))
    return out


@contextlib.contextmanager
def both_deployments(maps_dir: Path):
    """An embedded gateway, and the descriptor and index services behind a distributed gateway,
    as processes on loopback with the caches off (every request does the work). Yields
    ``({"embedded": url, "distributed": url}, stage ports)`` once all are ready; stops them after."""
    env = {"VLOC_MAPS_DIR": str(maps_dir), "VLOC_CACHE_TTL_S": "0"}
    ports = {"descriptor": free_port(), "index": free_port()}
    rest_embedded, rest_distributed = free_port(), free_port()
    stages = ["--descriptor", f"127.0.0.1:{ports['descriptor']}", "--index", f"127.0.0.1:{ports['index']}"]
    procs = [
        start(["serve", "--port", str(rest_embedded)], env),
        *(start(["serve", role, "--port", str(port)], env) for role, port in ports.items()),
        start(["serve", "--port", str(rest_distributed), *stages], env),
    ]
    try:
        urls = {"embedded": f"http://127.0.0.1:{rest_embedded}", "distributed": f"http://127.0.0.1:{rest_distributed}"}
        for port in ports.values():
            wait(lambda port=port: check_health(f"127.0.0.1:{port}") == "SERVING")
        for url in urls.values():
            wait(lambda url=url: httpx.get(f"{url}/readyz", timeout=2).status_code == 200)
        yield urls, ports
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--requests", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=20)
    parser.add_argument("--out", type=Path, default=Path("bench_distributed.json"))
    args = parser.parse_args()
    images = sorted(args.queries.glob("*.jpg"))
    with both_deployments(args.maps_dir) as (urls, ports):
        embedded, distributed = urls["embedded"], urls["distributed"]
        image = images[len(images) // 2]
        result = {"machine": f"{os.cpu_count()} cores", "map": args.map, "image": image.name}
        result["latency_ms"] = {
            "embedded": round(latency(embedded, image, args.map, args.requests), 1),
            "distributed": round(latency(distributed, image, args.map, args.requests), 1),
        }
        result["latency_ratio"] = round(result["latency_ms"]["distributed"] / result["latency_ms"]["embedded"], 3)
        result["per_hop"] = hop_overhead(args.maps_dir, args.map, image, ports, args.requests)
        result["throughput_rps"] = {
            mode: {c: round(throughput(url, images, args.map, c, args.seconds), 2) for c in (1, 4, 16)}
            for mode, url in (("embedded", embedded), ("distributed", distributed))
        }
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
