"""Query pre/post-processing (services/contracts/query_processing.py): the views each option
cuts from a real corridor frame, the merges on hand-worked hits, every option through the real
pipeline (REST in-process, the gRPC stage clients, vloc eval), and its bounds."""

from __future__ import annotations

import io

import cv2
import grpc
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from services.common.config import Settings
from services.common.errors import InvalidOption
from services.common.grpc_service import GrpcServer
from services.common.images import image_file_size, read_image_file
from services.common.registry import MapRegistry
from services.contracts.options import MAX_BUDGET_MS, LocalizeOptions
from services.contracts.query_processing import QueryProcessing
from services.contracts.stages import MapRef
from services.contracts.wire import image_to_proto, map_ref_to_proto
from services.descriptor.grpc_service import DescriptorServicer
from services.descriptor.preprocessing import Preprocess, query_views
from services.descriptor.service import DescriptorService
from services.embedded import build_embedded_app
from services.gateway.grpc_api import options_from_proto
from services.gateway.remote import RemoteDescriptor, RemoteIndex, StageClient
from services.index.grpc_service import IndexServicer
from services.index.query_merge import merge_nearest, merge_voting
from services.index.service import IndexService
from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import stages_pb2, stages_pb2_grpc
from tests.servers import free_port

# the default model's preprocessing (services/descriptor/models.py) and the corridor's frames
DEFAULT = Preprocess("shorter_side", 512, max_upscale=4.0)
CORRIDOR_HW = (120, 160)


def corridor_query(shared_data, i: int) -> np.ndarray:
    return read_image_file(sorted((shared_data / "corridor" / "queries").glob("*.jpg"))[i])


def portrait(rgb: np.ndarray) -> np.ndarray:
    """The central 90 x 120 (portrait) strip of a 160 x 120 frame: a phone held upright."""
    left = (rgb.shape[1] - 90) // 2
    return np.ascontiguousarray(rgb[:, left : left + 90])


def test_views_are_sized_to_the_database_frames(shared_data):
    frame = corridor_query(shared_data, 30)
    assert frame.shape[:2] == CORRIDOR_HW
    # the database frames' network input: 160 x 120 enlarged 4x (the bound) to 640 x 480
    assert DEFAULT.output_shape(*CORRIDOR_HW) == (480, 640)
    upright = portrait(frame)
    [hard] = query_views(upright, DEFAULT, "hard_resize", CORRIDOR_HW)
    [central] = query_views(upright, DEFAULT, "central_crop", CORRIDOR_HW)
    crops = query_views(upright, DEFAULT, "five_crops", CORRIDOR_HW)
    # hard resize stretches the strip to the database's shape, capped at 4x along either side
    # (640 / 90 = 7.1x wanted): 4x of the width, the height scaled alike
    assert hard.shape[:2] == (270, 360)
    # central crop: the centred 90 x 68 of the strip (the database's 4:3), enlarged 4x at most
    assert central.shape[:2] == (270, 360)
    # five squares of the strip's shorter side (90), resized to 4 x 90 = 360 (the database's
    # 480 would enlarge them 5.3x)
    assert len(crops) == 5 and all(c.shape[:2] == (360, 360) for c in crops)
    # the crops' pixels: an independent cut of the corners and centre of the 90 x 120 strip
    squares = [upright[:90, :90], upright[:90, -90:], upright[-90:, :90], upright[-90:, -90:], upright[15:105, :90]]
    for crop, square in zip(crops, squares):
        np.testing.assert_array_equal(crop, cv2.resize(square, (360, 360), interpolation=cv2.INTER_LINEAR))
    # single is the map's own preprocessing: what the database frames went through
    [single] = query_views(frame, DEFAULT, "single")
    np.testing.assert_array_equal(single, DEFAULT.resize(frame))
    # a query of the database's size: hard resize and central crop are the single view
    for views in ("hard_resize", "central_crop"):
        np.testing.assert_array_equal(query_views(frame, DEFAULT, views, CORRIDOR_HW)[0], single)


