"""Wiring of the distributed gateway: every stage a gRPC client (the embedded wiring, which
puts the stages' own services in this process, is :mod:`services.embedded`)."""

from __future__ import annotations

from services.common.config import Settings
from services.common.registry import MapRegistry
from services.common.tls import TlsFiles
from services.gateway.app import create_gateway_app


def build_distributed_app(settings: Settings):
    """The gateway of the distributed deployment: every stage is a gRPC service
    (``settings.*_addr``), Redis (``settings.redis_url``, optional) holds the shared cache and
    the build queue and announces new map versions (docs/distributed.md)."""
    from services.common.errors import InvalidOption
    from services.common.jobs import preload_and_watch
    from services.gateway.remote import remote_stages

    if not (settings.descriptor_addr and settings.index_addr):
        raise InvalidOption(
            "a distributed gateway needs at least the descriptor and index addresses "
            "(--descriptor HOST:PORT --index HOST:PORT, or VLOC_DESCRIPTOR_ADDR / VLOC_INDEX_ADDR)"
        )
    registry = MapRegistry(settings.maps_dir, settings.verify_checksums)
    tls = TlsFiles.from_settings(settings)  # the gateway's certificate opens the stages' mutual TLS
    stages = remote_stages(
        settings.descriptor_addr,
        settings.index_addr,
        settings.rerank_addr,
        settings.pose_addr,
        settings.stage_cooldown_s,
        tls.channel_credentials() if tls else None,
        settings.max_image_pixels,
    )
    # the gateway reads each map's image table itself: load new versions as they are announced
    preload_and_watch(registry, lambda name, version: registry.get(name, version), settings.redis_url)
    return create_gateway_app(settings, registry, stages)
