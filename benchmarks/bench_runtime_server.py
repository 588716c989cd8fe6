"""``/localize`` to retrieval p50 with each descriptor runtime, two embedded servers side by
side (one ``VLOC_RUNTIME=torch``, one ``openvino``, same map, caches off), requests alternated
between them so the machine's load hits both alike, and where each request's time goes: the
server's own split (``timings_ms``: decode, extract = preprocess + descriptor, search) and the
rest of the client's wall time (HTTP, multipart parsing, JSON, thread hops).

    .venv/bin/python benchmarks/bench_runtime_server.py --maps-dir MAPS --map corridor \\
        --queries ../shared/data/corridor/queries --requests 20 [--baseline /work/main] \\
        --out docs/bench/runtime_server.json

``--baseline DIR`` also serves both runtimes from another checkout's code (its commit is
recorded), so a change to the request path is measured before and after in the same run.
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

from benchmarks.bench_distributed import HERE, commit, free_port, start, wait  # noqa: E402

RUNTIMES = ("torch", "openvino")


def post_timed(client: httpx.Client, url: str, image: Path, map_name: str) -> dict[str, float]:
    """One ``/localize`` to retrieval: the client's wall time and the server's own split."""
    data = image.read_bytes()
    start = time.perf_counter()
    r = client.post(
        f"{url}/localize", params={"map": map_name, "until": "retrieve"}, files={"image": (image.name, data)}
    )
    total_ms = (time.perf_counter() - start) * 1000
    r.raise_for_status()
    timings = r.json()["timings_ms"]
    split = {"total": total_ms, "decode": timings["decode"], "extract": timings["extract"], "search": timings["search"]}
    split["rest"] = total_ms - split["decode"] - split["extract"] - split["search"]
    return split


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--requests", type=int, default=20)
    parser.add_argument("--baseline", type=Path, help="a checkout whose code also serves both runtimes")
    parser.add_argument("--out", type=Path, default=Path("bench_runtime_server.json"))
    args = parser.parse_args()
    images = sorted(args.queries.glob("*.jpg"))
    checkouts = {f"@{commit(HERE)}": HERE, **({f"@{commit(args.baseline)}": args.baseline} if args.baseline else {})}
    servers = {f"{rt} {label}": (checkout, rt) for label, checkout in checkouts.items() for rt in RUNTIMES}
    ports = {name: free_port() for name in servers}
    env = {"VLOC_MAPS_DIR": str(args.maps_dir.resolve()), "VLOC_CACHE_TTL_S": "0"}
    procs = [
        start(["serve", "--port", str(ports[name])], {**env, "VLOC_RUNTIME": rt}, checkout)
        for name, (checkout, rt) in servers.items()
    ]
    try:
        urls = {name: f"http://127.0.0.1:{port}" for name, port in ports.items()}
        for url in urls.values():
            wait(lambda url=url: httpx.get(f"{url}/readyz", timeout=2).status_code == 200)
        splits: dict[str, list[dict[str, float]]] = {name: [] for name in servers}
        load = [os.getloadavg()[0]]
        with httpx.Client(timeout=120) as client:  # one connection per server, as a real client keeps
            for url in urls.values():
                post_timed(client, url, images[0], args.map)  # warm
            for i in range(args.requests):
                for rt, url in urls.items():
                    splits[rt].append(post_timed(client, url, images[i % len(images)], args.map))
                load.append(os.getloadavg()[0])
        p50 = {
            rt: {part: round(statistics.median(s[part] for s in rows), 1) for part in rows[0]}
            for rt, rows in splits.items()
        }
        result = {
            "command": " ".join(sys.argv),
            "machine": f"{os.cpu_count()} cores",
            "load_average_1min": {"min": min(load), "max": max(load)},
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "requests": args.requests,
            "checkouts": {label: str(checkout) for label, checkout in checkouts.items()},
            "p50_ms": p50,
        }
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
