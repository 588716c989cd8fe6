"""The index stage's algorithm side: a FAISS store per map version."""

from __future__ import annotations

import numpy as np

from services.common.registry import MapRegistry, VersionCache
from services.gateway.stages import SearchHits
from services.index.store import FaissStore


def store_from_artifact(artifact) -> FaissStore:
    spec = artifact.manifest.index
    return FaissStore.load(artifact.path("index.faiss"), spec["factory"], artifact.descriptors(),
                           spec.get("rescore", 0), spec.get("nprobe", 16))


class IndexService:
    def __init__(self, registry: MapRegistry):
        self.registry = registry
        self._stores = VersionCache(lambda name, version: store_from_artifact(registry.get(name, version)))

    def search(self, map_name: str, version: str, descriptor: np.ndarray, k: int,
               cells: list[int] | None = None) -> SearchHits:
        store = self._stores.get(map_name, version)
        result = store.search(descriptor[None, :], k)
        return SearchHits(result.ids[0], result.similarities[0], {"scope": "exhaustive", "searched": store.ntotal})
