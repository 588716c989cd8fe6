"""Test-time preprocessing, explicit because users keep asking what size the model saw.

Modes (thesis ch. 3.4.8):

* ``none``: the image as it is (optionally capped at ``max_side``),
* ``shorter_side``: keep the aspect ratio, shorter side = ``size``, but never more than
  ``max_upscale`` times the input's own (``None``: no bound, what maps built before the bound
  existed record by leaving it out),
* ``hard_resize``: exactly ``size`` x ``size`` (or ``height`` x ``width``), aspect ignored,
* ``center_crop``: shorter side = ``size``, then the central ``size`` x ``size`` square.

Then RGB to float, ImageNet mean (0.485, 0.456, 0.406) / std (0.229, 0.224, 0.225).

Every output is bounded before it is allocated: an upload's size is limited, but a resize can
multiply it (a 16 x 100,000 strip at shorter side 512 would be 512 x 3.2M pixels). The longer
side never exceeds ``MAX_ASPECT x size`` (``max_side`` for ``none``), and ``center_crop`` crops
before it resizes.

:func:`query_views` makes the views of a query's pre-processing options
(:mod:`services.contracts.query_processing`) from the map's preprocessing and its database
images' size; they crop before they resize too, and enlarge no more than ``max_upscale``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch

from services.contracts.query_processing import MULTI_SCALES

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
MODES = ("none", "shorter_side", "hard_resize", "center_crop")
# (v / 255 - mean) / std of every uint8 value v, per channel, in the float32 arithmetic that
# normalising the image takes: looking the pixels up gives the same bits in one pass over the
# image instead of five (convert, scale, subtract, divide, transpose): 2x faster per request
# (docs/speed.md)
NORMALISED = ((np.arange(256, dtype=np.float32)[:, None] / 255.0 - MEAN) / STD).T.copy()
# shorter_side keeps the aspect ratio up to this; a wider image is shrunk until its longer side
# fits, so the output never exceeds MAX_ASPECT x size^2 pixels (1 MP at 512)
MAX_ASPECT = 4


@dataclass(frozen=True)
class Preprocess:
    mode: str = "shorter_side"
    size: int = 512
    width: int | None = None  # hard_resize only: a non-square target
    max_side: int = 1024  # cap for mode "none" so a 40 MP upload cannot stall the CPU
    # shorter_side only: the most an image is enlarged; 1.0 never invents pixels the input does
    # not have. None (the default of this type, so that old manifests read as they were built)
    # enlarges a 64x32 frame to 1024x512
    max_upscale: float | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown preprocessing mode '{self.mode}'; choose from {MODES}")
        if self.size < 32:
            raise ValueError(f"preprocessing size must be at least 32 pixels, got {self.size}")
        if self.max_upscale is not None:
            if self.mode != "shorter_side":
                raise ValueError(f"max_upscale bounds mode 'shorter_side' only, not '{self.mode}'")
            if not self.max_upscale >= 1.0:
                raise ValueError(f"max_upscale must be at least 1 (1: never enlarge), got {self.max_upscale}")

    def to_dict(self) -> dict:
        return asdict(self)

    def output_shape(self, height: int, width: int) -> tuple[int, int]:
        if self.mode == "hard_resize":
            return self.size, self.width or self.size
        if self.mode == "center_crop":
            return self.size, self.size
        if self.mode == "shorter_side":
            scale = min(self.size / min(height, width), MAX_ASPECT * self.size / max(height, width))
            if self.max_upscale is not None:
                scale = min(scale, self.max_upscale)
        else:
            scale = min(1.0, self.max_side / max(height, width))
            if scale == 1.0:
                return height, width
        return max(1, round(height * scale)), max(1, round(width * scale))

    def resize(self, rgb: np.ndarray) -> np.ndarray:
        height, width = rgb.shape[:2]
        if self.mode == "center_crop":
            # the central square first, then the resize: the same pixels as resizing the whole
            # image to shorter side ``size`` and cropping, without allocating the whole image
            side = min(height, width)
            top, left = (height - side) // 2, (width - side) // 2
            return _resize(rgb[top : top + side, left : left + side], self.size, self.size)
        h, w = self.output_shape(height, width)
        return rgb if (h, w) == (height, width) else _resize(rgb, h, w)

    def __call__(self, rgb: np.ndarray) -> torch.Tensor:
        """``HxWx3`` uint8 RGB -> normalised ``3xhxw`` float tensor."""
        if rgb.dtype != np.uint8:
            raise TypeError(f"preprocessing takes a uint8 RGB image, not {rgb.dtype}")
        return normalise(self.resize(rgb))


def normalise(rgb: np.ndarray) -> torch.Tensor:
    """``HxWx3`` uint8 RGB, already resized -> the network's normalised ``3xHxW`` float input."""
    out = np.empty((3, *rgb.shape[:2]), dtype=np.float32)
    for channel in range(3):
        np.take(NORMALISED[channel], rgb[:, :, channel], out=out[channel])
    return torch.from_numpy(out)


