"""Small parsers of option values shared by the subcommands. A bad value raises
:class:`UsageError`, a sentence saying what was expected: ``vloc`` prints it as ``error: ...``
and exits 2, as argparse does for its own checks."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import types
import typing

from services.common.config import PORTS, check_address, is_port

MAPS_DIR_HELP = "where maps live (default $VLOC_MAPS_DIR or ./maps)"  # every command that reads maps


class UsageError(ValueError):
    """A command-line value the command cannot take (exit 2, as a usage error)."""


def parse_kv(items: list[str] | None) -> dict:
    """``key=value`` pairs from the command line; values are JSON when they parse (numbers,
    booleans), otherwise strings. Never ``eval``."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise UsageError(f"expected key=value, got '{item}'")
        key, value = item.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def checked_options(cls, items: list[str] | None, flag: str) -> dict:
    """``flag``'s ``key=value`` pairs (:func:`parse_kv`) as changes to the dataclass ``cls``: a key
    it has no field for, or a value of another type than its field's, is refused naming the flag,
    the key and what it takes (a typo in ``--dnc-config`` was a TypeError traceback). Bounds stay
    the dataclass's own checks."""
    values = parse_kv(items)
    hints = typing.get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise UsageError(f"{flag}: no option {', '.join(map(repr, unknown))}; the options are {', '.join(fields)}")
    for key, value in values.items():
        if not _accepts(hints[key], value):
            raise UsageError(f"{flag}: {key} takes {_describe(hints[key])}, not {json.dumps(value)}")
    return values


def _accepts(hint, value) -> bool:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(arg, value) for arg in typing.get_args(hint))
    if origin is typing.Literal:
        return value in typing.get_args(hint)
    if hint is type(None):
        return value is None
    if hint is float:  # an int is a float's value too; a bool is neither
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint in (bool, str):
        return isinstance(value, hint)
    return True  # another type: the dataclass's own checks decide


def _describe(hint) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(arg) for arg in typing.get_args(hint))
    if origin is typing.Literal:
        return " or ".join(json.dumps(arg) for arg in typing.get_args(hint))
    return "null" if hint is type(None) else getattr(hint, "__name__", str(hint))


def positive_number(text: str) -> float:
    """An argparse type: a finite number above 0 (a radius, a timeout)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text}: it must be a number above 0")
    return value


def parse_floats(text: str, count: int, flag: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise UsageError(f"{flag} takes {count} comma-separated numbers, got '{text}'")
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
        raise UsageError(
            f"--resize: {exc} (examples: shorter_side:512:4, shorter_side:512, hard_resize:480, center_crop:384, none)"
        ) from None


def port_number(text: str) -> int:
    """An argparse type: a TCP port 1-65535 (99999 was a traceback from bind, 0 a server on a
    random port or none at all)."""
    if not is_port(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a port: it must be {PORTS['ge']}-{PORTS['le']}")
    return int(text)


def address(text: str) -> str:
    """An argparse type: ``HOST:PORT`` of a gRPC service (:func:`services.common.config.check_address`)."""
    try:
        return check_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def positive_int(text: str) -> int:
    """An argparse type: a whole number above 0 (a count)."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: it must be a whole number above 0")
    return int(text)
