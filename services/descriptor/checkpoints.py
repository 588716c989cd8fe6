"""Loading checkpoints as they come in the wild: a bare ``state_dict``, a dict with
``model_state_dict`` (or ``state_dict``), and keys carrying DataParallel's ``module.`` prefix.
A mismatch is reported by key name so the user can see which architecture the file is for."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from services.common.errors import ModelWeightsError

WRAPPER_KEYS = ("model_state_dict", "state_dict")


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise ModelWeightsError(f"weights file {path} does not exist")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a bad file
        raise ModelWeightsError(f"{path} is not a readable PyTorch checkpoint: {exc}") from None
    if isinstance(obj, dict):
        for key in WRAPPER_KEYS:
            if key in obj and isinstance(obj[key], dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ModelWeightsError(
            f"{path} holds no state_dict (expected a dict of tensors, optionally under 'model_state_dict')"
        )
    if obj and all(k.startswith("module.") for k in obj):
        obj = {k[len("module.") :]: v for k, v in obj.items()}
    return obj


def load_checkpoint(model: nn.Module, path: Path) -> None:
    """Load strictly; on any mismatch raise :class:`ModelWeightsError` naming the keys."""
    state = read_state_dict(path)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong_shape = sorted(k for k in set(state) & set(expected) if state[k].shape != expected[k].shape)
    if missing or unexpected or wrong_shape:

        def show(keys: list[str]) -> str:
            return ", ".join(keys[:8]) + (f" (+{len(keys) - 8} more)" if len(keys) > 8 else "")

        parts = []
        if missing:
            parts.append(f"missing keys: {show(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {show(unexpected)}")
        if wrong_shape:
            parts.append(
                "wrong shapes: "
                + show([f"{k} {tuple(state[k].shape)} != {tuple(expected[k].shape)}" for k in wrong_shape])
            )
        raise ModelWeightsError(
            f"{path} does not fit {type(model).__name__}: " + "; ".join(parts),
            missing=missing,
            unexpected=unexpected,
            wrong_shape=wrong_shape,
        )
    model.load_state_dict(state, strict=True)
