"""Foundation benchmark, in one run:

1. descriptor throughput inside ``vloc build`` (decode + preprocess + batched forward, exactly
   the builder's ``extract_dataset``) against the bare model forward on ready tensors of the same
   shape and batch size: the ratio is the builder's overhead;
2. ``POST /localize`` latency on a real server on loopback, split per stage (decode, extract,
   search, rest of the response) from the server's own ``timings_ms`` plus the client's total.

    .venv/bin/python benchmarks/bench_foundation.py --data ../shared/data --out docs/bench_foundation.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from index_builder.build import BuildOptions, build_map, extract_dataset  # noqa: E402
from services.common.datasets import load_dataset  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.descriptor.extractor import DescriptorExtractor  # noqa: E402
from services.descriptor.models import MODELS, build_model  # noqa: E402


def percentile(values, q):
    return float(np.percentile(np.asarray(values), q))


def bench_throughput(folder: Path, batch_size: int, repeats: int) -> dict:
    dataset = load_dataset(folder)
    model, _ = build_model("effnet-lite0-gem")
    preprocess = MODELS["effnet-lite0-gem"].preprocess  # what `vloc build` uses for this model
    extractor = DescriptorExtractor(model, preprocess, batch_size=batch_size)
    extract_dataset(dataset, extractor, progress=False)  # warm-up
    builder_s = []
    for _ in range(repeats):
        t = time.perf_counter()
        extract_dataset(dataset, extractor, progress=False)
        builder_s.append(time.perf_counter() - t)
    # the bare forward: the same tensors, already decoded and resized, same batches
    tensors = [preprocess(read_image_file(dataset.root / r.path)) for r in dataset.records]
    shape = tensors[0].shape
    same = [t for t in tensors if t.shape == shape]
    batches = [torch.stack(same[i : i + batch_size]) for i in range(0, len(same), batch_size)]
    bare_s = []
    for _ in range(repeats):
        t = time.perf_counter()
        for batch in batches:
            extractor.forward(batch)
        bare_s.append(time.perf_counter() - t)
    n, n_same = len(dataset), len(same)
    builder_ips = n / statistics.median(builder_s)
    bare_ips = n_same / statistics.median(bare_s)
    return {
        "images": n,
        "input_shape": list(shape),
        "batch_size": batch_size,
        "builder_images_per_s": round(builder_ips, 2),
        "bare_forward_images_per_s": round(bare_ips, 2),
        "builder_over_bare": round(builder_ips / bare_ips, 3),
    }


def bench_localize(data: Path, queries: list[Path], map_name: str, repeats: int) -> dict:
    import httpx

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.servers import free_port, running

    with tempfile.TemporaryDirectory() as tmp:
        maps = Path(tmp)
        build_map(data / map_name / "database", maps, map_name, BuildOptions(progress=False))
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        # the answer cache would serve the repeated queries: off, to time the stages themselves
        with running(
            ["serve", "--maps-dir", str(maps), "--port", str(port)],
            env={"VLOC_CACHE_TTL_S": "0"},
            ready_url=url + "/readyz",
        ):
            rows = []
            for rep in range(repeats + 1):
                for q in queries:
                    data_bytes = q.read_bytes()
                    t = time.perf_counter()
                    r = httpx.post(
                        f"{url}/localize",
                        params={"map": map_name, "until": "retrieve"},
                        files={"image": (q.name, data_bytes)},
                        timeout=120,
                    )
                    total = (time.perf_counter() - t) * 1000
                    if rep == 0:
                        continue  # warm-up round (model load, caches)
                    tm = r.json()["timings_ms"]
                    rows.append(
                        {
                            "decode": tm["decode"],
                            "extract": tm["extract"],
                            "search": tm["search"],
                            "cascade": tm["cascade"],
                            "total_client": total,
                        }
                    )
    out = {}
    for key in ("decode", "extract", "search", "cascade", "total_client"):
        values = [row[key] for row in rows]
        out[key] = {"p50_ms": round(percentile(values, 50), 2), "p95_ms": round(percentile(values, 95), 2)}
    # what the client waited for beyond decode + cascade: multipart upload, parsing, JSON response
    rest = [row["total_client"] - row["decode"] - row["cascade"] for row in rows]
    out["transport_and_response"] = {"p50_ms": round(percentile(rest, 50), 2), "p95_ms": round(percentile(rest, 95), 2)}
    out["requests"] = len(rows)
    out["query_bytes_mean"] = int(np.mean([q.stat().st_size for q in queries]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args()

    result = {
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
        f"torch {torch.__version__}",
        "throughput_corridor": bench_throughput(args.data / "corridor" / "database", args.batch_size, args.repeats),
        "localize_landmarks": bench_localize(
            args.data, sorted((args.data / "landmarks" / "queries").glob("*.jpg")), "landmarks", args.repeats
        ),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
