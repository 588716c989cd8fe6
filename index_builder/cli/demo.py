"""``vloc demo``: the subcommand; what the demo does is :mod:`index_builder.demo`."""

from __future__ import annotations

from pathlib import Path

from services.common.config import Settings


def cmd_demo(args, settings: Settings) -> int:
    from index_builder.demo import run_demo

    return run_demo(Path(args.workdir), args.host, args.port, serve=not args.no_serve)


def add_parsers(sub) -> None:
    p = sub.add_parser("demo", help="generate a demo map from data vloc makes itself, serve it, print an example")
    p.add_argument("--workdir", default="demo", help="where the demo's images and maps go (default ./demo)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--no-serve", action="store_true", help="build and check the demo map, then exit")
    p.set_defaults(func=cmd_demo, publishes=True)
