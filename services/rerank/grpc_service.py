"""gRPC transport of the re-rank stage: ``vloc.v1.Rerank`` over the in-process re-rank stage
(the same object the embedded gateway calls in-process)."""

from __future__ import annotations

from services.common import metrics
from services.common.config import Settings
from services.common.grpc_service import rpc, serve_stage
from services.common.registry import MapRegistry
from services.contracts.stages import MapRef, RerankStage
from services.contracts.wire import detail_to_json, image_from_proto
from services.proto_gen.vloc.v1 import stages_pb2, stages_pb2_grpc
from services.rerank.service import RerankService

SERVICE_NAME = "vloc.v1.Rerank"


class RerankServicer(stages_pb2_grpc.RerankServicer):
    def __init__(self, stage: RerankStage, registry: MapRegistry, settings: Settings):
        self.stage = stage
        self.registry = registry
        self.settings = settings

    @rpc("rerank", "Verify")
    def Verify(self, request, context):
        ref = MapRef(request.map.name, self.registry.resolve(request.map.name, request.map.version or None))
        rgb = image_from_proto(request.image, self.settings)
        out = self.stage.verify(ref, rgb, list(request.candidate_ids), request.want_png, context.time_remaining())
        metrics.mark_map_version(ref.name, ref.version)
        return stages_pb2.VerifyResponse(
            candidates=[
                stages_pb2.Verified(image_id=v.image_id, matches=v.matches, inliers=v.inliers, verified=v.verified)
                for v in out.candidates
            ],
            confidence=out.confidence,
            detail_json=detail_to_json(out.detail),
            matches_png=out.matches_png or b"",
        )

    def preload(self, name: str, version: str) -> None:
        self.registry.get(name, version)


def serve(settings: Settings, port: int) -> None:
    serve_stage(
        settings,
        port,
        SERVICE_NAME,
        lambda registry: RerankServicer(RerankService(registry), registry, settings),
        stages_pb2_grpc.add_RerankServicer_to_server,
        carries_images=True,
    )
