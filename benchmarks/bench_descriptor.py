"""Descriptor runtimes side by side, in one run: PyTorch eager (the reference), OpenVINO, and
optionally ``torch.compile``.

1. latency and throughput of the forward at the shapes and batch sizes the stages use (a query
   photo at shorter side 512, batch 1; the builder's batch of 8 corridor and Nordland frames at
   the default preprocessing), the runtimes interleaved call by call, medians of ``--repeats``;
2. agreement on real images: cosine of each runtime's descriptor to the reference's;
3. retrieval on the corridor (111 queries) with each runtime's descriptors: R@1/5/10, counts;
4. resident memory added by each runtime's network.

    nice -n 5 .venv/bin/python benchmarks/bench_descriptor.py --data ../shared/data --out docs/bench/descriptor.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_preprocess import recall  # noqa: E402

from index_builder.build import extract_dataset  # noqa: E402
from services.common.datasets import load_dataset  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.descriptor.extractor import DescriptorExtractor  # noqa: E402
from services.descriptor.models import DEFAULT_MODEL, MODELS, build_model  # noqa: E402
from services.descriptor.runtime import OpenVINONetwork, TorchNetwork  # noqa: E402


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--compile", action="store_true", help="add torch.compile (minutes to compile per shape)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    model, _ = build_model(DEFAULT_MODEL)
    preprocess = MODELS[DEFAULT_MODEL].preprocess
    networks = {"torch eager": TorchNetwork(model)}
    memory = {"torch eager": rss_mib()}
    before = rss_mib()
    start = time.perf_counter()
    networks["openvino"] = OpenVINONetwork(OpenVINONetwork.convert(model), model.dim)
    conversion_s = time.perf_counter() - start
    if args.compile:
        compiled = torch.compile(model)
        networks["torch.compile"] = TorchNetwork(compiled)
        networks["torch.compile"].dim = model.dim

    photo = read_image_file(
        args.data / "landmarks" / "queries" / sorted(os.listdir(args.data / "landmarks" / "queries"))[0]
    )
    corridor = load_dataset(args.data / "corridor" / "queries")
    nordland = load_dataset(args.data / "nordland" / "queries")
    cases = {
        "query photo, batch 1": torch.stack([preprocess(photo)]),
        "corridor frames, batch 8": torch.stack(
            [preprocess(read_image_file(corridor.root / r.path)) for r in corridor.records[:8]]
        ),
        "nordland frames, batch 8": torch.stack(
            [preprocess(read_image_file(nordland.root / r.path)) for r in nordland.records[:8]]
        ),
    }
    for name, net in networks.items():  # warm-up (and compilation) on every shape
        for batch in cases.values():
            net(batch)
        memory.setdefault(name, rss_mib() - before)

    latency = {}
    for case, batch in cases.items():
        times: dict[str, list[float]] = {name: [] for name in networks}
        outputs = {}
        for _ in range(args.repeats):
            for name, net in networks.items():  # interleaved: the machine's load hits all alike
                t = time.perf_counter()
                outputs[name] = net(batch)
                times[name].append(time.perf_counter() - t)
        ref = outputs["torch eager"]
        latency[case] = {
            "input": list(batch.shape),
            **{
                name: {
                    "median_ms": 1000 * statistics.median(ts),
                    "images_per_s": len(batch) / statistics.median(ts),
                    "speedup_vs_eager": statistics.median(times["torch eager"]) / statistics.median(ts),
                    "min_cosine_to_eager": float((outputs[name] * ref).sum(axis=1).min()),
                }
                for name, ts in times.items()
            },
        }
        print(case, json.dumps(latency[case]), flush=True)

    db = load_dataset(args.data / "corridor" / "database")
    retrieval, agreement = {}, {}
    reference = None
    for name, net in networks.items():
        extractor = DescriptorExtractor(net, preprocess)
        t = time.perf_counter()
        db_desc, q_desc = (
            extract_dataset(db, extractor, progress=False),
            extract_dataset(corridor, extractor, progress=False),
        )
        retrieval[name] = {
            "s_per_image": (time.perf_counter() - t) / (len(db) + len(corridor)),
            **recall(db, corridor, db_desc, q_desc),
        }
        both = np.concatenate([db_desc, q_desc])
        reference = both if reference is None else reference
        cosine = (both * reference).sum(axis=1)
        agreement[name] = {
            "images": len(both),
            "min_cosine": float(cosine.min()),
            "median_cosine": float(np.median(cosine)),
        }
        print(name, json.dumps(retrieval[name]), json.dumps(agreement[name]), flush=True)

    report = {
        "command": " ".join(sys.argv),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads)",
        "load_average_at_end": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "openvino_conversion_s": conversion_s,
        "latency": latency,
        "corridor_retrieval": retrieval,
        "corridor_agreement": agreement,
        "max_rss_added_mib": memory,
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
