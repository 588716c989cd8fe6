"""A descriptor stage behind a cache: what both deployments' gateways put in front of the
descriptor stage they were given."""

from __future__ import annotations

import hashlib

import numpy as np

from services.common.cache import Cache, lookup
from services.contracts.query_processing import QueryProcessing
from services.contracts.stages import DescriptorStage, MapRef


class CachedDescriptor:
    """A descriptor stage that remembers descriptors per (decoded pixels, map version, query
    processing): a repeated photo (a retry, another client, a re-run with other options) skips
    extraction."""

    def __init__(self, stage: DescriptorStage, cache: Cache):
        self.stage = stage
        self.cache = cache

    def extract(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        timeout_s: float | None = None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> np.ndarray:
        pixels = hashlib.sha256(np.ascontiguousarray(rgb).data)
        pixels.update(str(rgb.shape).encode())
        # the default's key is the one it always had: descriptors cached before stay valid
        views = "" if processing is QueryProcessing.SINGLE else f":{processing}"
        key = f"vloc:descriptor:{map_ref.name}:{map_ref.version}:{pixels.hexdigest()}{views}"
        cached = lookup(self.cache, "descriptor", key)
        if cached is not None:
            vector = np.frombuffer(cached, np.float32).copy()
            return vector if processing.searched_rows == 1 else vector.reshape(processing.searched_rows, -1)
        vector = self.stage.extract(map_ref, rgb, timeout_s, processing)
        self.cache.set(key, np.ascontiguousarray(vector, np.float32).tobytes())
        return vector
