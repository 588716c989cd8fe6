"""Test-time preprocessing, explicit because users keep asking what size the model saw.

Modes (thesis ch. 3.4.8):

* ``none``: the image as it is (optionally capped at ``max_side``),
* ``shorter_side``: keep the aspect ratio, shorter side = ``size``,
* ``hard_resize``: exactly ``size`` x ``size`` (or ``height`` x ``width``), aspect ignored,
* ``center_crop``: shorter side = ``size``, then the central ``size`` x ``size`` square.

Then RGB to float, ImageNet mean (0.485, 0.456, 0.406) / std (0.229, 0.224, 0.225).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
MODES = ("none", "shorter_side", "hard_resize", "center_crop")


@dataclass(frozen=True)
class Preprocess:
    mode: str = "shorter_side"
    size: int = 512
    width: int | None = None  # hard_resize only: a non-square target
    max_side: int = 1024  # cap for mode "none" so a 40 MP upload cannot stall the CPU

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown preprocessing mode '{self.mode}'; choose from {MODES}")
        if self.size < 32:
            raise ValueError(f"preprocessing size must be at least 32 pixels, got {self.size}")

    def to_dict(self) -> dict:
        return asdict(self)

    def output_shape(self, height: int, width: int) -> tuple[int, int]:
        if self.mode == "hard_resize":
            return self.size, self.width or self.size
        if self.mode == "center_crop":
            return self.size, self.size
        target = self.size if self.mode == "shorter_side" else min(self.max_side, max(height, width))
        scale = target / (min(height, width) if self.mode == "shorter_side" else max(height, width))
        if self.mode == "none" and scale >= 1:
            return height, width
        return max(1, round(height * scale)), max(1, round(width * scale))

    def resize(self, rgb: np.ndarray) -> np.ndarray:
        height, width = rgb.shape[:2]
        if self.mode == "center_crop":
            scale = self.size / min(height, width)
            h, w = max(self.size, round(height * scale)), max(self.size, round(width * scale))
            resized = _resize(rgb, h, w)
            top, left = (h - self.size) // 2, (w - self.size) // 2
            return resized[top:top + self.size, left:left + self.size]
        h, w = self.output_shape(height, width)
        return rgb if (h, w) == (height, width) else _resize(rgb, h, w)

    def __call__(self, rgb: np.ndarray) -> torch.Tensor:
        """``HxWx3`` uint8 RGB -> normalised ``3xhxw`` float tensor."""
        resized = self.resize(rgb).astype(np.float32) / 255.0
        return torch.from_numpy(((resized - MEAN) / STD).transpose(2, 0, 1).copy())


def _resize(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
    shrinking = height * width < rgb.shape[0] * rgb.shape[1]
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
