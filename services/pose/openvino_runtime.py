"""OpenVINO execution of the dense-feature networks (the default runtime of :class:`DenseFeatures`).

On this project's 2-core CPU, EfficientNet-Lite0 up to ``s8``/``s16`` on a batch of MCLoc renders
runs 3-9x faster under OpenVINO than in torch eager, most of all under load (torch's intra-op
threads degrade badly when the cores are shared; ``docs/pose.md`` has the measurement). The
torch module stays the reference: the OpenVINO graph is converted from it, feature maps agree
to a cosine of 0.9999 (``tests/test_pose_features.py``).

A network is converted once per (levels, height, width), because EfficientNet's "same" padding
is computed from the input size in Python and is baked into the trace; the batch dimension
stays dynamic so the pool re-scores (1-4 poses) and the steps (12-24 candidates) share one
compiled graph. A conversion takes a few seconds (the first query of a process pays it for
every stage of its preset; :meth:`OpenVinoLevels.prepare` does it ahead of time).

A batch runs as one chunk per core, each on its own single-thread stream, in parallel, rather
than the whole batch on one stream whose every layer is split over the cores: the same maps
for 20-25 % less CPU time per step (one step's batch, 2 cores: ``docs/pose.md``), the
threads no longer waiting for each other at every layer.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.common.errors import InvalidOption
from services.common.threads import usable_cores
from services.descriptor.runtime import OPENVINO_F32, openvino
from services.pose.int8 import quantize

ov = openvino()


def check_precision_runs_here(precision: str, core: ov.Core | None = None) -> None:
    """``bf16`` is asked for by name and only where the CPU computes it natively (AVX512_BF16,
    AMX): elsewhere OpenVINO would run f32 under the bf16 name, and the schedule would claim speed
    and scores it does not have. Refused then, saying why; f32 and int8 run everywhere."""
    if precision != "bf16":
        return
    capabilities = (core or ov.Core()).get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    if "BF16" not in capabilities:
        raise InvalidOption(
            "bf16 features need a CPU that computes bf16 natively (AVX512_BF16 or AMX); this one offers "
            f"{list(capabilities)}: use a schedule whose stages are f32 or int8 (the cpu preset)"
        )


def _precision_config(precision: str) -> dict:
    """The compile option for a stage's feature precision (int8 graphs keep their quantised
    layers; the rest of them is f32)."""
    return {"INFERENCE_PRECISION_HINT": "bf16"} if precision == "bf16" else OPENVINO_F32


class _NormalisedLevels(nn.Module):
    """The backbone up to the deepest of ``levels``, its maps L2-normalised over channels, in one graph."""

    def __init__(self, model: nn.Module, levels: Sequence[str]):
        super().__init__()
        self.model, self.levels = model, list(levels)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        maps = self.model.forward_levels(x, self.levels)
        return tuple(F.normalize(maps[level], dim=1) for level in self.levels)


class OpenVinoLevels:
    """Compiled OpenVINO graphs of one torch backbone, one per (levels, height, width).

    ``streams``: chunks of a batch run side by side, one thread each (default: one per core this process may use);
    1 runs the batch as one inference spread over every core (vloc's configuration before)."""

    def __init__(self, model: nn.Module, streams: int | None = None):
        self.model = model
        self.streams = streams or usable_cores()
        self._core = ov.Core()
        self._compiled: dict[tuple[tuple[str, ...], int, int], ov.CompiledModel] = {}
        self._lock = threading.Lock()
        # Python threads around synchronous requests (which release the GIL), not OpenVINO's
        # AsyncInferQueue, whose callbacks deadlocked freeing a compiled model (docs/speed.md)
        self._pool = ThreadPoolExecutor(self.streams, thread_name_prefix="openvino-levels")

    def prepare(
        self,
        levels: Sequence[str],
        height: int,
        width: int,
        precision: str = "f32",
        calibration: Callable[[], list[np.ndarray]] | None = None,
    ) -> ov.CompiledModel:
        """The compiled graph for this input size and feature precision (``f32``, ``bf16``,
        ``int8``); for int8, ``calibration`` gives the inputs NNCF calibrates on (asked for only
        when the graph is not compiled yet)."""
        key = (tuple(levels), int(height), int(width), precision)
        with self._lock:
            if key not in self._compiled:
                check_precision_runs_here(precision, self._core)  # before the trace and conversion
                example = torch.zeros(1, 3, height, width)
                with torch.no_grad(), warnings.catch_warnings():
                    # the tracer warns that the padding arithmetic is constant-folded (it is meant to
                    # be) and that torch.jit is deprecated (OpenVINO's frontend still reads its graphs)
                    warnings.simplefilter("ignore", torch.jit.TracerWarning)
                    warnings.simplefilter("ignore", DeprecationWarning)
                    traced = torch.jit.trace(_NormalisedLevels(self.model, levels).eval(), example)
                    graph = ov.convert_model(traced, example_input=example)
                graph.reshape([-1, 3, height, width])
                if precision == "int8":
                    graph = quantize(graph, calibration())
                if self.streams == 1:  # the whole batch as one inference, every layer over every core
                    config = {"PERFORMANCE_HINT": "LATENCY"}
                else:  # one single-thread stream per chunk; __call__ runs the chunks side by side
                    config = {"PERFORMANCE_HINT": "THROUGHPUT", "NUM_STREAMS": self.streams}
                    config["INFERENCE_NUM_THREADS"] = self.streams
                self._compiled[key] = self._core.compile_model(graph, "CPU", {**config, **_precision_config(precision)})
            return self._compiled[key]

    def __call__(
        self,
        x: np.ndarray,
        levels: Sequence[str],
        precision: str = "f32",
        calibration: Callable[[], list[np.ndarray]] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Unit-normalised maps ``{level: (N, C, h, w)}`` for a normalised float32 batch (N, 3, H, W)."""
        compiled = self.prepare(levels, x.shape[2], x.shape[3], precision, calibration)

        def run(chunk: np.ndarray) -> list[np.ndarray]:
            request = compiled.create_infer_request()  # one per call: concurrent refinements stay independent
            request.infer({0: chunk})
            return [request.get_output_tensor(i).data.copy() for i in range(len(levels))]

        chunks = [chunk for chunk in np.array_split(x, min(self.streams, len(x))) if len(chunk)]
        outputs = list(self._pool.map(run, chunks)) if len(chunks) > 1 else [run(chunks[0])]
        return {level: torch.from_numpy(np.concatenate([out[i] for out in outputs])) for i, level in enumerate(levels)}
