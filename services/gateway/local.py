"""In-process implementations of the stage interface: the embedded deployment. They call the
algorithm code directly; ``timeout_s`` is accepted for interface parity (an in-process call
cannot be abandoned half-way, so the cascade checks its budget between stages instead)."""

from __future__ import annotations

import numpy as np

from services.common.registry import MapRegistry
from services.descriptor.service import DescriptorService
from services.gateway.stages import CellPrediction, MapRef, PoseOutput, RerankOutput, SearchHits, Stages
from services.index.service import IndexService
from services.pose.service import PoseService
from services.rerank.service import RerankService


class LocalDescriptor:
    def __init__(self, service: DescriptorService):
        self.service = service

    def extract(self, map_ref: MapRef, rgb: np.ndarray, timeout_s: float | None = None) -> np.ndarray:
        return self.service.extract(map_ref.name, map_ref.version, rgb)


class LocalIndex:
    def __init__(self, service: IndexService):
        self.service = service

    def search(self, map_ref: MapRef, descriptor: np.ndarray, k: int, cells: list[int] | None = None,
               timeout_s: float | None = None) -> SearchHits:
        return self.service.search(map_ref.name, map_ref.version, descriptor, k, cells)

    def classify(self, map_ref: MapRef, descriptor: np.ndarray, n: int,
                 timeout_s: float | None = None) -> CellPrediction:
        return self.service.classify(map_ref.name, map_ref.version, descriptor, n)


class LocalRerank:
    def __init__(self, service: RerankService):
        self.service = service

    def verify(self, map_ref: MapRef, rgb: np.ndarray, candidate_ids: list[int], want_png: bool = False,
               timeout_s: float | None = None) -> RerankOutput:
        return self.service.verify(map_ref.name, map_ref.version, rgb, candidate_ids, want_png)


class LocalPose:
    def __init__(self, service: PoseService):
        self.service = service

    def refine(self, map_ref: MapRef, rgb: np.ndarray, init_image_id: int | None, init_pose: tuple | None,
               intrinsics: dict | None, budget_s: float, want_png: bool = False,
               timeout_s: float | None = None) -> PoseOutput:
        return self.service.refine(map_ref.name, map_ref.version, rgb, init_image_id, init_pose, intrinsics,
                                   budget_s, want_png)


def local_stages(registry: MapRegistry) -> Stages:
    """Every stage in this process, sharing one map registry."""
    return Stages(descriptor=LocalDescriptor(DescriptorService(registry)), index=LocalIndex(IndexService(registry)),
                  rerank=LocalRerank(RerankService(registry)), pose=LocalPose(PoseService(registry)))
