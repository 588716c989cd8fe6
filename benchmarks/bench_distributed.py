"""Embedded vs distributed: latency of the same request, gRPC overhead per hop, throughput.

    .venv/bin/python benchmarks/bench_distributed.py --maps-dir MAPS --map corridor \
        --queries ../shared/data/corridor/queries [--requests 20] [--seconds 20] [--baseline DIR] \
        [--until retrieve|rerank|refine]

Starts an embedded gateway, and the descriptor + index services with a distributed gateway,
as processes on loopback (caches off, so every request does the work); prints a table and
writes JSON next to ``--out``. Results are in docs/distributed.md.

Each client keeps one connection, as a real client does (a new ``httpx`` client per request
spends ~30 ms of CPU building its TLS context, on the cores the servers need). Beside each
throughput the servers' CPU seconds per request (``/proc``), and the client's own, say how
many cores one request keeps busy. ``--baseline DIR`` also serves both deployments from
another checkout's code, measured interleaved with this one's at each client count.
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

HERE = Path(__file__).resolve().parents[1]
CLIENT_COUNTS = (1, 4, 16)
# the stage services a request until each stage calls (the pose service refines)
STAGE_SERVICES = {
    "retrieve": ("descriptor", "index"),
    "rerank": ("descriptor", "index", "rerank"),
    "refine": ("descriptor", "index", "rerank", "pose"),
}


def start(args: list[str], env: dict, checkout: Path = HERE) -> subprocess.Popen:
    """A ``vloc`` process running ``checkout``'s code: run from its directory (where ``python -m`` looks
    first) with it on the path, so paths handed to it must be absolute."""
    return subprocess.Popen(
        [sys.executable, "-m", "index_builder.cli", *args],
        cwd=checkout,
        env={**os.environ, "PYTHONPATH": str(checkout), **env},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def commit(checkout: Path) -> str:
    """The checkout's commit, ``-dirty`` when its files differ from it."""
    return subprocess.run(
        ["git", "-C", str(checkout), "describe", "--always", "--dirty"], capture_output=True, text=True
    ).stdout.strip()


def _stat_fields(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:  # it has exited
        return None


def with_descendants(pids: list[int]) -> list[int]:
    """The processes and every live process below them (a server's SIFT workers)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (fields := _stat_fields(int(entry.name))):
            children.setdefault(int(fields[1]), []).append(int(entry.name))  # ppid, field 4 of proc(5)
    found, todo = [], list(pids)
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo.extend(children.get(pid, []))
    return found


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds the processes and their live descendants have used (all threads)."""
    total = 0
    for pid in with_descendants(pids):
        if fields := _stat_fields(pid):
            total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15 of proc(5))
    return total / os.sysconf("SC_CLK_TCK")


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


def post(client: httpx.Client, url: str, image: Path, map_name: str, until: str = "retrieve") -> float:
    data = image.read_bytes()
    start = time.perf_counter()
    r = client.post(f"{url}/localize", params={"map": map_name, "until": until}, files={"image": (image.name, data)})
    r.raise_for_status()
    return (time.perf_counter() - start) * 1000


def latency(url, image, map_name, n, until="retrieve") -> float:
    with httpx.Client(timeout=120) as client:
        post(client, url, image, map_name, until)  # warm
        return statistics.median(post(client, url, image, map_name, until) for _ in range(n))


