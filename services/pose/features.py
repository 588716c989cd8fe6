"""Dense feature pyramids for render-and-compare, and the MCLoc score.

Backbones (from :mod:`services.descriptor.backbones`, plain PyTorch):

* ``efficientnet_lite0``: ImageNet weights shipped in a wheel, levels ``s4`` (24 ch, stride 4),
  ``s8`` (40, 8), ``s16`` (112, 16), ``s32`` (320, 32). Works out of the box.
* ``resnet18``: levels ``layer1`` (64, 4), ``layer2`` (128, 8), ``layer3`` (256, 16), the
  thesis' choice. No weights ship with vloc: pass a local checkpoint in torchvision layout
  (``conv1.weight``, ``layer3.0.bn1.bias``) or CosPlace layout (``backbone.0.weight``), as a bare
  state dict or under ``model_state_dict``, with or without a ``module.`` prefix.

Only the layers up to the deepest requested level run. Features are L2-normalised over
channels; the score of a rendering is the mean over pixels of the Euclidean distance between
its unit feature vectors and the query's (0 = identical, 2 = opposite; lower is better).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from services.common.config import RUNTIMES
from services.common.errors import InvalidOption, ModelWeightsError
from services.descriptor.backbones import EfficientNetLite0, ResNet, torchvision_to_trunk_keys
from services.descriptor.runtime import check_runtime_device, torch_device
from services.pose.int8 import calibration_views, check_precision
from services.pose.openvino_runtime import OpenVinoLevels

log = logging.getLogger("vloc.pose")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONES = ("efficientnet_lite0", "resnet18")
RESNET18_LEVELS = ("layer1", "layer2", "layer3")  # layer4 (stride 32) is too coarse to align poses


def _unwrap_state_dict(state) -> dict[str, torch.Tensor]:
    if isinstance(state, dict) and "model_state_dict" in state and isinstance(state["model_state_dict"], dict):
        state = state["model_state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelWeightsError("the checkpoint is not a state dict of tensors (nor one under 'model_state_dict')")
    return {(k[len("module.") :] if k.startswith("module.") else k): v for k, v in state.items()}


def resnet18_trunk_state(state) -> dict[str, torch.Tensor]:
    """Map a torchvision- or CosPlace-layout ResNet-18 checkpoint onto trunk indices
    (``0.weight`` .. ``6.1.bn2.bias``); layer4, classifier and aggregation keys are dropped."""
    state = _unwrap_state_dict(state)
    if any(k.startswith("backbone.") for k in state):  # CosPlace / EigenPlaces
        state = {k[len("backbone.") :]: v for k, v in state.items() if k.startswith("backbone.")}
    elif any(k.startswith(("conv1.", "layer1.")) for k in state):  # torchvision
        state = torchvision_to_trunk_keys(state)
    deepest = 4 + len(RESNET18_LEVELS) - 1  # trunk index of layer3
    return {k: v for k, v in state.items() if k.split(".", 1)[0].isdigit() and int(k.split(".", 1)[0]) <= deepest}


def load_resnet18(weights_path: str | Path | None) -> ResNet:
    """ResNet-18 up to layer3 with weights from a local checkpoint (see module docstring)."""
    if weights_path is None:
        raise ModelWeightsError(
            "the resnet18 feature backbone needs a local checkpoint (torchvision ImageNet "
            "'resnet18-*.pth' or a CosPlace ResNet18 '.pth'); pass its path, or use the "
            "'efficientnet_lite0' backbone whose weights ship with vloc"
        )
    path = Path(weights_path)
    if not path.is_file():
        raise ModelWeightsError(f"ResNet-18 checkpoint {path} does not exist")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle errors, truncated files
        raise ModelWeightsError(f"cannot read the checkpoint {path}: {exc}") from exc
    model = ResNet("resnet18", last_layer=len(RESNET18_LEVELS))
    state = resnet18_trunk_state(raw)
    result = model.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.endswith("num_batches_tracked")]
    if missing or result.unexpected_keys:
        raise ModelWeightsError(
            f"{path.name} does not fit ResNet-18: missing {missing[:8]}{'...' if len(missing) > 8 else ''}, "
            f"unexpected {result.unexpected_keys[:8]}{'...' if len(result.unexpected_keys) > 8 else ''}",
            missing=missing,
            unexpected=result.unexpected_keys,
        )
    return model


class DenseFeatures:
    """A frozen CNN that turns RGB images into L2-normalised feature maps at named levels.

    ``runtime``: ``openvino`` (default: 3-9x faster on the CPU, see ``openvino_runtime.py``) or
    ``torch`` (eager, the reference the OpenVINO graphs are converted from). ``device``
    (``VLOC_DEVICE``: ``cpu``, ``cuda``, ``cuda:N``) is where torch runs it; OpenVINO is CPU only,
    and a CUDA device that torch cannot see is refused rather than replaced by the CPU.
    ``streams``: OpenVINO's parallel chunks of a batch (default one per core; see
    ``openvino_runtime.py``)."""

    def __init__(
        self,
        backbone: str = "efficientnet_lite0",
        weights_path: str | Path | None = None,
        runtime: str = "openvino",
        device: str = "cpu",
        streams: int | None = None,
    ):
        if runtime not in RUNTIMES:
            raise InvalidOption(f"unknown feature runtime {runtime!r}; choose one of {list(RUNTIMES)}")
        check_runtime_device(runtime, device, "MCLoc's dense features")
        self.device = torch_device(device)
        if backbone == "efficientnet_lite0":
            self.model = EfficientNetLite0(weights_path=weights_path)
            self.levels = {
                name: (ch, stride)
                for name, (_, ch, stride) in EfficientNetLite0.levels.items()
                if name in ("s4", "s8", "s16", "s32")
            }
        elif backbone == "resnet18":
            self.model = load_resnet18(weights_path)
            self.levels = {name: spec[1:] for name, spec in self.model.levels.items()}
        else:
            raise InvalidOption(f"unknown feature backbone {backbone!r}; choose one of {list(BACKBONES)}")
        self.backbone = backbone
        self.model.eval().to(self.device, memory_format=torch.channels_last)
        self.runtime = runtime
        self._openvino = OpenVinoLevels(self.model, streams) if runtime == "openvino" else None
        self._mean = np.float32(255.0) * np.array(IMAGENET_MEAN, dtype=np.float32)  # per channel, HWC order
        self._std = np.float32(255.0) * np.array(IMAGENET_STD, dtype=np.float32)
        self._warned_torch_f32 = False

    def check_level(self, level: str) -> None:
        if level not in self.levels:
            raise InvalidOption(f"feature level {level!r} is not one of {self.backbone}'s {list(self.levels)}")

    def prepare(self, level: str, height: int, width: int, precision: str = "f32") -> None:
        """Make ready what the runtime needs to run ``level`` at this input size (OpenVINO: its
        graph, converted once per size, and quantised for int8), so that the first query at that
        size does not pay it."""
        self.check_level(level)
        if self._openvino is not None:
            self._openvino.prepare([level], height, width, precision, self._calibration(precision, height, width))

    def _normalise(self, images: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) -> the network's float32 (N, 3, H, W)."""
        # in numpy: small torch ops wait on torch's thread pool, which costs tens of ms each
        # when other processes share the cores
        x = (images.astype(np.float32) - self._mean) / self._std
        return np.ascontiguousarray(x.transpose(0, 3, 1, 2))

    def _calibration(self, precision: str, height: int, width: int) -> Callable[[], list[np.ndarray]] | None:
        """For int8, the inputs its graph at this size is calibrated on (see int8.py); else None."""
        if check_precision(precision) == "f32":
            return None
        if self._openvino is None:
            if not self._warned_torch_f32:
                log.warning("%s features run on OpenVINO only: the torch runtime computes them in f32", precision)
                self._warned_torch_f32 = True
            return None
        if precision != "int8":
            return None

        def inputs() -> list[np.ndarray]:
            views = [cv2.resize(view, (width, height), interpolation=cv2.INTER_AREA) for view in calibration_views()]
            return [self._normalise(view[None]) for view in views]

        return inputs

    @torch.inference_mode()
    def __call__(
        self,
        images: np.ndarray | torch.Tensor,
        levels: Sequence[str] | str,
        batch_size: int = 32,
        precision: str = "f32",
    ) -> dict[str, torch.Tensor]:
        """Feature maps ``{level: (N, C, h, w) float32}``, unit length over C, for uint8 RGB
        images (N, H, W, 3) or one image (H, W, 3); ``precision`` ``int8`` runs the quantised
        OpenVINO graphs, ``bf16`` OpenVINO's bf16 kernels (CPUs with AVX512_BF16 or AMX only)."""
        levels = [levels] if isinstance(levels, str) else list(levels)
        for level in levels:
            self.check_level(level)
        images = images.numpy() if isinstance(images, torch.Tensor) else np.asarray(images, dtype=np.uint8)
        if images.ndim == 3:
            images = images[None]
        out: dict[str, list[torch.Tensor]] = {level: [] for level in levels}
        calibration = self._calibration(precision, images.shape[1], images.shape[2])
        for start in range(0, len(images), batch_size):
            x = self._normalise(images[start : start + batch_size])
            if self._openvino is not None:
                maps = self._openvino(x, levels, precision, calibration)
            else:
                x = torch.from_numpy(x).to(self.device).contiguous(memory_format=torch.channels_last)
                # back on the CPU: the score is numpy (see feature_distance)
                maps = {k: F.normalize(v, dim=1).cpu() for k, v in self.model.forward_levels(x, levels).items()}
            for level in levels:
                out[level].append(maps[level])
        return {level: torch.cat(chunks) if len(chunks) > 1 else chunks[0] for level, chunks in out.items()}


def feature_distance(query: torch.Tensor, renders: torch.Tensor) -> torch.Tensor:
    """MCLoc score per render: mean over pixels of ``||f_q(h, w) - f_r(h, w)||``.

    ``query`` is (C, h, w) or (1, C, h, w), ``renders`` (N, C, h, w), both unit-normalised over
    C, so the distance is ``sqrt(2 - 2 cos)`` computed from the dot product (no (N, C, h, w)
    difference tensor). Computed in numpy: on these small maps torch's thread pool costs 30-50 ms
    per call when other processes share the cores, numpy's einsum 0.1 ms."""
    if query.ndim == 4:
        query = query[0]
    cosine = np.einsum("nchw,chw->nhw", renders.numpy(), query.numpy())
    return torch.from_numpy(np.sqrt(np.clip(2.0 - 2.0 * cosine, 0.0, None)).mean(axis=(1, 2)))
