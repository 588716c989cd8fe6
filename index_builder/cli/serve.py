"""``vloc serve``: the gateway (REST + public gRPC), embedded or over the stage services, or
``vloc serve descriptor|index|rerank|pose``: one stage as a gRPC service."""

from __future__ import annotations

import logging
from pathlib import Path

from index_builder.cli.args import MAPS_DIR_HELP, address, port_number
from services.common.config import Settings
from services.common.errors import InvalidOption
from services.common.tls import TlsFiles

log = logging.getLogger("vloc")

STAGE_PORTS = {"descriptor": 50061, "index": 50062, "rerank": 50063, "pose": 50064}


# flags only one kind of role reads; given to the other they would be dropped without a word
GATEWAY_ONLY = ("map", "host", "grpc_port", *STAGE_PORTS, "redis_url")
STAGE_ONLY = ("metrics_port",)


def check_flags_apply(args) -> None:
    only = STAGE_ONLY if args.role == "gateway" else GATEWAY_ONLY
    given = [f"--{name.replace('_', '-')}" for name in only if getattr(args, name) is not None]
    if given:
        who = "a stage service" if args.role == "gateway" else "the gateway"
        raise InvalidOption(
            f"{' and '.join(given)} {'applies' if len(given) == 1 else 'apply'} to {who}, not to "
            f"`vloc serve {args.role}`; leave {'it' if len(given) == 1 else 'them'} out "
            "(`vloc serve --help` says which flag is for which role)"
        )


def cmd_serve(args, settings: Settings) -> int:
    import uvicorn

    check_flags_apply(args)

    settings = settings.model_copy(
        update={
            k: v
            for k, v in {
                "maps_dir": args.maps_dir,
                "default_map": args.map,
                "host": args.host,
                "port": args.port if args.role == "gateway" else None,
                "grpc_port": args.grpc_port,
                "metrics_port": args.metrics_port,
                "descriptor_addr": args.descriptor,
                "index_addr": args.index,
                "rerank_addr": args.rerank,
                "pose_addr": args.pose,
                "redis_url": args.redis_url,
            }.items()
            if v is not None
        }
    )
    if args.role != "gateway":
        return serve_stage(args.role, settings, args.port or settings.grpc_port or STAGE_PORTS[args.role])

    from services.common.mapstore import list_map_names, maps_available, maps_dir_hint
    from services.embedded import build_embedded_app
    from services.gateway.server import build_distributed_app

    if settings.grpc_port == settings.port:  # uvicorn would fail after gRPC took it, naming neither
        raise InvalidOption(
            f"--port and --grpc-port are both {settings.port}: REST and the public gRPC API need a port each"
        )
    distributed = bool(settings.descriptor_addr or settings.index_addr)
    stages_named = [flag for flag, addr in (("--rerank", settings.rerank_addr), ("--pose", settings.pose_addr)) if addr]
    if stages_named and not distributed:  # they were dropped, and every stage ran in this process
        raise InvalidOption(
            f"{' and '.join(stages_named)} name stage services of a distributed gateway, which also needs "
            "--descriptor and --index (or VLOC_DESCRIPTOR_ADDR, VLOC_INDEX_ADDR); without them, leave them out: "
            "the gateway runs every stage itself"
        )
    published = list_map_names(settings.maps_dir)
    if not published:  # the server runs, and takes maps as they are published
        log.warning(
            "%s (%s): every request is refused until a map is published there",
            maps_available(settings.maps_dir),
            maps_dir_hint(settings.maps_dir),
        )
    elif settings.default_map and settings.default_map not in published:
        log.warning(
            "--map %s: no map of that name is published under %s (%s); a request that names no map is refused "
            "until one is",
            settings.default_map,
            settings.maps_dir,
            maps_available(settings.maps_dir),
        )
    app = (build_distributed_app if distributed else build_embedded_app)(settings)
    public_grpc = None
    if settings.grpc_port:
        from services.gateway.grpc_api import public_grpc_server

        public_grpc = public_grpc_server(
            app.state.cascade, settings, app.state.default_map, settings.grpc_port, app.state.auth, app.state.admission
        ).start()
        log.info("public gRPC API vloc.v1.Localization on port %d", public_grpc.port)
    from services.gateway.warmup import start_gateway_readiness

    # /readyz 503 and the public gRPC health NOT_SERVING until a localization per map has run
    start_gateway_readiness(app, settings, public_grpc)
    log.info(
        "serving maps from %s on %s://%s:%d (%s; web page at /, API docs at /docs, metrics at /metrics)",
        settings.maps_dir,
        "https" if settings.tls_cert else "http",
        settings.host,
        settings.port,
        "stages over gRPC" if distributed else "every stage in this process",
    )
    # uvicorn stops on SIGTERM after the requests in flight finish (up to grace_s)
    tls = TlsFiles.from_settings(settings)  # REST over TLS with the same certificate as the public gRPC API
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_level="warning",
        timeout_graceful_shutdown=int(settings.grace_s),
        ssl_certfile=str(tls.cert) if tls else None,
        ssl_keyfile=str(tls.key) if tls else None,
    )
    if public_grpc:
        public_grpc.stop(settings.grace_s)
    return 0


def serve_stage(role: str, settings: Settings, port: int) -> int:
    """One stage as a gRPC service (distributed deployment), metrics on ``--metrics-port``."""
    import importlib

    from services.common.metrics import serve_metrics

    if settings.metrics_port:
        serve_metrics(settings.metrics_port, settings.grpc_host)
    importlib.import_module(f"services.{role}.grpc_service").serve(settings, port)
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "serve",
        help="serve maps: the gateway (REST + gRPC) or one stage service (gRPC)",
        description="`vloc serve` runs the gateway with every stage in this process (embedded). "
        "Given stage addresses, the gateway calls the stages over gRPC instead "
        "(distributed, docs/distributed.md); `vloc serve descriptor|index|rerank|pose` "
        "runs one stage service.",
    )
    p.add_argument("role", nargs="?", default="gateway", choices=["gateway", *STAGE_PORTS], help="what to serve")
    p.add_argument("--maps-dir", type=Path, help=MAPS_DIR_HELP)
    p.add_argument("--map", help="default map for requests that name none")
    p.add_argument("--host", help="gateway: REST interface (stage services listen on $VLOC_GRPC_HOST)")
    p.add_argument("--port", type=port_number, help=f"gateway: REST port (8000); stage: gRPC port ({STAGE_PORTS})")
    p.add_argument("--grpc-port", type=port_number, help="gateway: port of the public gRPC API vloc.v1.Localization")
    p.add_argument(
        "--metrics-port", type=port_number, help="stage service: Prometheus metrics port (the gateway serves /metrics)"
    )
    for stage in STAGE_PORTS:
        p.add_argument(f"--{stage}", type=address, metavar="HOST:PORT", help=f"gateway: address of the {stage} service")
    p.add_argument("--redis-url", help="Redis for the shared cache, the build queue and map notifications")
    p.set_defaults(func=cmd_serve)
