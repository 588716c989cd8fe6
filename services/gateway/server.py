"""Wiring: which stage implementations the gateway gets, for each deployment."""

from __future__ import annotations

from services.common.config import Settings
from services.common.registry import MapRegistry
from services.gateway.app import create_app
from services.gateway.cascade import Cascade
from services.gateway.local import local_stages


def build_embedded_app(settings: Settings):
    """Every stage in this process, one map registry: the default deployment."""
    registry = MapRegistry(settings.maps_dir, settings.verify_checksums)
    return create_app(settings, Cascade(registry, local_stages(registry)))