def test_multi_scale_views_and_their_enlargement_bound(shared_data):
    frame = corridor_query(shared_data, 30)
    sizes = [v.shape[:2] for v in query_views(frame, DEFAULT, "multi_scale")]
    # 0.7 and 1.0 of the single view's 480 x 640; 1.4x would enlarge the frame 5.6x, so it
    # stops at the 4x bound, the single view itself, extracted once
    assert sizes == [(336, 448), (480, 640)]
    large = np.zeros((1200, 1600, 3), np.uint8)  # a photo larger than the map's 512 side
    assert [v.shape[:2] for v in query_views(large, DEFAULT, "multi_scale")] == [(358, 478), (512, 683), (717, 956)]
    with pytest.raises(ValueError, match="does not record"):
        query_views(frame, DEFAULT, "five_crops", None)


def test_nearest_ranks_by_the_best_crop_and_voting_by_votes():
    ids = np.array([[4, 7, 2], [7, 9, 4], [9, 7, -1]])
    sims = np.array([[0.90, 0.60, 0.50], [0.80, 0.70, 0.40], [0.95, 0.30, -np.inf]], np.float32)
    nearest_ids, nearest_sims = merge_nearest(ids, sims, 3)
    # best over the crops: 9 -> 0.95, 4 -> 0.90, 7 -> 0.80, 2 -> 0.50
    assert nearest_ids.tolist() == [9, 4, 7]
    np.testing.assert_allclose(nearest_sims, [0.95, 0.90, 0.80])
    vote_ids, vote_sims = merge_voting(ids, sims, 4)
    # votes: 7 three, 4 and 9 two each (9's best 0.95 beats 4's 0.90), 2 one
    assert vote_ids.tolist() == [7, 9, 4, 2]
    np.testing.assert_allclose(vote_sims, [0.80, 0.95, 0.90, 0.50])


def test_unknown_name_is_refused_with_the_choices():
    with pytest.raises(InvalidOption) as err:
        LocalizeOptions.validate_fields({"query_processing": "ten_crops"})
    for name in QueryProcessing:
        assert f"'{name}'" in err.value.message
    with pytest.raises(InvalidOption, match="five_crops_nearest"):
        options_from_proto(pb.LocalizeOptions(map="corridor", query_processing="ten_crops"), Settings(), lambda: None)
    default = options_from_proto(pb.LocalizeOptions(map="corridor"), Settings(), lambda: None)
    assert default.query_processing is QueryProcessing.SINGLE


def test_the_map_records_its_database_image_size(corridor_map, landmarks_map, shared_data):
    assert corridor_map.manifest.descriptor.database_image_size == list(CORRIDOR_HW)
    # landmarks: photos of many sizes; the map keeps the most common one
    sizes = [image_file_size(p) for p in (shared_data / "landmarks" / "database").glob("*.jpg")]
    size = tuple(landmarks_map.manifest.descriptor.database_image_size)
    assert sizes.count(size) == max(sizes.count(s) for s in sizes)


@pytest.fixture(scope="module")
def rest(corridor_map, maps_dir):
    return TestClient(build_embedded_app(Settings(maps_dir=maps_dir, cache_ttl_s=0)))


def localize(rest, rgb: np.ndarray, **params):
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    # a budget no loaded CPU runs out of: the answers, not the machine's load, are under test
    params = {"map": "corridor", "until": "retrieve", "top_k": 5, "budget_ms": MAX_BUDGET_MS, **params}
    return rest.post("/localize", params=params, files={"image": ("q.png", buffer.getvalue())})


def frame_of(candidate: dict) -> int:
    return int(candidate["path"].split("frame")[1][:3])


def test_every_option_answers_through_rest(rest, shared_data):
    frame = corridor_query(shared_data, 60)
    for name in QueryProcessing:
        r = localize(rest, frame, query_processing=name.value)
        assert r.status_code == 200, r.text
        body = r.json()
        retrieve = next(s for s in body["stages"] if s["stage"] == "retrieve")
        assert retrieve["status"] in ("ok", "low_confidence"), (name, retrieve)
        # an upright corridor frame is found by every option: query i shows database i-2..i+2
        assert abs(frame_of(body["candidates"][0]) - 60) <= 2, (name, body["candidates"][0])
        merged = retrieve["detail"].get("merged")
        assert merged == (name.merge if name.searched_rows > 1 else None), (name, retrieve["detail"])
    r = localize(rest, frame, query_processing="ten_crops")
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_option"
    assert "five_crops_voting" in r.json()["error"]["message"]


