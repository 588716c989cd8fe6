"""The descriptor stage's algorithm side: one extractor per map version, built from the model
configuration recorded in its manifest."""

from __future__ import annotations

import numpy as np
from torch import nn

from services.common.mapstore import MapArtifact
from services.common.registry import MapRegistry, VersionCache
from services.contracts.stages import MapRef
from services.descriptor.extractor import PCA, DescriptorExtractor
from services.descriptor.models import build_model
from services.descriptor.preprocessing import Preprocess


def model_for(artifact: MapArtifact) -> nn.Module:
    info = artifact.manifest.model
    return build_model(info.name, weights=info.weights, **info.config)[0]


def extractor_for(artifact: MapArtifact, model: nn.Module | None = None) -> DescriptorExtractor:
    """The exact extractor the map was built with (model, preprocessing, PCA)."""
    desc = artifact.manifest.descriptor
    pca = PCA.load(artifact.path(desc.PCA_FILE)) if desc.pca else None
    return DescriptorExtractor(model or model_for(artifact), Preprocess(**desc.preprocessing), pca)


class DescriptorService:
    """The descriptor stage in-process (:class:`services.contracts.stages.DescriptorStage`)."""

    def __init__(self, registry: MapRegistry):
        self.registry = registry
        self._models: dict[str, nn.Module] = {}  # maps built with one model share its weights
        self._extractors = VersionCache(self._load)

    def _load(self, name: str, version: str) -> DescriptorExtractor:
        artifact = self.registry.get(name, version)
        key = artifact.manifest.model.model_dump_json()
        if key not in self._models:
            self._models[key] = model_for(artifact)
        return extractor_for(artifact, self._models[key])

    def extract(self, map_ref: MapRef, rgb: np.ndarray, timeout_s: float | None = None) -> np.ndarray:
        # an in-process call cannot be abandoned half-way: the cascade checks its budget between stages
        return self._extractors.get(map_ref.name, map_ref.version).extract(rgb)
