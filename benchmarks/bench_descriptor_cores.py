"""Where one ``/localize`` to retrieval spends its CPU, and what the descriptor forward costs on
every core vs one: the ceiling on throughput under concurrency.

In one process, calls alternated so the machine's load hits all alike, medians of ``--repeats``:
each part of the request in-process (JPEG decode, preprocessing, the FAISS search) and the
OpenVINO forward at the map's input size on the latency model (every core, what a lone request
gets) and on one single-thread stream (what a request queued behind others gets, docs/speed.md),
alone and two at once, and a batch of four on one thread (does batching save work on a CPU?).
Wall and process CPU milliseconds per image (all threads).

    .venv/bin/python benchmarks/bench_descriptor_cores.py --maps-dir MAPS --map c2 \\
        --queries ../shared/data/corridor/queries --out docs/bench/descriptor_cores.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_preprocess import write_report  # noqa: E402
from services.common.config import Settings  # noqa: E402
from services.common.images import decode_photo  # noqa: E402
from services.common.registry import MapRegistry  # noqa: E402
from services.contracts.stages import MapRef  # noqa: E402
from services.descriptor.runtime import OPENVINO_F32, OpenVINONetwork, openvino  # noqa: E402
from services.descriptor.service import DescriptorService  # noqa: E402
from services.index.service import IndexService  # noqa: E402


def together(calls: int, *fns) -> None:
    """Each of ``fns`` ``calls`` times, all on threads of their own at once."""
    threads = [threading.Thread(target=lambda fn=fn: [fn() for _ in range(calls)]) for fn in fns]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps-dir", type=Path, required=True)
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    settings = Settings(runtime="openvino")
    registry = MapRegistry(args.maps_dir)
    ref = MapRef(args.map, registry.resolve(args.map))
    descriptors, index = DescriptorService(registry, settings), IndexService(registry)
    data = sorted(args.queries.glob("*.jpg"))[0].read_bytes()
    rgb = decode_photo(data, settings.max_upload_bytes, settings.max_image_pixels).rgb
    vector = descriptors.extract(ref, rgb)
    extractor = descriptors._extractors.get(ref.name, ref.version)[0]
    network: OpenVINONetwork = extractor.network
    image = extractor.preprocess(rgb)[None].numpy()
    one_thread = (
        openvino()
        .Core()
        .compile_model(
            network.ov_model, "CPU", {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": 1, **OPENVINO_F32}
        )
    )
    latency = [network.latency.create_infer_request() for _ in range(2)]
    streams = [network.streams.create_infer_request() for _ in range(2)]
    batch_request, batch4 = one_thread.create_infer_request(), np.concatenate([image] * 4)
    # name -> (the call, images it runs)
    cases = {
        "decode (JPEG)": (lambda: decode_photo(data, settings.max_upload_bytes, settings.max_image_pixels), 1),
        "preprocess (resize + normalise)": (lambda: extractor.preprocess(rgb), 1),
        "search (FAISS, top 10)": (lambda: index.search(ref, vector, 10), 1),
        "forward, every core (latency model), alone": (lambda: latency[0].infer([image]), 1),
        "forward, one core (a stream), alone": (lambda: streams[0].infer([image]), 1),
        "forward, every core, two at once": (
            lambda: together(1, *(lambda r=r: r.infer([image]) for r in latency)),
            2,
        ),
        "forward, one core each, two at once": (
            lambda: together(1, *(lambda r=r: r.infer([image]) for r in streams)),
            2,
        ),
        "forward, batch of 4 on one thread": (lambda: batch_request.infer([batch4]), 4),
    }
    for fn, _ in cases.values():
        fn()  # warm
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, (fn, images) in cases.items():
            wall, cpu = time.perf_counter(), time.process_time()
            fn()
            samples[name].append(
                ((time.perf_counter() - wall) * 1000 / images, (time.process_time() - cpu) * 1000 / images)
            )
    rows = [
        {
            "case": name,
            "wall_ms_per_image": round(statistics.median(s[0] for s in runs), 2),
            "cpu_ms_per_image": round(statistics.median(s[1] for s in runs), 2),
        }
        for name, runs in samples.items()
    ]
    for row in rows:
        print(f"{row['case']:48s} wall {row['wall_ms_per_image']:8.2f} ms   cpu {row['cpu_ms_per_image']:8.2f} ms")
    write_report([{"input": list(image.shape), "repeats": args.repeats, "rows": rows}], args.out)


if __name__ == "__main__":
    main()
