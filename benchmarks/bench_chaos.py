"""Chaos under load: the distributed deployment keeps answering while its parts fail.

    .venv/bin/python benchmarks/bench_chaos.py --maps-dir MAPS --map corridor \
        --queries ../shared/data/corridor/queries [--clients 2] [--out docs/bench/chaos.json]

Runs as root (it mounts a small tmpfs for the disk-full case). Copies the map into a 256 MiB
tmpfs, starts Redis, the descriptor and index services and a gateway over them, and keeps
``--clients`` threads posting real query photos (`until=retrieve`, each one byte different so
that no answer comes from the cache) the whole time. Then, one after the other, with a settle period between:

1. the index service is killed (SIGKILL) and restarted;
2. the descriptor service is killed and restarted;
3. Redis is killed and restarted;
4. a new version of the map is published with one file corrupted (its checksum must refuse it
   and the previous version keep serving);
5. the disk is filled and a build of the map is started into it (the build must fail and leave
   the served map intact).

Every answer is classified: ``ok`` (200, status ok/low_confidence), ``degraded`` (200 with a
stage failed and its reason, or 503 with the reason), ``lost`` (anything else: a connection
error, a 5xx without a reason, a timeout). The target is zero lost.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common.grpc_service import check_health  # noqa: E402
from services.common.mapstore import current_version, set_current  # noqa: E402
from tests.servers import free_port  # noqa: E402
from tests.test_distributed_topology import Process, http_ready  # noqa: E402

SETTLE_S = 6.0


class Load:
    """Client threads posting photos until stopped; every answer classified with the event in force."""

    def __init__(self, url: str, images: list[bytes], map_name: str, clients: int, until: str):
        self.url, self.images, self.map_name, self.until = url, images, map_name, until
        self.event = "steady"
        self.outcomes: list[dict] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, args=(i,), daemon=True) for i in range(clients)]

    def start(self):
        for t in self._threads:
            t.start()
        return self

    def stop(self):
        self._stop.set()
        for t in self._threads:
            t.join(timeout=90)

    def _run(self, i: int):
        with httpx.Client(timeout=60) as client:
            n = i
            while not self._stop.is_set():
                n += len(self._threads)
                start, event = time.perf_counter(), self.event
                outcome = {"event": event}
                # one byte of the entropy data changed per request: the answer cache misses, every
                # request does the work (and the Redis cache is still written and read)
                photo = bytearray(self.images[n % len(self.images)])
                photo[-3] = (photo[-3] + n) % 256
                try:
                    r = client.post(
                        f"{self.url}/localize",
                        params={"map": self.map_name, "until": self.until},
                        files={"image": ("q.jpg", bytes(photo))},
                    )
                    body = r.json()
                    outcome["status"] = r.status_code
                    if r.status_code == 200 and body.get("status") in ("ok", "low_confidence"):
                        outcome["kind"] = "ok"
                    elif r.status_code in (200, 503) and any(s.get("reason") for s in body.get("stages", [])):
                        outcome["kind"] = "degraded"
                        outcome["reason"] = next(
                            s["reason"]
                            for s in body["stages"]
                            if s.get("reason") and s["status"] in ("failed", "timeout")
                        )
                    elif r.status_code in (429, 503) and "error" in body:
                        outcome["kind"] = "degraded"
                        outcome["reason"] = body["error"].get("message", "")
                    else:
                        outcome["kind"] = "lost"
                        outcome["reason"] = r.text[:200]
                except (httpx.HTTPError, ValueError, StopIteration) as exc:
                    outcome.update(kind="lost", reason=f"{type(exc).__name__}: {exc}")
                outcome["ms"] = round((time.perf_counter() - start) * 1000, 1)
                self.outcomes.append(outcome)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--clients", type=int, default=2)
    parser.add_argument(
        "--stages",
        default="index,descriptor",
        help="stage services to run and kill, in this order (add rerank,pose with a map that has them)",
    )
    parser.add_argument("--until", default="retrieve", help="the deepest stage the load asks for")
    parser.add_argument(
        "--database", type=Path, help="dataset the disk-full build reads (default: QUERIES/../database)"
    )
    parser.add_argument("--out", type=Path, default=Path("bench_chaos.json"))
    args = parser.parse_args()
    images = [p.read_bytes() for p in sorted(args.queries.glob("*.jpg"))]
    work = Path(tempfile.mkdtemp(prefix="vloc-chaos-"))
    disk = work / "disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256m", "tmpfs", str(disk)], check=True)
    procs: dict[str, Process] = {}
    redis_port = free_port()
    redis_cmd = ["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1", "--save", ""]
    redis = subprocess.Popen(redis_cmd, stdout=subprocess.DEVNULL)
    load = None
    try:
        maps = disk / "maps"
        shutil.copytree(args.maps_dir / args.map, maps / args.map)
        ports = {role: free_port() for role in args.stages.split(",")}
        rest = free_port()
        env = {"VLOC_MAPS_DIR": str(maps), "VLOC_REDIS_URL": f"redis://127.0.0.1:{redis_port}/0"}
        for role, port in ports.items():
            procs[role] = Process(role, ["serve", role, "--port", str(port)], env, work).start()
        stage_addresses = [arg for role, port in ports.items() for arg in (f"--{role}", f"127.0.0.1:{port}")]
        procs["gateway"] = Process("gateway", ["serve", "--port", str(rest), *stage_addresses], env, work).start()
        for role, port in ports.items():
            procs[role].wait_ready(lambda port=port: check_health(f"127.0.0.1:{port}") == "SERVING")
        url = f"http://127.0.0.1:{rest}"
        procs["gateway"].wait_ready(http_ready(f"{url}/readyz"))
        load = Load(url, images, args.map, args.clients, args.until).start()
        time.sleep(SETTLE_S)
        timeline = []

        def event(name: str, action) -> None:
            load.event = name
            start = time.monotonic()
            detail = action()
            time.sleep(SETTLE_S)
            timeline.append({"event": name, "seconds": round(time.monotonic() - start, 1), **(detail or {})})
            print(f"{name}: done {detail or ''}", flush=True)
            load.event = f"after {name}"
            time.sleep(SETTLE_S)

        def kill_and_restart(role: str):
            def action():
                procs[role].stop(sig_kill=True)
                time.sleep(3.0)
                procs[role].start()
                t = time.monotonic()
                procs[role].wait_ready(lambda: check_health(f"127.0.0.1:{ports[role]}") == "SERVING")
                return {"back_serving_after_s": round(time.monotonic() - t, 1)}

            return action

        def redis_down_and_up():
            nonlocal redis
            redis.kill()
            redis.wait()
            time.sleep(5.0)
            redis = subprocess.Popen(redis_cmd, stdout=subprocess.DEVNULL)
            return {"down_s": 5.0}

        def corrupt_publish():
            before = current_version(maps, args.map)
            bad = "v99999999-000000-000000"  # sorts after every real version
            shutil.copytree(maps / args.map / before, maps / args.map / bad)
            target = maps / args.map / bad / "index.faiss"
            data = bytearray(target.read_bytes())
            data[len(data) // 2] ^= 0xFF
            target.write_bytes(bytes(data))
            set_current(maps, args.map, bad)
            time.sleep(SETTLE_S)
            served = httpx.get(f"{url}/maps", timeout=10).json()["maps"][0]["version"]
            set_current(maps, args.map, before)  # roll back for what follows
            shutil.rmtree(maps / args.map / bad)
            return {"published_corrupt": bad, "served_meanwhile": served, "previous": before}

        def disk_full_build():
            before = current_version(maps, args.map)
            filler = disk / "filler"
            free = shutil.disk_usage(disk).free
            with open(filler, "wb") as handle:
                handle.truncate(0)
                handle.write(b"\0" * max(0, free - 16 * 1024))  # 16 KiB left: less than any map file
            database = args.database or args.queries.parent / "database"  # a fixture's database beside its queries
            build = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "index_builder.cli",
                    "build",
                    str(database),
                    "--name",
                    args.map,
                    "--maps-dir",
                    str(maps),
                    "--quiet",
                ],
                capture_output=True,
                text=True,
                timeout=300,
            )
            filler.unlink()
            return {
                "build_exit": build.returncode,
                "build_error": build.stderr.strip().splitlines()[-1:],
                "current_unchanged": current_version(maps, args.map) == before,
            }

        for role in ports:
            event(f"{role} killed", kill_and_restart(role))
        event("redis killed", redis_down_and_up)
        event("corrupt publish", corrupt_publish)
        event("disk full during a build", disk_full_build)
        load.stop()
        counts: dict[str, dict[str, int]] = {}
        reasons: dict[str, set] = {}
        for o in load.outcomes:
            counts.setdefault(o["event"], {}).setdefault(o["kind"], 0)
            counts[o["event"]][o["kind"]] += 1
            if o["kind"] != "ok":  # one line per kind of reason: countdowns and ports stripped
                reason = re.sub(r"[0-9.]+", "N", o.get("reason", ""))[:110]
                reasons.setdefault(o["event"], set()).add(reason)
        result = {
            "machine": f"{os.cpu_count()} cores",
            "clients": args.clients,
            "timeline": timeline,
            "answers": counts,
            "reasons": {k: sorted(v) for k, v in reasons.items()},
            "lost": sum(o["kind"] == "lost" for o in load.outcomes),
            "total": len(load.outcomes),
        }
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps(result, indent=2))
    finally:
        if load:
            load.stop()
        for proc in procs.values():
            proc.stop()
        redis.kill()
        subprocess.run(["umount", str(disk)], check=False)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
