"""The gateway's warm-up: one localization per map through the whole deployment (embedded: the
model, the index and the map load in this process; distributed: every stage answers over its
channel) before ``/readyz`` says ready and the public gRPC health says SERVING
(:mod:`services.common.readiness`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from services.common.errors import StageUnavailable, VlocError
from services.common.grpc_service import check_health
from services.common.images import decode_image
from services.common.mapstore import read_thumbnail
from services.common.readiness import MapReadiness, grpc_health
from services.common.tls import TlsFiles
from services.contracts.options import LocalizeOptions
from services.contracts.stages import Stage, StageStatus

# a grey frame: it runs the descriptor and a search like any photo (its answer is thrown away)
WARM_UP_IMAGE = np.full((120, 160, 3), 127, np.uint8)
WARM_UP_BUDGET_MS = 60_000  # the first request loads the model and the index: be patient
HEALTH_TIMEOUT_S = 2.0  # a stage's health check, every map_check_s
# a map's thumbnail is at most 320 px a side (index_builder.thumbnails): bounds of a sanity check only
THUMBNAIL_LIMIT_BYTES, THUMBNAIL_LIMIT_PIXELS = 10_000_000, 10_000_000

log = logging.getLogger("vloc.health")


def warm_localization(cascade):
    """``warm(name, version)``: one localization of :data:`WARM_UP_IMAGE` up to retrieval;
    raises when a stage failed (down, broken map), which leaves that map not ready. Then, for
    a map that refines, :func:`warm_refine`."""

    def warm(name: str, version: str) -> None:
        options = LocalizeOptions.validate_fields(
            {"map": name, "until": Stage.RETRIEVE, "budget_ms": WARM_UP_BUDGET_MS}
        )
        result = cascade.localize(WARM_UP_IMAGE, options, request_id=f"warm-up-{name}")
        failed = [f"{r.stage}: {r.reason}" for r in result.stages if r.status == StageStatus.FAILED]
        if failed:
            raise StageUnavailable("; ".join(failed))
        artifact = cascade.registry.get(name, version)
        refine = artifact.manifest.stages.get(Stage.REFINE)
        if refine is not None and refine.available:
            warm_refine(cascade, name, artifact)

    return warm


def warm_refine(cascade, name: str, artifact) -> None:
    """Best effort: the map's first database image localized to refine, so that the
    re-ranking's features, the SfM model with its SIFT worker processes and MCLoc's graphs are
    loaded before the map is ready (they loaded in the first request's budget: its refine took
    15.8 s on the demo town). Logged, never raised: the re-ranking and refine stages degrade an
    answer, they do not make a map unservable."""
    started = time.perf_counter()
    try:
        rgb = decode_image(read_thumbnail(artifact, 0), THUMBNAIL_LIMIT_BYTES, THUMBNAIL_LIMIT_PIXELS)
        options = LocalizeOptions.validate_fields({"map": name, "budget_ms": WARM_UP_BUDGET_MS})
        result = cascade.localize(rgb, options, request_id=f"warm-up-refine-{name}")
    except VlocError as exc:
        log.warning("map %s: the refine warm-up failed (%s); the first request will load it", name, exc.message)
        return
    refine = result.stages[-1]
    log.info(
        "map %s: refine warmed up in %.1f s (%s%s)",
        name,
        time.perf_counter() - started,
        refine.status,
        f": {refine.reason}" if refine.reason else "",
    )


def required_stages_down(settings) -> Callable[[], str | None] | None:
    """For a distributed gateway, what of the stages every answer needs (descriptor, index) is
    not SERVING by its own health check, or None; None for an embedded one. The warm-up alone
    could not tell: its grey frame's descriptor may come from the shared cache, and a stage
    that dies later was never asked again."""
    stages = {"descriptor": settings.descriptor_addr, "index": settings.index_addr}
    if not any(stages.values()):
        return None
    tls = TlsFiles.from_settings(settings)
    credentials = tls.channel_credentials() if tls else None

    def down() -> str | None:
        problems = [
            f"the {stage} service at {address} answers {status}"
            for stage, address in stages.items()
            if address and (status := check_health(address, HEALTH_TIMEOUT_S, credentials=credentials)) != "SERVING"
        ]
        return "; ".join(problems) or None

    return down


def start_gateway_readiness(app, settings, public_grpc=None) -> MapReadiness:
    """Warm every map up in the background (``/readyz`` answers 503 meanwhile) and keep
    checking them, and a distributed gateway's stage services; the public gRPC server's
    health follows."""
    readiness = MapReadiness(
        app.state.cascade.registry,
        warm_localization(app.state.cascade),
        ready_without_maps=False,
        on_change=grpc_health(public_grpc) if public_grpc is not None else None,
        check_s=settings.map_check_s,
        dependencies=required_stages_down(settings),
    )
    app.state.readiness = readiness
    readiness.start(background=True)
    return readiness
