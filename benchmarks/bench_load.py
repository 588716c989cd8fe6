"""Load test with locust against loopback: latency percentiles and errors at 1, 8, 32 and 128
concurrent users, embedded and distributed, bounded in time.

    .venv/bin/python benchmarks/bench_load.py --maps-dir MAPS --map corridor \
        --queries ../shared/data/corridor/queries [--seconds 20] [--users 1 8 32 128] [--out docs/bench/load.json]

Starts the servers itself (an embedded gateway; descriptor + index services with a distributed
gateway), answer and descriptor caches off so every request does the work, `until=retrieve`.
Each level runs locust's library runner (no web UI) for ``--seconds`` with every user posting
real query photos back to back (no think time: the point is overload); after a 429 a user waits
the ``Retry-After`` it was given, as a well-behaved client does (``--ignore-retry-after``: it
posts again at once, as an abusive one would). Reported per level:
requests, p50 / p95 / p99 of all answers and of the accepted (2xx) ones, the error rate by
status, and how fast the refusals (429) came back. Results are in docs/reliability.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import gevent  # (locust's runtime: imported first so its monkey-patching comes first)
from locust import HttpUser, constant, events, task
from locust.env import Environment

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_distributed import both_deployments  # noqa: E402

LEVELS = (1, 8, 32, 128)


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, int(q / 100 * len(ordered)))], 1)


def run_level(url: str, images: list[bytes], map_name: str, users: int, seconds: float, back_off: bool) -> dict:
    samples: list[tuple[int, float]] = []  # (status, ms)

    class Client(HttpUser):
        host = url
        wait_time = constant(0)
        index = 0

        @task
        def localize(self):
            Client.index += 1
            image = images[Client.index % len(images)]
            with self.client.post(
                "/localize",
                params={"map": map_name, "until": "retrieve"},
                files={"image": ("q.jpg", image)},
                catch_response=True,
                timeout=60,
            ) as response:
                response.success()  # statuses are counted below, not by locust's failure logic
                if back_off and response.status_code == 429:  # a well-behaved client waits as told
                    gevent.sleep(float(response.headers.get("retry-after", "1")))

    def on_request(response_time, response, exception, **kwargs):
        samples.append((0 if exception is not None or response is None else response.status_code, response_time))

    env = Environment(user_classes=[Client], events=events)
    env.events.request.add_listener(on_request)
    runner = env.create_local_runner()
    runner.start(users, spawn_rate=users)
    time.sleep(seconds)
    runner.quit()
    env.events.request.remove_listener(on_request)
    statuses: dict[str, int] = {}
    for status, _ in samples:
        statuses[str(status)] = statuses.get(str(status), 0) + 1
    accepted = [ms for status, ms in samples if 200 <= status < 300]
    refused = [ms for status, ms in samples if status == 429]
    return {
        "users": users,
        "seconds": seconds,
        "clients_honour_retry_after": back_off,
        "requests": len(samples),
        "throughput_rps": round(len(accepted) / seconds, 2),
        "statuses": statuses,
        "error_rate": round(1 - len(accepted) / len(samples), 4) if samples else None,
        "all_ms": {
            "p50": percentile([ms for _, ms in samples], 50),
            "p95": percentile([ms for _, ms in samples], 95),
            "p99": percentile([ms for _, ms in samples], 99),
        },
        "accepted_ms": {
            "p50": percentile(accepted, 50),
            "p95": percentile(accepted, 95),
            "p99": percentile(accepted, 99),
        },
        "refused_ms": {"p50": percentile(refused, 50), "p99": percentile(refused, 99)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--seconds", type=float, default=20)
    parser.add_argument("--users", type=int, nargs="+", default=list(LEVELS))
    parser.add_argument(
        "--ignore-retry-after",
        action="store_true",
        help="clients post again at once after a 429 (an abusive client) instead of waiting as told",
    )
    parser.add_argument("--out", type=Path, default=Path("bench_load.json"))
    args = parser.parse_args()
    images = [p.read_bytes() for p in sorted(args.queries.glob("*.jpg"))]
    with both_deployments(args.maps_dir) as (deployments, _, _):
        result = {"machine": f"{os.cpu_count()} cores", "map": args.map, "levels": {}}
        for name, url in deployments.items():
            result["levels"][name] = []
            for users in args.users:
                level = run_level(url, images, args.map, users, args.seconds, not args.ignore_retry_after)
                result["levels"][name].append(level)
                print(
                    f"{name} {users:>3} users: {level['requests']} requests, {level['throughput_rps']} ok/s, "
                    f"statuses {level['statuses']}, accepted p50/p95/p99 {level['accepted_ms']}, "
                    f"refused p50/p99 {level['refused_ms']}",
                    flush=True,
                )
                time.sleep(2)  # let the queue drain between levels
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