def test_portrait_queries_hard_resize_against_five_crops_nearest(rest, shared_data):
    """Upright strips of corridor queries (a phone held the other way), where the views sized to
    the database differ. Measured on these 12 queries (2026-12-16, pinned, not a wish): hard
    resize stretches the strip 1.8x sideways and finds 4; five crops, each a 90 x 90 square of a
    strip only 90 wide, nearest crop 5; single (the strip's own aspect, enlarged 4x as the
    database frames were) 7. The thesis's five-crop gain is on databases of wide frames and
    queries larger than them (Tokyo 24/7, R-SF); here the crops only cut a small query smaller."""
    found = {}
    for name in (QueryProcessing.HARD_RESIZE, QueryProcessing.FIVE_CROPS_NEAREST, QueryProcessing.SINGLE):
        hits = 0
        for i in range(5, 111, 9):
            body = localize(rest, portrait(corridor_query(shared_data, i)), query_processing=name.value).json()
            hits += abs(frame_of(body["candidates"][0]) - i) <= 2
        found[name] = hits
    assert found == PORTRAIT_R1, found


PORTRAIT_R1 = {QueryProcessing.HARD_RESIZE: 4, QueryProcessing.FIVE_CROPS_NEAREST: 5, QueryProcessing.SINGLE: 7}


@pytest.fixture(scope="module")
def stage_servers(corridor_map, maps_dir):
    registry = MapRegistry(maps_dir)
    server = GrpcServer(free_port(), ["vloc.v1.Descriptor", "vloc.v1.Index"], host="127.0.0.1")
    descriptor, index = DescriptorService(registry), IndexService(registry)
    stages_pb2_grpc.add_DescriptorServicer_to_server(DescriptorServicer(descriptor, Settings()), server.server)
    stages_pb2_grpc.add_IndexServicer_to_server(IndexServicer(index), server.server)
    server.start()
    server.set_serving()
    yield f"127.0.0.1:{server.port}", descriptor, index, MapRef("corridor", corridor_map.manifest.version)
    server.stop(1)


def test_crops_travel_through_the_distributed_stages(stage_servers, shared_data):
    address, descriptor, index, ref = stage_servers
    remote_descriptor = RemoteDescriptor(StageClient("descriptor", address))
    remote_index = RemoteIndex(StageClient("index", address))
    frame = portrait(corridor_query(shared_data, 40))
    for name in (QueryProcessing.FIVE_CROPS_NEAREST, QueryProcessing.FIVE_CROPS_VOTING, QueryProcessing.MULTI_SCALE):
        rows = remote_descriptor.extract(ref, frame, timeout_s=60, processing=name)
        local = descriptor.extract(ref, frame, processing=name)
        assert rows.shape == local.shape == ((5, 1280) if name.searched_rows == 5 else (1280,))
        np.testing.assert_allclose(rows, local, atol=1e-5)
        hits = remote_index.search(ref, rows, 5, timeout_s=10, processing=name)
        expected = index.search(ref, local, 5, processing=name)
        np.testing.assert_array_equal(hits.ids, expected.ids)
    # the stage refuses a name it does not know (INVALID_ARGUMENT, raised by the client as the
    # same typed error), and a crop count the processing does not make
    request = stages_pb2.ExtractRequest(
        map=map_ref_to_proto(ref), image=image_to_proto(frame), query_processing="ten_crops"
    )
    with grpc.insecure_channel(address) as channel:
        with pytest.raises(grpc.RpcError) as err:
            stages_pb2_grpc.DescriptorStub(channel).Extract(request, timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "five_crops_mean" in err.value.details()
    with pytest.raises(InvalidOption, match="searches 5 descriptor"):
        remote_index.search(ref, rows[0], 5, timeout_s=10, processing=QueryProcessing.FIVE_CROPS_NEAREST)