def throughput(url, images, map_name, clients, seconds, server_pids, until="retrieve") -> dict:
    """Requests per second with ``clients`` concurrent clients, each keeping its connection, and
    the CPU seconds per request of the servers and of the clients."""
    sessions = [httpx.Client(timeout=120) for _ in range(clients)]
    for session in sessions:
        post(session, url, images[0], map_name, until)  # connect before the clock starts
    stop = time.monotonic() + seconds

    def client(i):
        done = 0
        while time.monotonic() < stop:
            post(sessions[i], url, images[(i * 7 + done) % len(images)], map_name, until)
            done += 1
        return done

    server_cpu, client_cpu = cpu_seconds(server_pids), time.process_time()
    start = time.monotonic()
    with ThreadPoolExecutor(clients) as pool:
        total = sum(pool.map(client, range(clients)))
    wall = time.monotonic() - start
    server_cpu, client_cpu = cpu_seconds(server_pids) - server_cpu, time.process_time() - client_cpu
    for session in sessions:
        session.close()
    return {
        "rps": round(total / wall, 2),
        "server_cpu_s_per_request": round(server_cpu / total, 4),
        "client_cpu_s_per_request": round(client_cpu / total, 4),
        "cores_busy": round((server_cpu + client_cpu) / wall, 2),
    }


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
def both_deployments(maps_dir: Path, checkout: Path = HERE, roles: tuple[str, ...] = ("descriptor", "index")):
    """An embedded gateway, and the ``roles`` stage services behind a distributed gateway (which
    runs the other stages itself), as processes on loopback with the caches off (every request
    does the work), running ``checkout``'s code. Yields ``({"embedded": url, "distributed": url},
    stage ports, {"embedded": pids, "distributed": pids})`` once all are ready; stops them after."""
    env = {"VLOC_MAPS_DIR": str(maps_dir.resolve()), "VLOC_CACHE_TTL_S": "0"}
    ports = {role: free_port() for role in roles}
    rest_embedded, rest_distributed = free_port(), free_port()
    stages = [arg for role, port in ports.items() for arg in (f"--{role}", f"127.0.0.1:{port}")]
    embedded = start(["serve", "--port", str(rest_embedded)], env, checkout)
    services = [start(["serve", role, "--port", str(port)], env, checkout) for role, port in ports.items()]
    gateway = start(["serve", "--port", str(rest_distributed), *stages], env, checkout)
    procs = [embedded, *services, gateway]
    try:
        urls = {"embedded": f"http://127.0.0.1:{rest_embedded}", "distributed": f"http://127.0.0.1:{rest_distributed}"}
        for port in ports.values():
            wait(lambda port=port: check_health(f"127.0.0.1:{port}") == "SERVING")
        for url in urls.values():
            wait(lambda url=url: httpx.get(f"{url}/readyz", timeout=2).status_code == 200)
        yield urls, ports, {"embedded": [embedded.pid], "distributed": [p.pid for p in (*services, gateway)]}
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
    parser.add_argument("--baseline", type=Path, help="a checkout whose code also serves both deployments")
    parser.add_argument(
        "--until",
        choices=STAGE_SERVICES,
        default="retrieve",
        help="the stage every request runs until; the distributed gateway calls each stage it needs over gRPC",
    )
    parser.add_argument("--out", type=Path, default=Path("bench_distributed.json"))
    args = parser.parse_args()
    roles = STAGE_SERVICES[args.until]
    images = sorted(args.queries.glob("*.jpg"))
    image = images[len(images) // 2]
    checkouts = {f"@{commit(HERE)}": HERE, **({f"@{commit(args.baseline)}": args.baseline} if args.baseline else {})}
    if args.baseline and len(checkouts) == 1:
        parser.error(f"--baseline {args.baseline} is at this checkout's commit, {next(iter(checkouts))}")
    with contextlib.ExitStack() as stack:
        servers = {
            label: stack.enter_context(both_deployments(args.maps_dir, c, roles)) for label, c in checkouts.items()
        }
        here = next(iter(checkouts))
        urls, ports, _ = servers[here]
        load = [os.getloadavg()[0]]
        result = {
            "command": " ".join(sys.argv),
            "machine": f"{os.cpu_count()} cores",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "map": args.map,
            "until": args.until,
            "image": image.name,
            "checkouts": {label: str(c) for label, c in checkouts.items()},
            "latency_ms": {
                f"{mode} {label}": round(latency(url, image, args.map, args.requests, args.until), 1)
                for label, (by_mode, _, _) in servers.items()
                for mode, url in by_mode.items()
            },
        }
        result["latency_ratio"] = round(
            result["latency_ms"][f"distributed {here}"] / result["latency_ms"][f"embedded {here}"], 3
        )
        result["per_hop"] = hop_overhead(args.maps_dir, args.map, image, ports, args.requests)
        throughputs: dict[str, dict] = {}
        for clients in CLIENT_COUNTS:  # every configuration at one count before the next: the load hits all alike
            for label, (by_mode, _, pids) in servers.items():
                for mode, url in by_mode.items():
                    run = throughput(url, images, args.map, clients, args.seconds, pids[mode], args.until)
                    throughputs.setdefault(f"{mode} {label}", {})[clients] = run
                    load.append(os.getloadavg()[0])
        result["throughput"] = throughputs
        result["throughput_16_over_1"] = {
            name: round(runs[CLIENT_COUNTS[-1]]["rps"] / runs[CLIENT_COUNTS[0]]["rps"], 2)
            for name, runs in throughputs.items()
        }
        result["load_average_1min"] = {"min": min(load), "max": max(load)}
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
