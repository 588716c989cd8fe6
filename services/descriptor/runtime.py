"""What runs a descriptor network: OpenVINO (the default, the fastest measured on the CPU,
docs/speed.md) or PyTorch eager (the reference, and the path to a CUDA device).

Both take a normalised ``(B, 3, H, W)`` float batch and give ``(B, D)`` float32 descriptors.
The OpenVINO network is the PyTorch one traced once with dynamic batch, height and width (the
backbones keep their padding and pooling in shape operations for that), so every input size
gives the reference's descriptor (cosine >= 0.999, ``tests/test_descriptor_runtime.py``). A map
carries the converted network (``descriptor.xml`` / ``.bin``), written by the builder; a map
built before carries none and is converted when it is loaded, once per process and model.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.common.config import RUNTIMES, Settings
from services.common.threads import usable_cores

log = logging.getLogger("vloc.descriptor")
# the size traced; any other size runs through the same graph
_EXAMPLE = (1, 3, 64, 64)


def openvino():
    """The ``openvino`` module, its telemetry switched off first: its converter reports usage to
    Intel unless told not to, and vloc makes no calls out. Every OpenVINO user in vloc imports it
    through here (the descriptor and MCLoc's dense features)."""
    os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")
    import openvino as ov

    return ov


# Every OpenVINO graph vloc compiles computes in f32: on a CPU with AVX512_BF16 or AMX (AMD Zen 4,
# Intel Sapphire Rapids) OpenVINO's default is bf16, which on such a machine broke the agreement
# with the torch reference (descriptor cosine >= 0.999, MCLoc's scores) and would make a map
# describe its images differently on the machine that built it and the one that serves it.
# (MCLoc's int8 stages keep their int8 layers; the rest of their graph is f32 too.)
OPENVINO_F32 = {"INFERENCE_PRECISION_HINT": "f32"}


def torch_device(device: str) -> torch.device:
    """``device`` (the setting ``VLOC_DEVICE``: ``cpu``, ``cuda``, ``cuda:N``) as a torch device,
    for every PyTorch network in vloc (the descriptor, XFeat, LighterGlue, MCLoc features). A CUDA device this
    torch cannot see is refused with the reason, never replaced by the CPU: a server asked for
    the GPU that silently ran on the CPU would be far slower than its operator planned for."""
    resolved = torch.device(device)
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(
                f"VLOC_DEVICE={device}, but this torch ({torch.__version__}) sees no CUDA device; "
                "install a CUDA build of torch on a machine with a GPU, or use VLOC_DEVICE=cpu"
            )
        if (resolved.index or 0) >= torch.cuda.device_count():
            raise RuntimeError(
                f"VLOC_DEVICE={device}, but this machine has {torch.cuda.device_count()} CUDA device(s) "
                f"(cuda:0..cuda:{torch.cuda.device_count() - 1})"
            )
    return resolved


def check_runtime_device(runtime: str, device: str, network: str) -> None:
    """OpenVINO runs on the CPU here: asking it for another device is refused with the way out."""
    if runtime == "openvino" and device != "cpu":
        raise ValueError(
            f"VLOC_RUNTIME=openvino runs on the CPU, but VLOC_DEVICE={device}: "
            f"set VLOC_RUNTIME=torch to run {network} on the GPU"
        )


class TorchNetwork:
    """PyTorch eager on ``device``: the reference every other runtime is compared with."""

    runtime = "torch"

    def __init__(self, model: nn.Module, device: str = "cpu"):
        self.device = torch_device(device)
        self.model = model.eval().to(self.device)
        self.dim = model.dim

    @torch.inference_mode()
    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        batch = batch.to(self.device).contiguous(memory_format=torch.channels_last)
        return self.model(batch).float().cpu().numpy()


class OpenVINONetwork:
    """The network compiled by OpenVINO for the CPU, shapes dynamic.

    Every image runs as its own inference: OpenVINO 2026.5's CPU plugin gives wrong
    descriptors for the later images of a dynamic-shape batch run on several threads (images
    5-8 of 8 corridor frames at 640x480: cosine 0.991 to the reference; one thread, or batch 1,
    are exact; docs/speed.md). An image that finds the network idle runs on every core (the
    latency model); one that finds others running or waiting, and every image of a batch, runs
    as a single-thread stream on one core (the throughput model). Splitting one forward over
    the cores costs a quarter more CPU than running it on one (docs/speed.md), so under
    concurrency one core per image answers more requests; ``CoreBudget`` keeps the threads of
    all inferences together to the cores.
    """

    runtime = "openvino"

    def __init__(self, ov_model, dim: int, threads: int | None = None):
        ov = openvino()

        cores = threads or usable_cores()
        core = ov.Core()
        self.ov_model = ov_model
        self.latency = core.compile_model(
            ov_model, "CPU", {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": cores, **OPENVINO_F32}
        )
        throughput = {"NUM_STREAMS": cores, "INFERENCE_NUM_THREADS": cores, "PERFORMANCE_HINT": "THROUGHPUT"}
        self.streams = core.compile_model(ov_model, "CPU", {**throughput, **OPENVINO_F32})
        self._latency_requests, self._stream_requests = _InferRequests(self.latency), _InferRequests(self.streams)
        self.cores = _core_budget(cores)
        self._pool = ThreadPoolExecutor(cores, thread_name_prefix="openvino")
        self.dim = dim

    @staticmethod
    def convert(model: nn.Module):
        """Trace ``model`` once into an OpenVINO model with dynamic batch, height and width."""
        ov = openvino()

        start = time.perf_counter()
        with torch.no_grad():
            ov_model = ov.convert_model(
                model.eval(), example_input=torch.zeros(_EXAMPLE), input=[ov.PartialShape([-1, 3, -1, -1])]
            )
        log.info("converted the descriptor network to OpenVINO in %.1f s", time.perf_counter() - start)
        return ov_model

    @staticmethod
    def read(xml: Path, weights: Path):
        ov = openvino()

        return ov.Core().read_model(xml, weights)

    def save(self, xml: Path) -> None:
        """Write ``xml`` and its weights beside it (same name, ``.bin``), in float32 as traced."""
        ov = openvino()

        ov.save_model(self.ov_model, xml, compress_to_fp16=False)

    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        images = batch.numpy()
        if len(images) == 1:
            return self._infer(images, may_take_every_core=True)
        # Python threads around synchronous requests (which release the GIL), not OpenVINO's
        # AsyncInferQueue: its Python callbacks deadlock the executor's join when a compiled
        # model is freed
        rows = self._pool.map(
            lambda i: self._infer(images[i : i + 1], may_take_every_core=False)[0], range(len(images))
        )
        return np.stack(list(rows))

    def _infer(self, image: np.ndarray, may_take_every_core: bool) -> np.ndarray:
        with self.cores.hold(may_take_every_core) as every_core:
            return (self._latency_requests if every_core else self._stream_requests).infer(image)


class CoreBudget:
    """The cores the network's inferences share: a latency inference holds every core, a
    stream inference one. A caller may take every core only when all are free and nobody is
    waiting (a lone request keeps its latency); otherwise it waits for one core, in the order
    the callers came (a request in the queue is never overtaken, so none waits past its turn),
    and requests that queue behind others run one per core. OpenVINO bounds the streams of one
    compiled model to their number, but knows nothing of the other model: without the budget a
    latency inference would run its threads beside two streams, three or four threads on two
    cores."""

    def __init__(self, cores: int):
        self.count = cores
        self._free = cores
        self._tickets = 0  # handed to every caller that waits for a core
        self._served = 0  # the ticket whose turn it is
        self._changed = threading.Condition()

    @property
    def waiting(self) -> int:
        return self._tickets - self._served

    @contextmanager
    def hold(self, may_take_every_core: bool) -> Iterator[bool]:
        """Hold every core (yields True) or one (yields False) until the block ends."""
        with self._changed:
            every_core = may_take_every_core and self._free == self.count and self.waiting == 0
            if every_core:
                self._free = 0
            else:
                ticket = self._tickets
                self._tickets += 1
                self._changed.wait_for(lambda: self._free > 0 and self._served == ticket)
                self._served += 1
                self._free -= 1
                self._changed.notify_all()  # the next ticket may take another free core
        try:
            yield every_core
        finally:
            with self._changed:
                self._free += self.count if every_core else 1
                self._changed.notify_all()


_budgets: dict[int, CoreBudget] = {}  # core count -> the budget every network of the process shares
_budgets_lock = threading.Lock()


def _core_budget(cores: int) -> CoreBudget:
    """The process's one budget for ``cores``: the networks of maps built with different models
    run on the same cores, so they take turns on them together."""
    with _budgets_lock:
        return _budgets.setdefault(cores, CoreBudget(cores))


class _InferRequests:
    """The infer requests of one compiled model, kept for reuse: a new request allocates its
    buffers, on every call before (docs/speed.md). A request serves one thread at a time; there
    are as many as callers were ever concurrent."""

    def __init__(self, compiled):
        self.compiled = compiled
        self._idle: queue.SimpleQueue = queue.SimpleQueue()

    def infer(self, images: np.ndarray) -> np.ndarray:
        try:
            request = self._idle.get_nowait()
        except queue.Empty:
            request = self.compiled.create_infer_request()
        try:
            # a copy: the output tensor is the request's own buffer, overwritten by its next call
            return np.array(request.infer([images])[0], dtype=np.float32)
        finally:
            self._idle.put(request)


_converted: dict[str, object] = {}  # model key -> OpenVINO model: one conversion per process


def make_network(
    model: nn.Module,
    key: str,
    runtime: str | None = None,
    exported: tuple[Path, Path] | None = None,
    settings: Settings | None = None,
) -> TorchNetwork | OpenVINONetwork:
    """The network of ``model`` on ``runtime`` (default: the setting ``VLOC_RUNTIME``).

    ``key`` names the model and its configuration (the map manifest's model entry);
    ``exported`` is a converted network to read instead of converting (a map's ``descriptor.xml``
    and its weights).
    """
    settings = settings or Settings()
    runtime = runtime or settings.runtime
    if runtime not in RUNTIMES:
        raise ValueError(f"unknown descriptor runtime '{runtime}'; choose from {RUNTIMES}")
    if runtime == "torch":
        return TorchNetwork(model, settings.device)
    check_runtime_device(runtime, settings.device, "the descriptor")
    if exported is not None:
        ov_model = OpenVINONetwork.read(*exported)
    else:
        if key not in _converted:
            _converted[key] = OpenVINONetwork.convert(model)
        ov_model = _converted[key]
    return OpenVINONetwork(ov_model, model.dim, settings.torch_threads)
