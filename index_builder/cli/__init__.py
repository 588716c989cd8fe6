"""The ``vloc`` command line: build and evaluate maps, serve them, query a server, run the demo.

One module per concern, each adding its subcommands to the parser: :mod:`.build` (build, eval,
calibrate), :mod:`.serve` (the gateway and the stage services), :mod:`.keys` (API keys), :mod:`.jobs` (the build queue:
worker, jobs; ``vloc build --enqueue``), :mod:`.client` (probe, localize) and :mod:`.demo`.
Each subcommand's function takes the parsed arguments and the settings and returns the exit code.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys

# FAISS's bundled OpenBLAS misdetects AVX-512 Xeons as an old core; naming the core type before
# numpy/faiss load makes batched search ~4x faster there with identical results (REFERENCE.md).
# Only on a CPU that has the AVX-512 subsets the SkylakeX kernels execute: on an AVX2-only CPU
# (an AMD EPYC VM) those kernels die with SIGILL, and OpenBLAS's own detection is right there.
# Only where nothing else set it: a user's or the machine's own setting wins.
SKYLAKEX_FLAGS = {"avx512f", "avx512bw", "avx512dq", "avx512vl"}


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:  # not Linux: leave OpenBLAS to detect the core
        pass
    return set()


def openblas_core(cpu_flags: set[str]) -> str | None:
    """The OpenBLAS core type to name for a CPU with these flags, or None to let it detect."""
    return "SkylakeX" if SKYLAKEX_FLAGS <= cpu_flags else None


if "OPENBLAS_CORETYPE" not in os.environ and (core := openblas_core(_cpu_flags())):
    os.environ["OPENBLAS_CORETYPE"] = core

from pydantic import ValidationError  # noqa: E402

from index_builder.cli import build, certs, client, demo, jobs, keys, serve  # noqa: E402
from services.common.config import LOG_LEVELS, Settings  # noqa: E402
from services.common.errors import VlocError, validation_message  # noqa: E402

log = logging.getLogger("vloc")


def setup_logging(level: str = "INFO", json_lines: bool = False) -> None:
    from services.common.logs import configure

    configure(level, json_lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vloc", description="vloc: visual localization server and map builder.")
    parser.add_argument(
        "--log-level", type=str.upper, choices=LOG_LEVELS, default=None, help="the least severe log lines written"
    )
    parser.add_argument("--log-json", action="store_true", help="one JSON object per log line")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # the order of `vloc --help`: make and check maps, serve them, queue builds, ask a server, the demo
    build.add_parsers(sub)
    serve.add_parsers(sub)
    keys.add_parsers(sub)
    jobs.add_parsers(sub)
    client.add_parsers(sub)
    demo.add_parsers(sub)
    certs.add_parsers(sub)
    return parser


def environment_problems(exc: ValidationError) -> str:
    """What is wrong in the environment, by variable: ``VLOC_PORT='abc': Input should be ...``."""
    return "; ".join(
        f"{Settings.model_config['env_prefix']}{'_'.join(map(str, e['loc'])).upper()}={e['input']!r}: "
        + validation_message(e)
        for e in exc.errors()
    )


class Terminated(BaseException):
    """SIGTERM (``kill``, a container stopping), raised in the main thread like Ctrl-C's
    KeyboardInterrupt, so that a build unwinds and removes its staging directory on the way out
    instead of leaving it, often gigabytes, for the next build to find."""


def _raise_terminated(signum, frame):
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        settings = Settings()
    except ValidationError as exc:  # a VLOC_* variable of the wrong type or out of bounds
        print(f"error: {environment_problems(exc)}", file=sys.stderr)
        return 2
    setup_logging(args.log_level or settings.log_level, args.log_json or settings.log_json)
    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    # a command that publishes a map says, when it stops on an error, that it published nothing
    publishes = getattr(args, "publishes", False)
    if publishes:  # a server's own handlers (uvicorn's, gRPC's) replace this one while it serves
        signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        status = args.func(args, settings)
        sys.stdout.flush()  # here, so that a reader gone away is handled below, not at exit
        return status
    except VlocError as exc:
        print(f"error: {exc.operator_message}", file=sys.stderr)  # the operator's terminal: paths and all
        return 2
    except (ValueError, FileExistsError) as exc:  # bad option values: say what, not a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: nothing was published" if publishes else "interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("terminated: nothing was published", file=sys.stderr)
        return 128 + signal.SIGTERM
    except BrokenPipeError:
        # the reader stopped early (`vloc localize ... | head`): end quietly, as `yes | head` does,
        # with the rest of the output sent nowhere so that Python's flush at exit cannot fail again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except OSError as exc:  # a full disk, a folder without permission: the system's reason, not a traceback
        where = f" ({exc.filename})" if exc.filename else ""
        then = "; a build that stops here publishes nothing" if publishes else ""
        print(f"error: {exc.strerror or exc}{where}{then}", file=sys.stderr)
        return 1
