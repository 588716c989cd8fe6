"""Sequences: per-frame latency of a gRPC ``LocalizeSequence`` stream against single-frame
``POST /localize``, and frames per second sustained with 1 and 8 concurrent streams.

    .venv/bin/python benchmarks/bench_sequence.py --maps-dir MAPS --map corridor \
        --queries ../shared/data/corridor/queries [--rounds 3] [--frames 30] [--out docs/bench/sequence.json]

Starts one embedded ``vloc serve`` (REST + public gRPC, answer cache off so every frame does
the work, a queue for frames beyond its in-flight limit), ``until=retrieve``. Latency: ``--rounds`` rounds, each a stream of ``--frames`` query
frames sent one at a time (the next frame leaves when the previous answer arrived: the time a
frame waits for its answer, tracker included) interleaved with the same frames posted one by
one to ``/localize``; medians per round and overall. Throughput: N streams at once (N = 1, 8),
each sending its frames as fast as flow control lets it; frames answered / wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_distributed import start, wait  # noqa: E402
from services.proto_gen.vloc.v1 import localization_pb2 as pb  # noqa: E402
from services.proto_gen.vloc.v1 import localization_pb2_grpc  # noqa: E402
from tests.servers import free_port  # noqa: E402


def stream_latencies(channel, frames: list[bytes], map_name: str) -> list[float]:
    """ms from sending each frame to receiving its update, one frame in flight."""
    stub = localization_pb2_grpc.LocalizationStub(channel)
    answered: queue.Queue = queue.Queue()
    sent: list[float] = []

    def requests():
        for k, image in enumerate(frames):
            sent.append(time.perf_counter())
            options = pb.LocalizeOptions(map=map_name, until="retrieve") if k == 0 else None
            yield pb.Frame(image=image, index=k, options=options, odometry=pb.Odometry(distance_m=10.0) if k else None)
            answered.get()  # closed loop: the next frame leaves once this one is answered

    out = []
    for update in stub.LocalizeSequence(requests(), timeout=600):
        out.append((time.perf_counter() - sent[update.index]) * 1000)
        answered.put(update.index)
    return out


def rest_latencies(url: str, frames: list[bytes], map_name: str) -> list[float]:
    out = []
    with httpx.Client(timeout=120) as client:
        for image in frames:
            t = time.perf_counter()
            r = client.post(
                f"{url}/localize", params={"map": map_name, "until": "retrieve"}, files={"image": ("q.jpg", image)}
            )
            r.raise_for_status()
            out.append((time.perf_counter() - t) * 1000)
    return out


def streams_fps(target: str, frames: list[bytes], map_name: str, streams: int) -> dict:
    def one(_):
        with grpc.insecure_channel(target) as channel:
            stub = localization_pb2_grpc.LocalizationStub(channel)
            requests = (
                pb.Frame(image=image, index=k, options=pb.LocalizeOptions(map=map_name, until="retrieve"))
                for k, image in enumerate(frames)
            )
            return sum(1 for _ in stub.LocalizeSequence(requests, timeout=900))

    t = time.perf_counter()
    with ThreadPoolExecutor(streams) as pool:
        answered = sum(pool.map(one, range(streams)))
    seconds = time.perf_counter() - t
    return {"streams": streams, "frames": answered, "seconds": round(seconds, 1), "fps": round(answered / seconds, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--streams", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--out", type=Path, default=Path("bench_sequence.json"))
    args = parser.parse_args()
    frames = [p.read_bytes() for p in sorted(args.queries.glob("*.jpg"))[: args.frames]]
    port, grpc_port = free_port(), free_port()
    # frames beyond the server's in-flight limit wait for a slot (within their budget) instead of
    # being refused: 8 streams on 2 cores are more than it runs at once
    env = {
        "VLOC_MAPS_DIR": str(args.maps_dir.resolve()),
        "VLOC_CACHE_TTL_S": "0",
        "VLOC_MAX_QUEUED": str(4 * max(args.streams)),
    }
    server = start(["serve", "--port", str(port), "--grpc-port", str(grpc_port)], env)
    url, target = f"http://127.0.0.1:{port}", f"127.0.0.1:{grpc_port}"
    try:
        wait(lambda: httpx.get(f"{url}/readyz", timeout=2).status_code == 200)
        result = {
            "machine": f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "map": args.map,
            "frames": len(frames),
            "rounds": [],
        }
        rest_latencies(url, frames[:3], args.map)  # warm both paths
        with grpc.insecure_channel(target) as channel:
            stream_latencies(channel, frames[:3], args.map)
            for r in range(args.rounds):
                pair = {}
                # interleaved, and the order alternates, so neither path always runs on a cooler machine
                for name in ("stream", "rest") if r % 2 == 0 else ("rest", "stream"):
                    ms = (
                        stream_latencies(channel, frames, args.map)
                        if name == "stream"
                        else rest_latencies(url, frames, args.map)
                    )
                    pair[name] = round(statistics.median(ms), 1)
                pair["ratio_stream_over_rest"] = round(pair["stream"] / pair["rest"], 3)
                result["rounds"].append(pair)
                print(f"round {r}: stream {pair['stream']} ms, /localize {pair['rest']} ms per frame", flush=True)
        ratios = [p["ratio_stream_over_rest"] for p in result["rounds"]]
        result["median_ratio_stream_over_rest"] = round(statistics.median(ratios), 3)
        result["throughput"] = []
        for n in args.streams:
            fps = streams_fps(target, frames, args.map, n)
            result["throughput"].append(fps)
            print(f"{n} stream(s): {fps['fps']} frames/s ({fps['frames']} frames in {fps['seconds']} s)", flush=True)
        result["load_average_end"] = round(os.getloadavg()[0], 1)
    finally:
        server.terminate()
        server.wait(timeout=30)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
