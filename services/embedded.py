"""The embedded deployment: every stage in this process, one map registry, no external service.

The composition root of ``vloc serve``, ``vloc eval`` and the demo: the only module that puts
the stages' own services behind the cascade. The gateway itself knows them only through
:class:`services.contracts.stages.Stages`.
"""

from __future__ import annotations

from services.common.config import Settings
from services.common.registry import MapRegistry
from services.contracts.stages import Stages
from services.descriptor.service import DescriptorService
from services.gateway.app import create_gateway_app
from services.gateway.cascade import Cascade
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
    return create_gateway_app(settings, registry, in_process_stages(registry, settings))
