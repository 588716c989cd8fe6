"""gRPC transport of the pose stage: ``vloc.v1.Pose`` over the in-process pose stage (the same
object the embedded gateway calls in-process)."""

from __future__ import annotations

import json

from services.common import metrics
from services.common.config import Settings
from services.common.grpc_service import call_ended, rpc, serve_stage
from services.common.registry import MapRegistry
from services.contracts.stages import MapRef, PoseStage
from services.contracts.wire import detail_to_json, image_from_proto
from services.pose.service import PoseService
from services.proto_gen.vloc.v1 import stages_pb2, stages_pb2_grpc

SERVICE_NAME = "vloc.v1.Pose"


class PoseServicer(stages_pb2_grpc.PoseServicer):
    def __init__(self, stage: PoseStage, registry: MapRegistry, settings: Settings):
        self.stage = stage
        self.registry = registry
        self.settings = settings

    @rpc("pose", "Refine")
    def Refine(self, request, context):
        ref = MapRef(request.map.name, self.registry.resolve(request.map.name, request.map.version or None))
        rgb = image_from_proto(request.image, self.settings)
        out = self.stage.refine(
            ref,
            rgb,
            request.init_image_id if request.HasField("init_image_id") else None,
            tuple(request.init_pose) or None,
            json.loads(request.intrinsics_json) if request.intrinsics_json else None,
            request.budget_s,
            request.want_png,
            context.time_remaining(),
            list(request.candidate_ids) or None,
            call_ended(context),  # the gateway cancelled the call (its caller went): stop refining
        )
        metrics.mark_map_version(ref.name, ref.version)
        return stages_pb2.PoseResponse(
            qvec=out.qvec,
            tvec=out.tvec,
            score=out.score,
            steps=out.steps,
            status=out.status,
            confidence=out.confidence,
            detail_json=detail_to_json(out.detail),
            render_png=out.render_png or b"",
        )

    def preload(self, name: str, version: str) -> None:
        self.registry.get(name, version)


def serve(settings: Settings, port: int) -> None:
    serve_stage(
        settings,
        port,
        SERVICE_NAME,
        lambda registry: PoseServicer(PoseService(registry), registry, settings),
        stages_pb2_grpc.add_PoseServicer_to_server,
        carries_images=True,
    )