def query_views(
    rgb: np.ndarray, preprocess: Preprocess, views: str, database_hw: tuple[int, int] | None = None
) -> list[np.ndarray]:
    """The resized uint8 views of ``rgb`` for a pre-processing option's ``views`` (``single``,
    ``hard_resize``, ``central_crop``, ``five_crops``, ``multi_scale``).

    The database images' network input is ``preprocess`` applied to ``database_hw`` (their
    height, width): hard resize and the crops are sized to it, as the thesis sizes them to the
    database's dimensions. Each view is a region of the query's own pixels resized to its
    target, the target shrunk where that would enlarge the region more than ``max_upscale``."""
    if views == "single":
        return [preprocess.resize(rgb)]
    height, width = rgb.shape[:2]
    if views == "multi_scale":
        base_h, base_w = preprocess.output_shape(height, width)
        sizes = dict.fromkeys(
            _bounded(preprocess, height, width, round(base_h * s), round(base_w * s)) for s in MULTI_SCALES
        )  # a scale the bound collapses onto another is extracted once
        return [_resize(rgb, h, w) for h, w in sizes]
    if database_hw is None:
        raise ValueError(f"'{views}' is sized to the database images; the map does not record their size")
    target_h, target_w = preprocess.output_shape(*database_hw)
    if views == "hard_resize":
        return [_resize(rgb, *_bounded(preprocess, height, width, target_h, target_w))]
    if views == "central_crop":
        # the largest centred region of the target's aspect ratio, then resized to the target
        scale = max(target_h / height, target_w / width)
        region_h, region_w = min(height, round(target_h / scale)), min(width, round(target_w / scale))
        top, left = (height - region_h) // 2, (width - region_w) // 2
        region = rgb[top : top + region_h, left : left + region_w]
        return [_resize(region, *_bounded(preprocess, region_h, region_w, target_h, target_w))]
    if views == "five_crops":
        # the query at shorter side = the database's shorter side, cut into five squares of that
        # side: in the query's own pixels, squares of its shorter side
        side, target = min(height, width), min(target_h, target_w)
        target = _bounded(preprocess, side, side, target, target)
        corners = [(0, 0), (0, width - side), (height - side, 0), (height - side, width - side)]
        corners.append(((height - side) // 2, (width - side) // 2))
        return [_resize(rgb[top : top + side, left : left + side], *target) for top, left in corners]
    raise ValueError(f"unknown query views '{views}'")


def _bounded(preprocess: Preprocess, height: int, width: int, target_h: int, target_w: int) -> tuple[int, int]:
    """``target`` shrunk (aspect kept) so that a ``height x width`` region is enlarged at most
    ``preprocess.max_upscale`` times along either side; never below one pixel."""
    bound = preprocess.max_upscale
    enlargement = max(target_h / height, target_w / width)
    if bound is not None and enlargement > bound:
        target_h, target_w = target_h * bound / enlargement, target_w * bound / enlargement
    return max(1, round(target_h)), max(1, round(target_w))


def _resize(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
    if (height, width) == rgb.shape[:2]:
        return rgb
    shrinking = height * width < rgb.shape[0] * rgb.shape[1]
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
