#!/usr/bin/env bash
# The GPU path, measured in one short run on a machine with an NVIDIA GPU (issue 14, item 6):
# the descriptor on PyTorch eager CPU vs CUDA (latency at the request's and the builder's
# shapes, agreement per descriptor), FAISS on the GPU (where the installed FAISS sees one)
# vs the CPU, and XFeat + LighterGlue on CUDA vs the CPU. Writes $OUT/gpu_check.json (and
# prints it); every part records its error instead of stopping the others.
#
#   OUT=/tmp/out VLOC_SHARED_DATA=../shared/data bash benchmarks/gpu_check.sh
#
# Needs a CUDA build of torch in .venv (the default install is the CPU build); faiss-gpu is
# optional (without it the FAISS part says so). Not run yet: no GPU was lent (docs/speed.md).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-.}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >"$OUT/nvidia-smi.txt" 2>&1 || true
PYTHON=${PYTHON:-.venv/bin/python}
timeout "${GPU_CHECK_TIMEOUT_S:-300}" "$PYTHON" - "$OUT/gpu_check.json" <<'EOF'
import json, os, statistics, sys, time, traceback
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.getcwd())
data = Path(os.environ.get("VLOC_SHARED_DATA", "../shared/data"))
report = {"torch": torch.__version__, "cuda_available": torch.cuda.is_available(),
          "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
          "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def median_ms(fn, repeats=10, sync=False):
    fn()  # warm-up (cuDNN picks its kernels here)
    times = []
    for _ in range(repeats):
        if sync:
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if sync:
            torch.cuda.synchronize()
        times.append(1000 * (time.perf_counter() - t))
    return round(statistics.median(times), 2)


def part(name):
    def run(fn):
        try:
            report[name] = fn()
        except Exception:  # noqa: BLE001 - a part's failure is its result
            report[name] = {"error": traceback.format_exc(limit=3)}
        print(name, json.dumps(report[name]), flush=True)
    return run


@part("descriptor")
def descriptor():
    from services.common.datasets import load_dataset
    from services.common.images import read_image_file
    from services.descriptor.models import DEFAULT_MODEL, MODELS, build_model
    from services.descriptor.runtime import TorchNetwork

    model, _ = build_model(DEFAULT_MODEL)
    queries = load_dataset(data / "corridor" / "queries")
    images = [MODELS[DEFAULT_MODEL].preprocess(read_image_file(queries.root / r.path)) for r in queries.records[:8]]
    cpu, cuda = TorchNetwork(model, "cpu"), TorchNetwork(build_model(DEFAULT_MODEL)[0], "cuda")
    out = {}
    for case, batch in {"corridor query, batch 1": torch.stack(images[:1]), "corridor frames, batch 8": torch.stack(images)}.items():
        ref, got = cpu(batch), cuda(batch)
        cosine = (ref * got).sum(1) / (np.linalg.norm(ref, axis=1) * np.linalg.norm(got, axis=1))
        out[case] = {"input": list(batch.shape), "cpu_ms": median_ms(lambda: cpu(batch), 5),
                     "cuda_ms": median_ms(lambda: cuda(batch), 20, sync=True), "min_cosine_cuda_to_cpu": float(cosine.min())}
    return out


@part("faiss")
def faiss_gpu():
    import faiss

    from services.index.store import on_device

    gpus = faiss.get_num_gpus()
    if gpus == 0:
        return {"faiss": faiss.__version__, "gpus": 0, "note": "this FAISS sees no GPU (install faiss-gpu)"}
    rng = np.random.default_rng(0)
    db = rng.standard_normal((200_000, 1280), dtype=np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    queries = db[:64] + 0.05 * rng.standard_normal((64, 1280), dtype=np.float32)
    cpu = faiss.IndexFlatIP(1280)
    cpu.add(db)
    gpu = on_device(cpu, "cuda")
    _, ids_cpu = cpu.search(queries, 20)
    _, ids_gpu = gpu.search(queries, 20)
    return {"faiss": faiss.__version__, "gpus": gpus, "database": list(db.shape), "queries": len(queries),
            "cpu_ms": median_ms(lambda: cpu.search(queries, 20), 3), "gpu_ms": median_ms(lambda: gpu.search(queries, 20), 10),
            "top1_agreement": float((ids_cpu[:, 0] == ids_gpu[:, 0]).mean())}


@part("xfeat")
def xfeat():
    from services.common.images import read_image_file
    from services.rerank import get_preset
    from services.rerank.features import XFeatExtractor
    from services.rerank.matching import LighterGlueMatcher

    config = get_preset("xfeat-lighterglue")
    first, second = (read_image_file(data / "pairs" / n) for n in ("DSC_0410.JPG", "DSC_0411.JPG"))
    out = {}
    for device in ("cpu", "cuda"):
        try:
            extract, match = XFeatExtractor(config, device), LighterGlueMatcher(config, device)
        except RuntimeError as exc:  # no CUDA here: the refusal is the result
            out[device] = {"error": str(exc)}
            continue
        a, b = extract(first), extract(second)
        out[device] = {"extract_ms": median_ms(lambda: extract(first), 5, sync=device == "cuda"),
                       "lighterglue_ms": median_ms(lambda: match(a, b), 5, sync=device == "cuda"),
                       "keypoints": len(a), "matches": len(match(a, b))}
    return out


Path(sys.argv[1]).write_text(json.dumps(report, indent=2))
EOF
