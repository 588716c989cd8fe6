"""gRPC transport of the descriptor stage: ``vloc.v1.Descriptor`` over :class:`DescriptorService`."""

from __future__ import annotations

import numpy as np

from services.common import metrics
from services.common.config import Settings
from services.common.grpc_service import rpc, serve_stage
from services.contracts.stages import MapRef
from services.contracts.wire import image_from_proto, processing_from_proto, vector_to_proto
from services.descriptor.service import DescriptorService
from services.proto_gen.vloc.v1 import stages_pb2, stages_pb2_grpc

SERVICE_NAME = "vloc.v1.Descriptor"
# a small image runs the whole extractor once: loads the model, PCA and PyTorch's kernels
WARM_UP_IMAGE = np.full((64, 64, 3), 127, np.uint8)


class DescriptorServicer(stages_pb2_grpc.DescriptorServicer):
    def __init__(self, service: DescriptorService, settings: Settings):
        self.service = service
        self.settings = settings

    @rpc("descriptor", "Extract")
    def Extract(self, request, context):
        rgb = image_from_proto(request.image, self.settings)
        version = self.service.registry.resolve(request.map.name, request.map.version or None)
        processing = processing_from_proto(request.query_processing)
        vector = self.service.extract(MapRef(request.map.name, version), rgb, processing=processing)
        metrics.mark_map_version(request.map.name, version)
        return stages_pb2.ExtractResponse(descriptor=vector_to_proto(vector))

    def preload(self, name: str, version: str) -> None:
        self.service.extract(MapRef(name, version), WARM_UP_IMAGE)


def serve(settings: Settings, port: int) -> None:
    serve_stage(
        settings,
        port,
        SERVICE_NAME,
        lambda registry: DescriptorServicer(DescriptorService(registry, settings), settings),
        stages_pb2_grpc.add_DescriptorServicer_to_server,
        carries_images=True,
    )
