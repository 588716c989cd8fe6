"""The embedded deployment: every stage in this process, one map registry, no external service.

The composition root of ``vloc serve``, ``vloc eval`` and the demo: the only module that puts
the stages' own services behind the cascade. The gateway itself knows them only through
:class:`services.contracts.stages.Stages`.
"""

from __future__ import annotations

from dataclasses import replace

from services.common.cache import make_cache
from services.common.config import Settings
from services.common.jobs import JobQueue
from services.common.registry import MapRegistry
from services.contracts.stages import Stages
from services.descriptor.service import DescriptorService
from services.gateway.app import create_app
from services.gateway.cascade import Cascade
from services.gateway.descriptor_cache import CachedDescriptor
from services.index.service import IndexService
from services.pose.service import PoseService
from services.rerank.service import RerankService


def in_process_stages(registry: MapRegistry, settings: Settings | None = None) -> Stages:
    """Every stage's service in this process, sharing one map registry (``settings``: the
    descriptor's runtime, device and batching; default: the environment's)."""
    return Stages(
        descriptor=DescriptorService(registry, settings),
        index=IndexService(registry),
        rerank=RerankService(registry),
        pose=PoseService(registry),
    )


def in_process_cascade(registry: MapRegistry) -> Cascade:
    """The cascade exactly as ``vloc serve`` runs it, without the HTTP around it."""
    return Cascade(registry, in_process_stages(registry))


def build_embedded_app(settings: Settings):
    """The REST app over every stage in this process: the default deployment."""
    registry = MapRegistry(settings.maps_dir, settings.verify_checksums)
    # embedded needs no Redis; given one (--redis-url), it holds the cache that replicas share
    # and the build queue GET /jobs reads, as for a distributed gateway (it was ignored)
    cache = make_cache(settings.cache_ttl_s, settings.redis_url)
    stages = in_process_stages(registry, settings)
    if cache:
        stages = replace(stages, descriptor=CachedDescriptor(stages.descriptor, cache))
    jobs = JobQueue.from_url(settings.redis_url) if settings.redis_url else None
    return create_app(settings, Cascade(registry, stages), cache, jobs)
