"""gRPC transport of the index stage: ``vloc.v1.Index`` (Search, Classify) over :class:`IndexService`."""

from __future__ import annotations

import numpy as np

from services.common import metrics
from services.common.config import Settings
from services.common.grpc_service import rpc, serve_stage
from services.contracts.stages import MapRef
from services.contracts.wire import detail_to_json, processing_from_proto, vector_from_proto
from services.index.service import IndexService
from services.proto_gen.vloc.v1 import stages_pb2, stages_pb2_grpc

SERVICE_NAME = "vloc.v1.Index"


class IndexServicer(stages_pb2_grpc.IndexServicer):
    def __init__(self, service: IndexService):
        self.service = service

    def _map_ref(self, ref) -> MapRef:
        version = self.service.registry.resolve(ref.name, ref.version or None)
        metrics.mark_map_version(ref.name, version)
        return MapRef(ref.name, version)

    @rpc("index", "Search")
    def Search(self, request, context):
        cells = list(request.cells) if request.restrict_to_cells else None
        hits = self.service.search(
            self._map_ref(request.map),
            vector_from_proto(request.descriptor),
            request.k,
            cells,
            processing=processing_from_proto(request.query_processing),
        )
        return stages_pb2.SearchResponse(
            ids=hits.ids.tolist(), similarities=hits.similarities.tolist(), detail_json=detail_to_json(hits.detail)
        )

    @rpc("index", "Classify")
    def Classify(self, request, context):
        p = self.service.classify(self._map_ref(request.map), vector_from_proto(request.descriptor), request.n)
        return stages_pb2.ClassifyResponse(
            cell_ids=p.cell_ids,
            probabilities=p.probabilities,
            confidence=p.confidence,
            centres=[stages_pb2.LatLon(lat=lat, lon=lon) for lat, lon in p.centres_latlon],
            detail_json=detail_to_json(p.detail),
        )

    def preload(self, name: str, version: str) -> None:
        """Load the version's FAISS index (and D&C heads) before a request needs them."""
        dim = self.service.registry.get(name, version).manifest.descriptor.dim
        probe = np.zeros(dim, np.float32)
        probe[0] = 1.0
        self.service.search(MapRef(name, version), probe, 1)


def serve(settings: Settings, port: int) -> None:
    serve_stage(
        settings,
        port,
        SERVICE_NAME,
        lambda registry: IndexServicer(IndexService(registry)),
        stages_pb2_grpc.add_IndexServicer_to_server,
    )
