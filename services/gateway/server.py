"""Wiring: which stage implementations the gateway gets, for each deployment."""

from __future__ import annotations

from dataclasses import replace

from services.common.cache import CachedDescriptor, make_cache
from services.common.config import Settings
from services.common.registry import MapRegistry
from services.gateway.app import create_app
from services.gateway.cascade import Cascade
from services.gateway.local import local_stages


def build_embedded_app(settings: Settings):
    """Every stage in this process, one map registry: the default deployment."""
    registry = MapRegistry(settings.maps_dir, settings.verify_checksums)
    cache = make_cache(settings.cache_ttl_s, redis_url=None)  # in memory: embedded needs no Redis
    stages = local_stages(registry)
    if cache:
        stages = replace(stages, descriptor=CachedDescriptor(stages.descriptor, cache))
    return create_app(settings, Cascade(registry, stages), cache)


def build_distributed_app(settings: Settings):
    """The gateway of the distributed deployment: every stage is a gRPC service
    (``settings.*_addr``), Redis (``settings.redis_url``, optional) holds the shared cache and
    the build queue and announces new map versions (docs/distributed.md)."""
    from services.common.errors import InvalidOption
    from services.common.jobs import JobQueue, preload_and_watch
    from services.gateway.remote import remote_stages

    if not (settings.descriptor_addr and settings.index_addr):
        raise InvalidOption("a distributed gateway needs at least the descriptor and index addresses "
                            "(--descriptor HOST:PORT --index HOST:PORT, or VLOC_DESCRIPTOR_ADDR / VLOC_INDEX_ADDR)")
    registry = MapRegistry(settings.maps_dir, settings.verify_checksums)
    stages = remote_stages(settings.descriptor_addr, settings.index_addr, settings.rerank_addr, settings.pose_addr,
                           settings.stage_cooldown_s)
    cache = make_cache(settings.cache_ttl_s, settings.redis_url)
    if cache:
        stages = replace(stages, descriptor=CachedDescriptor(stages.descriptor, cache))
    jobs = JobQueue.from_url(settings.redis_url) if settings.redis_url else None
    # the gateway reads each map's image table itself: load new versions as they are announced
    preload_and_watch(registry, lambda name, version: registry.get(name, version), settings.redis_url)
    return create_app(settings, Cascade(registry, stages), cache, jobs)
