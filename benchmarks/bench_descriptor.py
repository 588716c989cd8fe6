"""Descriptor runtimes side by side, in one run, each in a process of its own: PyTorch eager (the
reference), ``torch.compile`` (default mode and ``max-autotune-no-cudagraphs``), OpenVINO (the
default), OpenVINO int8 (NNCF post-training quantisation, calibrated on the fixture's own
database images, as a build would) and ONNX Runtime.

One process per runtime, because two runtimes' thread pools in one process slow each other
(PyTorch's OpenMP threads and OpenVINO's TBB threads spin for the same two cores): the earlier
in-process comparison gave PyTorch 8 s for a forward that a server answers in 0.3-0.5 s. The
workers are plain subprocesses of this script (``--worker NAME``), not ``multiprocessing``
children: PyTorch in a spawned ``multiprocessing`` child ran the corridor query 10-20x slower
than in a plain process at the same time here (11-13 s against 0.6-1.4 s, not understood). The
parent sends the same request to every worker in turn, call by call, so the machine's load hits
all alike.

1. latency and throughput of the forward at the shapes and batch sizes the stages use (a query
   photo at shorter side 512, batch 1; a corridor query, batch 1, what ``/localize`` runs; the
   builder's and the micro-batcher's batch of 8 corridor and Nordland frames), medians of
   ``--repeats``; the first call of each shape is timed apart (``torch.compile`` compiles there);
2. agreement: cosine of each runtime's descriptor to eager's, per descriptor (min and median);
3. retrieval with each runtime's descriptors (``--recall``: corridor, landmarks, nordland;
   not ``torch.compile``, which would compile every batch size the builder makes): R@1/5/10
   with counts, the ground truth the fixtures' coordinates (25 m);
4. memory: each worker's peak resident set, before its network was made and at the end.

    nice -n 5 .venv/bin/python benchmarks/bench_descriptor.py --data ../shared/data --out docs/bench/descriptor.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pickle
import platform
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_preprocess import recall  # noqa: E402

from index_builder.build import extract_dataset  # noqa: E402
from services.common.datasets import Dataset, load_dataset  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.descriptor.extractor import DescriptorExtractor  # noqa: E402
from services.descriptor.models import DEFAULT_MODEL, MODELS, build_model  # noqa: E402
from services.descriptor.runtime import OpenVINONetwork, TorchNetwork  # noqa: E402

REFERENCE = "torch eager"
RUNTIMES = (
    REFERENCE,
    "torch.compile",
    "torch.compile max-autotune-no-cudagraphs",
    "openvino",
    "openvino int8",
    "onnxruntime",
)
# NNCF's default calibration subset; a map smaller than this calibrates on all of its images
CALIBRATION_IMAGES = 300
# torch.compile compiles each new input shape (2+ minutes of CPU each here): it is timed on the
# request's shape alone, and its agreement read from that forward
COMPILED_CASES = ("corridor query, batch 1",)


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def load_fixture(data: Path, name: str, nordland: int) -> tuple[Dataset, Dataset]:
    db, queries = load_dataset(data / name / "database"), load_dataset(data / name / "queries")
    if name == "nordland":  # a contiguous stretch of both seasons, as bench_preprocess.py
        db.records, queries.records = db.records[:nordland], queries.records[:nordland]
    return db, queries


class ONNXRuntimeNetwork:
    """The network exported to ONNX (dynamic batch, height and width), run by ONNX Runtime."""

    runtime = "onnxruntime"

    def __init__(self, model: torch.nn.Module, threads: int):
        import onnxruntime

        self.dim = model.dim
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "descriptor.onnx"
            torch.onnx.export(
                model.eval(),
                (torch.zeros(1, 3, 64, 64),),
                path,
                input_names=["images"],
                output_names=["descriptors"],
                dynamic_axes={"images": {0: "batch", 2: "height", 3: "width"}},
                dynamo=False,
                opset_version=17,
            )
            options = onnxruntime.SessionOptions()
            options.intra_op_num_threads = threads
            self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        return self.session.run(None, {"images": batch.numpy()})[0]


def quantized_openvino(model: torch.nn.Module, calibration: Dataset, threads: int) -> OpenVINONetwork:
    """OpenVINO int8: NNCF's post-training quantisation of the converted network, calibrated on
    up to ``CALIBRATION_IMAGES`` of ``calibration``'s images (a map's own database) at the
    model's preprocessing."""
    import nncf

    preprocess = MODELS[DEFAULT_MODEL].preprocess
    step = max(1, len(calibration.records) // CALIBRATION_IMAGES)
    records = calibration.records[::step][:CALIBRATION_IMAGES]
    samples = [preprocess(read_image_file(calibration.root / r.path))[None].numpy() for r in records]
    quantized = nncf.quantize(OpenVINONetwork.convert(model), nncf.Dataset(samples), subset_size=len(samples))
    return OpenVINONetwork(quantized, model.dim, threads)


def make_network(name: str, model: torch.nn.Module, calibration: Dataset, threads: int):
    if name == REFERENCE:
        return TorchNetwork(model)
    if name.startswith("torch.compile"):
        mode = name.partition(" ")[2] or None
        network = TorchNetwork(model)
        network.model = torch.compile(model, mode=mode)
        return network
    if name == "openvino":
        return OpenVINONetwork(OpenVINONetwork.convert(model), model.dim, threads)
    if name == "openvino int8":
        return quantized_openvino(model, calibration, threads)
    if name == "onnxruntime":
        return ONNXRuntimeNetwork(model, threads)
    raise ValueError(f"unknown runtime {name}")


class Pipe:
    """Pickled messages over a pair of file descriptors (the workers' stdout is left to the
    libraries, which print progress there)."""

    def __init__(self, read_fd: int, write_fd: int):
        self.reader, self.writer = os.fdopen(read_fd, "rb"), os.fdopen(write_fd, "wb")

    def send(self, message) -> None:
        pickle.dump(message, self.writer, protocol=pickle.HIGHEST_PROTOCOL)
        self.writer.flush()

    def recv(self):
        return pickle.load(self.reader)


def start_worker(name: str, args) -> tuple[subprocess.Popen, Pipe]:
    to_worker_r, to_worker_w = os.pipe()
    from_worker_r, from_worker_w = os.pipe()
    command = [sys.executable, __file__, "--worker", name, "--fds", f"{to_worker_r},{from_worker_w}"]
    command += ["--data", str(args.data), "--nordland", str(args.nordland)]
    proc = subprocess.Popen(command, pass_fds=(to_worker_r, from_worker_w), stdout=subprocess.DEVNULL)
    os.close(to_worker_r)
    os.close(from_worker_w)
    return proc, Pipe(from_worker_r, to_worker_w)


def make_cases(data: Path) -> dict[str, torch.Tensor]:
    """The inputs each stage gives the network, at the default preprocessing."""
    preprocess = MODELS[DEFAULT_MODEL].preprocess
    photo = read_image_file(data / "landmarks" / "queries" / sorted(os.listdir(data / "landmarks" / "queries"))[0])
    corridor = load_dataset(data / "corridor" / "queries")
    nordland = load_dataset(data / "nordland" / "queries")
    return {
        "query photo, batch 1": torch.stack([preprocess(photo)]),
        "corridor query, batch 1": torch.stack([preprocess(read_image_file(corridor.root / corridor.records[0].path))]),
        "corridor frames, batch 8": torch.stack(
            [preprocess(read_image_file(corridor.root / r.path)) for r in corridor.records[:8]]
        ),
        "nordland frames, batch 8": torch.stack(
            [preprocess(read_image_file(nordland.root / r.path)) for r in nordland.records[:8]]
        ),
    }


def worker(name: str, conn: Pipe, data: Path, nordland: int) -> None:
    """One runtime in its own process, answering the parent's requests one at a time."""
    cases = make_cases(data)
    model, _ = build_model(DEFAULT_MODEL)
    threads = os.cpu_count() or 1
    base_rss = rss_mib()
    start = time.perf_counter()
    calibration = load_fixture(data, "corridor", nordland)[0]
    network = make_network(name, model, calibration, threads)
    setup_s = time.perf_counter() - start
    if name.startswith("torch.compile"):
        cases = {case: batch for case, batch in cases.items() if case in COMPILED_CASES}
    first_call_s = {}
    for case, batch in cases.items():  # warm-up; torch.compile compiles each new shape here
        t = time.perf_counter()
        network(batch)
        first_call_s[case] = time.perf_counter() - t
    conn.send(
        {"setup_s": setup_s, "first_call_s": first_call_s, "rss_before_network_mib": base_rss, "cases": list(cases)}
    )
    while True:
        message = conn.recv()
        if message[0] == "forward":
            batch = cases[message[1]]
            t = time.perf_counter()
            out = network(batch)
            conn.send((time.perf_counter() - t, np.asarray(out, dtype=np.float32)))
        elif message[0] == "extract":
            fixture = message[1]
            db, queries = load_fixture(data, fixture, nordland)
            recalibration_s = None
            if name == "openvino int8" and fixture != "corridor":  # calibrated on this map's database
                t = time.perf_counter()
                network = quantized_openvino(model, db, threads)
                recalibration_s = time.perf_counter() - t
            extractor = DescriptorExtractor(network, MODELS[DEFAULT_MODEL].preprocess)
            t = time.perf_counter()
            db_desc = extract_dataset(db, extractor, progress=False)
            q_desc = extract_dataset(queries, extractor, progress=False)
            seconds = time.perf_counter() - t
            conn.send((db_desc, q_desc, seconds / (len(db) + len(queries)), recalibration_s))
        elif message[0] == "rss":
            conn.send(rss_mib())
        else:
            return


def cosine_summary(out: np.ndarray, ref: np.ndarray) -> dict:
    cosine = (out * ref).sum(axis=1) / np.maximum(np.linalg.norm(out, axis=1) * np.linalg.norm(ref, axis=1), 1e-12)
    return {"min_cosine_to_eager": float(cosine.min()), "median_cosine_to_eager": float(np.median(cosine))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--runtimes", nargs="+", default=list(RUNTIMES), choices=RUNTIMES)
    ap.add_argument("--recall", nargs="*", default=["corridor", "landmarks"], help="fixtures to measure R@N on")
    ap.add_argument("--recall-runtimes", nargs="*", help="runtimes whose R@N is measured (default: all)")
    ap.add_argument("--nordland", type=int, default=300, help="frames of each Nordland season (a contiguous stretch)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--worker", choices=RUNTIMES, help=argparse.SUPPRESS)
    ap.add_argument("--fds", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.worker, Pipe(*map(int, args.fds.split(","))), args.data, args.nordland)
        return
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # run the clean-up below on kill
    if REFERENCE not in args.runtimes:
        args.runtimes.insert(0, REFERENCE)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load = [os.getloadavg()[0]]

    cases = make_cases(args.data)
    pipes, procs, setup = {}, [], {}
    for name in args.runtimes:
        proc, pipes[name] = start_worker(name, args)
        procs.append(proc)
    try:
        for name, conn in pipes.items():
            setup[name] = conn.recv()
            print(name, "ready", json.dumps(setup[name]), flush=True)
        load.append(os.getloadavg()[0])

        latency = {}
        for case, batch in cases.items():
            times: dict[str, list[float]] = {name: [] for name in pipes if case in setup[name]["cases"]}
            outputs = {}
            for _ in range(args.repeats):
                for name in times:  # interleaved: the machine's load hits all alike
                    pipes[name].send(("forward", case))
                    seconds, outputs[name] = pipes[name].recv()
                    times[name].append(seconds)
            eager = statistics.median(times[REFERENCE])
            latency[case] = {
                "input": list(batch.shape),
                **{
                    name: {
                        "median_ms": 1000 * statistics.median(ts),
                        "images_per_s": len(batch) / statistics.median(ts),
                        "speedup_vs_eager": eager / statistics.median(ts),
                        **cosine_summary(outputs[name], outputs[REFERENCE]),
                    }
                    for name, ts in times.items()
                },
            }
            load.append(os.getloadavg()[0])
            print(case, json.dumps(latency[case]), flush=True)

        retrieval = {}
        for fixture in args.recall:
            db, queries = load_fixture(args.data, fixture, args.nordland)
            retrieval[fixture] = {}
            reference = None
            for name in args.recall_runtimes or [n for n in pipes if not n.startswith("torch.compile")]:
                pipes[name].send(("extract", fixture))
                db_desc, q_desc, s_per_image, recalibration_s = pipes[name].recv()
                both = np.concatenate([db_desc, q_desc])
                reference = both if reference is None else reference
                retrieval[fixture][name] = {
                    "s_per_image": s_per_image,
                    **recall(db, queries, db_desc, q_desc),
                    "images": len(both),
                    **({"calibration_s": recalibration_s} if recalibration_s is not None else {}),
                    **cosine_summary(both, reference),
                }
                load.append(os.getloadavg()[0])
                print(fixture, name, json.dumps(retrieval[fixture][name]), flush=True)

        memory = {}
        for name, conn in pipes.items():
            conn.send(("rss",))
            memory[name] = {"before_network_mib": setup[name]["rss_before_network_mib"], "peak_mib": conn.recv()}
    finally:
        for conn in pipes.values():
            with contextlib.suppress(OSError):  # a worker that died has closed its end
                conn.send(("quit",))
        for proc in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:  # interrupted mid-call: leave no worker behind
                proc.kill()

    report = {
        "command": " ".join(sys.argv),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} "
        f"({os.cpu_count()} threads), one process per runtime",
        "load_average_1min": {"min": min(load), "max": max(load)},
        "started": started,
        "ended": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "setup": {name: {k: v for k, v in s.items() if k != "rss_before_network_mib"} for name, s in setup.items()},
        "latency": latency,
        "retrieval": retrieval,
        "memory": memory,
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
