"""The descriptor stage's algorithm side: one extractor per map version, built from the model
configuration recorded in its manifest, on the runtime the settings choose
(:mod:`services.descriptor.runtime`)."""

from __future__ import annotations

import numpy as np
from torch import nn

from services.common.config import Settings
from services.common.errors import InvalidOption
from services.common.manifest import DescriptorSection
from services.common.mapstore import MapArtifact
from services.common.registry import MapRegistry, VersionCache
from services.contracts.query_processing import QueryProcessing
from services.contracts.stages import MapRef
from services.descriptor.batching import MicroBatcher
from services.descriptor.extractor import PCA, DescriptorExtractor
from services.descriptor.models import build_model
from services.descriptor.preprocessing import Preprocess
from services.descriptor.runtime import make_network


def model_for(artifact: MapArtifact) -> nn.Module:
    info = artifact.manifest.model
    return build_model(info.name, weights=info.weights, **info.config)[0]


def network_for(artifact: MapArtifact, settings: Settings | None = None):
    """The map's network on the runtime of ``settings``; OpenVINO reads the map's converted
    network where the builder wrote one."""
    exported = None
    if DescriptorSection.OPENVINO_FILE in artifact.manifest.files:
        exported = (
            artifact.path(DescriptorSection.OPENVINO_FILE),
            artifact.path(DescriptorSection.OPENVINO_WEIGHTS_FILE),
        )
    return make_network(
        model_for(artifact), artifact.manifest.model.model_dump_json(), exported=exported, settings=settings
    )


def extractor_for(artifact: MapArtifact, network=None) -> DescriptorExtractor:
    """The exact extractor the map was built with (model, preprocessing, PCA)."""
    desc = artifact.manifest.descriptor
    pca = PCA.load(artifact.path(desc.PCA_FILE)) if desc.pca else None
    return DescriptorExtractor(network or network_for(artifact), Preprocess(**desc.preprocessing), pca)


class DescriptorService:
    """The descriptor stage in-process (:class:`services.contracts.stages.DescriptorStage`)."""

    def __init__(self, registry: MapRegistry, settings: Settings | None = None):
        self.registry = registry
        self.settings = settings or Settings()
        # maps built with one model share its network, and so its batches
        self._networks: dict[str, tuple[object, MicroBatcher]] = {}
        self._extractors = VersionCache(self._load)

    def _load(self, name: str, version: str) -> tuple[DescriptorExtractor, MicroBatcher, tuple[int, int] | None]:
        artifact = self.registry.get(name, version)
        key = artifact.manifest.model.model_dump_json()
        if key not in self._networks:
            network = network_for(artifact, self.settings)
            window_s = self.settings.batch_window_ms / 1000
            self._networks[key] = network, MicroBatcher(network, self.settings.max_batch, window_s)
        network, batcher = self._networks[key]
        size = artifact.manifest.descriptor.database_image_size
        return extractor_for(artifact, network), batcher, tuple(size) if size else None

    def extract(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        timeout_s: float | None = None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> np.ndarray:
        # an in-process call cannot be abandoned half-way: the cascade checks its budget between stages
        extractor, batcher, database_hw = self._extractors.get(map_ref.name, map_ref.version)
        if processing is QueryProcessing.SINGLE:
            return extractor.extract_batched(rgb, batcher)
        if processing.needs_database_size and database_hw is None:
            raise InvalidOption(
                f"query_processing '{processing}' is sized to the database images, and map {map_ref.name} "
                f"({map_ref.version}) was built before vloc recorded their size: rebuild it, or use "
                f"'{QueryProcessing.SINGLE}' or '{QueryProcessing.MULTI_SCALE}'"
            )
        rows = extractor.extract_views(rgb, processing, database_hw, batcher)
        return rows[0] if processing.searched_rows == 1 else rows
