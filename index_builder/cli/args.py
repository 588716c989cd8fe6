"""Small parsers of option values shared by the subcommands. A bad value exits with a sentence
saying what was expected (``SystemExit``), as argparse does for its own checks."""

from __future__ import annotations

import json


def parse_kv(items: list[str] | None) -> dict:
    """``key=value`` pairs from the command line; values are JSON when they parse (numbers,
    booleans), otherwise strings. Never ``eval``."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SystemExit(f"expected key=value, got '{item}'")
        key, value = item.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def parse_floats(text: str, count: int, flag: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise SystemExit(f"{flag} takes {count} comma-separated numbers, got '{text}'")
    return values


def parse_resize(text: str):
    """``MODE[:SIZE[:MAX_UPSCALE]]`` -> :class:`Preprocess`; ``shorter_side:512:4`` enlarges an
    image at most 4 times, ``shorter_side:512`` without bound (the rule of maps built before
    the bound existed)."""
    from services.descriptor.preprocessing import Preprocess

    mode, _, rest = text.partition(":")
    size, _, upscale = rest.partition(":")
    try:
        return Preprocess(
            mode=mode,
            **({"size": int(size)} if size else {}),
            **({"max_upscale": float(upscale)} if upscale else {}),
        )
    except ValueError as exc:
        raise SystemExit(
            f"--resize: {exc} (examples: shorter_side:512:4, shorter_side:512, hard_resize:480, center_crop:384, none)"
        ) from None
