"""The pose blocks of a response: REST's GeoPose has no status field, so it is sent only for a
pose that is the answer's location, with that location's radius; gRPC's CameraPose carries the
pose's status and orientation accuracy as REST's pose does."""

from __future__ import annotations

import dataclasses

import numpy as np

from services.contracts.results import LocalizeResult, Location, StageReport
from services.contracts.stages import AnswerStatus, MapRef, Stage, StageStatus
from services.gateway.app import to_response, validated
from services.gateway.grpc_api import response_to_proto

# MCLoc out of budget: the re-ranking's location stands, 42 m from where MCLoc ended
RERANKED = Location(48.8, 2.3, {"east": 1.0, "north": 2.0, "zone": 31, "letter": "U"}, 25.0, 0.15, Stage.RERANK)
POSE = {
    "frame": "scene",
    "position": [0.0, 42.0, 1.6],
    "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0],
    "enu_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0],
    "world_to_camera": {"qvec": [1.0, 0.0, 0.0, 0.0], "tvec": [0.0, -42.0, -1.6]},
    "lat": 48.80038,
    "lon": 2.3,
    "height": 1.6,
    "score": 0.4,
    "steps": 40,
    "status": "timeout",
    "orientation_accuracy_deg": None,
    "method": "mcloc",
}


def body(location: Location, pose: dict) -> dict:
    result = LocalizeResult(
        "r1",
        AnswerStatus.OK,
        MapRef("town", "v1"),
        location,
        [],
        [StageReport(location.stage, StageStatus.OK, location.confidence, 1.0)],
        {"decode": 1.0},
        pose=pose,
    )
    return validated(to_response(result))


def test_a_pose_that_is_not_the_answer_has_no_geopose():
    sent = body(RERANKED, POSE)
    assert sent["pose"]["status"] == "timeout" and sent["location"]["stage"] == "rerank"
    assert "geopose" not in sent  # it would have paired the pose's position with the 25 m about another point


def test_a_refined_answer_sends_its_pose_as_geopose_with_its_radius():
    refined = dataclasses.replace(RERANKED, lat=POSE["lat"], accuracy_m=0.02, confidence=0.9, stage=Stage.REFINE)
    sent = body(refined, {**POSE, "status": "ok", "orientation_accuracy_deg": 0.5})
    geopose = sent["geopose"]
    assert geopose["geopose"]["position"] == {"lat": POSE["lat"], "lon": POSE["lon"], "h": POSE["height"]}
    assert geopose["accuracy"] == {"position": 0.02, "orientation": 0.5}
    assert geopose["geopose"]["quaternion"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def test_the_grpc_pose_says_whether_it_converged_and_how_well_it_is_oriented():
    pending = response_to_proto(body(RERANKED, POSE)).pose
    assert pending.status == "timeout" and not pending.HasField("orientation_accuracy_deg")
    refined = dataclasses.replace(RERANKED, accuracy_m=0.02, confidence=0.9, stage=Stage.REFINE)
    done = response_to_proto(body(refined, {**POSE, "status": "ok", "orientation_accuracy_deg": 0.5})).pose
    assert done.status == "ok" and done.orientation_accuracy_deg == 0.5
    assert list(done.world_qvec) == POSE["world_to_camera"]["qvec"] and done.lat == POSE["lat"]


def test_the_grpc_pose_carries_the_geopose_quaternion_rest_sends():
    """gRPC's enu_quaternion_wxyz is REST's (both from the pose block ``geo_pose`` makes): the
    rotation to east-north-up at the camera, GeoPose's, not quaternion_wxyz (ENU at the map's
    anchor), from which it turns by the meridians' convergence: 0.18 deg 20 km east at 45 N."""
    from services.common.geometry import Pose
    from services.common.georegistration import GeoRegistration, geo_pose, model_frame_pose

    geo = GeoRegistration(45.0, 7.0, 240.0)
    eye = np.array([20_000.0, 0.0, 1.6])
    pose = Pose.look_at(eye, eye + [0.0, 10.0, 0.0], up=[0.0, 0.0, 1.0])
    block = {**geo_pose(geo.to_dict(), pose.qvec, pose.tvec), "score": 0.4, "steps": 40, "method": "mcloc"}
    refined = dataclasses.replace(
        RERANKED, lat=block["lat"], lon=block["lon"], accuracy_m=0.02, confidence=0.9, stage=Stage.REFINE
    )
    sent = body(refined, {**block, "status": "ok", "orientation_accuracy_deg": 0.5})
    rest = sent["geopose"]["geopose"]["quaternion"]
    grpc_pose = response_to_proto(sent).pose
    assert list(grpc_pose.enu_quaternion_wxyz) == sent["pose"]["enu_quaternion_wxyz"]
    assert list(grpc_pose.enu_quaternion_wxyz) == [rest["w"], rest["x"], rest["y"], rest["z"]]
    assert not np.allclose(grpc_pose.enu_quaternion_wxyz, grpc_pose.quaternion_wxyz, atol=1e-4)
    # a pose in an SfM model's own frame has none (nor a GeoPose)
    unregistered = {**model_frame_pose(pose.qvec, pose.tvec), "score": 0.5, "steps": 1, "method": "pnp"}
    assert not response_to_proto(body(RERANKED, {**unregistered, "status": "ok"})).pose.enu_quaternion_wxyz


def test_vloc_localize_says_how_the_pose_was_made():
    """`vloc localize` prints a pose with its method and the camera PnP assumed, as the web page
    does, read from the refine stage's report of a real response's layout."""
    from index_builder.cli.client import describe_answer

    refined = dataclasses.replace(RERANKED, lat=POSE["lat"], accuracy_m=0.009, confidence=0.9, stage=Stage.REFINE)
    result = LocalizeResult(
        "r1",
        AnswerStatus.OK,
        MapRef("town", "v1"),
        refined,
        [],
        [
            StageReport(
                Stage.REFINE, StageStatus.OK, 0.9, 1.0, detail={"method": "pnp", "intrinsics_source": "database camera"}
            )
        ],
        {"decode": 1.0},
        pose={**POSE, "status": "ok", "method": "pnp"},
    )
    printed = describe_answer(validated(to_response(result)))
    assert "pose by pnp (intrinsics: database camera): centre [0.0, 42.0, 1.6]" in printed, printed
    assert "within 0.9 cm" in printed, printed
