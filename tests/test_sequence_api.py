"""Sequences through a real ``vloc serve`` (REST + public gRPC) on the real corridor map: a
stream of the query traversal over gRPC with a jump (the kidnapped robot), the REST multipart and
session forms, and every bad input getting its status; in process, how often a frame is decoded."""

from __future__ import annotations

import json
import time

import grpc
import httpx
import pytest
from fastapi.testclient import TestClient

from services.common import images
from services.common.config import Settings
from services.common.geo import haversine_m
from services.common.images import open_checked
from services.embedded import build_embedded_app
from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import localization_pb2_grpc
from tests.servers import free_port, running

pytestmark = pytest.mark.slow
IDLE_S = 8  # long enough for a loaded CI machine between a session's requests
MAX_STREAMS = 2  # VLOC_MAX_SEQUENCE_STREAMS of this server


@pytest.fixture(scope="module")
def server(corridor_map, maps_dir, tmp_path_factory):
    port, grpc_port = free_port(), free_port()
    log = tmp_path_factory.mktemp("logs") / "gateway.log"
    with running(
        # a default map: frames without options are localized (on it)
        ["serve", "--port", str(port), "--grpc-port", str(grpc_port), "--maps-dir", str(maps_dir), "--map", "corridor"],
        env={
            "VLOC_SEQUENCE_IDLE_S": str(IDLE_S),
            "VLOC_MAX_SEQUENCE_STREAMS": str(MAX_STREAMS),
            "OMP_NUM_THREADS": "1",
        },
        ready_url=f"http://127.0.0.1:{port}/readyz",
        log_path=log,
    ):
        yield {"url": f"http://127.0.0.1:{port}", "grpc": f"127.0.0.1:{grpc_port}"}


@pytest.fixture(scope="module")
def queries(shared_data):
    return sorted((shared_data / "corridor" / "queries").glob("*.jpg"))


def coords(path):
    f = path.name.split("@")
    return float(f[5]), float(f[6])


def error_m(path, location):
    return float(haversine_m(*coords(path), location.lat, location.lon))


def stub(server):
    return localization_pb2_grpc.LocalizationStub(grpc.insecure_channel(server["grpc"]))


OPTIONS = pb.LocalizeOptions(map="corridor", until="retrieve")


def test_a_streamed_traversal_is_tracked_and_relocalized_after_a_jump(server, queries):
    # frames 0..59, then the robot is carried to frame 90 (30 frames, 300 m on) and goes on;
    # its odometry keeps saying 10 m per frame, as a kidnapped robot's would
    order = list(range(60)) + list(range(90, 111))
    frames = [
        pb.Frame(
            image=queries[i].read_bytes(),
            index=k,
            timestamp_s=float(k),
            options=OPTIONS if k == 0 else None,
            odometry=pb.Odometry(distance_m=10.0) if k else None,
        )
        for k, i in enumerate(order)
    ]
    updates = list(stub(server).LocalizeSequence(iter(frames), timeout=600))
    assert [u.index for u in updates] == list(range(len(order)))
    assert all(u.HasField("track") and u.track.stage == "track" for u in updates)
    errors = [error_m(queries[i], u.track) for i, u in zip(order, updates)]
    # after a few frames every answer is within 25 m (measured: from the first frame on)
    assert max(errors[5:60]) <= 25
    # after the jump: re-localized within a few frames (measured: the 5th), flagged once, then right
    back = next(k for k in range(60, len(order)) if errors[k] <= 25)
    assert back <= 66, errors[60:70]
    assert any(u.relocalized for u in updates[60 : back + 1])
    assert not any(u.relocalized for u in updates[6:60])
    assert max(errors[back:]) <= 25
    # honest numbers: confidences are probabilities, accuracies cover the right answers
    assert all(0 <= u.track.confidence <= 1 and u.track.accuracy_m > 0 for u in updates)
    right = [u.track.confidence for e, u in zip(errors, updates) if e <= 25]
    wrong = [u.track.confidence for e, u in zip(errors, updates) if e > 25]
    assert sum(right) / len(right) > sum(wrong) / len(wrong)
    assert updates[-1].track_frames == len(order) and updates[-1].frame.status in ("ok", "low_confidence")


def rpc_error(server, frames) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as err:
        list(stub(server).LocalizeSequence(iter(frames), timeout=120))
    return err.value


@pytest.mark.parametrize(
    "frames, code, words",
    [
        ([pb.Frame(image=b"GIF89a not really", index=0, options=OPTIONS)], "INVALID_ARGUMENT", "image"),
        ([pb.Frame(index=0, options=OPTIONS)], "INVALID_ARGUMENT", "no image bytes"),
        (
            [pb.Frame(image=b"x", index=0, options=OPTIONS, odometry=pb.Odometry(distance_m=float("nan")))],
            "INVALID_ARGUMENT",
            "finite",
        ),
        (
            [pb.Frame(image=b"x", index=0, options=OPTIONS, odometry=pb.Odometry(distance_m=-3))],
            "INVALID_ARGUMENT",
            "outside",
        ),
        ([pb.Frame(image=b"x", index=0, options=OPTIONS, timestamp_s=float("inf"))], "INVALID_ARGUMENT", "finite"),
    ],
)
def test_bad_frames_get_a_status(server, frames, code, words):
    err = rpc_error(server, frames)
    assert err.code() == grpc.StatusCode[code] and words in err.details()


def test_frames_out_of_order_are_refused(server, queries):
    frames = [pb.Frame(image=queries[i].read_bytes(), index=i, options=OPTIONS) for i in (3, 4)]
    frames.append(pb.Frame(image=queries[2].read_bytes(), index=2))
    err = rpc_error(server, frames)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "index 2 came after 4" in err.details()
    backwards = [
        pb.Frame(image=queries[0].read_bytes(), index=0, timestamp_s=10.0, options=OPTIONS),
        pb.Frame(image=queries[1].read_bytes(), index=1, timestamp_s=9.0),
    ]
    err = rpc_error(server, backwards)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "before the previous frame" in err.details()


def test_a_frame_that_changes_the_streams_options_is_refused(server, queries):
    """A stream's options come from its first frame that carries them; a later frame that
    changed them was once ignored without a word (the client believed it had switched maps or
    stages). Repeating them unchanged is fine; changing them ends the stream, saying why."""
    repeated = [pb.Frame(image=queries[i].read_bytes(), index=i, options=OPTIONS) for i in (5, 6)]
    assert [u.index for u in stub(server).LocalizeSequence(iter(repeated), timeout=120)] == [5, 6]
    changed = [
        pb.Frame(image=queries[5].read_bytes(), index=5, options=OPTIONS),
        pb.Frame(image=queries[6].read_bytes(), index=6, options=pb.LocalizeOptions(map="corridor", until="classify")),
    ]
    err = rpc_error(server, changed)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "frame 6 changes the options" in err.details() and "start a new stream" in err.details()


def test_options_first_sent_after_frames_were_localized_with_the_defaults_are_refused(server, queries):
    """Frames 0-1 without options ran on the defaults; frame 2 naming a map was taken as the
    stream's options and switched the map mid-stream, though a stream's options are fixed."""
    frames = [pb.Frame(image=queries[i].read_bytes(), index=i) for i in (0, 1)]
    frames.append(pb.Frame(image=queries[2].read_bytes(), index=2, options=OPTIONS))
    err = rpc_error(server, frames)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, err
    assert "frame 2 carries options, but the stream's first frames were localized without any" in err.details()


def test_open_streams_are_bounded_and_the_server_keeps_answering(server, queries):
    """Each open stream holds a server thread until it ends, however seldom it sends: eight
    streams that sent one frame each once took every thread, and health checks and Localize
    calls then timed out. Beyond VLOC_MAX_SEQUENCE_STREAMS a stream is refused at once; health
    checks and unary calls keep answering; a stream that ends makes room for another."""
    import threading

    from services.common.grpc_service import check_health

    image = queries[10].read_bytes()
    releases = [threading.Event() for _ in range(MAX_STREAMS)]

    def held_open(release):
        yield pb.Frame(image=image, index=0, options=OPTIONS)
        release.wait(120)

    streams = [stub(server).LocalizeSequence(held_open(r), timeout=300) for r in releases]
    try:
        assert [next(s).index for s in streams] == [0] * MAX_STREAMS  # open, each answered once
        err = rpc_error(server, [pb.Frame(image=image, index=0, options=OPTIONS)])
        assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, err
        assert f"{MAX_STREAMS} sequence streams are open" in err.details()
        assert check_health(server["grpc"], 10) == "SERVING"
        answer = stub(server).Localize(pb.LocalizeRequest(image=image, options=OPTIONS), timeout=60)
        assert answer.status in ("ok", "low_confidence")
        releases[0].set()
        assert list(streams[0]) == []  # it ended without another update
        deadline = time.monotonic() + 10  # the server frees the slot as the call ends
        while True:
            try:
                updates = list(stub(server).LocalizeSequence(iter([pb.Frame(image=image, index=0, options=OPTIONS)])))
                break
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and time.monotonic() < deadline, exc
                time.sleep(0.2)
        assert [u.index for u in updates] == [0]
    finally:
        for release in releases:
            release.set()


def test_streams_cancelled_as_they_open_give_their_slots_back(server, queries):
    """A stream cancelled before its handler ran kept its slot for ever (gRPC runs no callback
    for a call already over, and the slot was given back only by one): a hundred opened and
    cancelled at once left every slot taken, and each later stream RESOURCE_EXHAUSTED until a
    restart. Afterwards the server must still open MAX_STREAMS streams at once."""
    import threading

    image = queries[10].read_bytes()

    def one_frame_then_wait(release):
        yield pb.Frame(image=image, index=0, options=OPTIONS)
        release.wait(120)

    never = threading.Event()
    for _ in range(100):
        stub(server).LocalizeSequence(one_frame_then_wait(never), timeout=30).cancel()
    never.set()
    releases = [threading.Event() for _ in range(MAX_STREAMS)]
    deadline = time.monotonic() + 30  # the cancelled calls end on the server's side
    try:
        while True:
            streams = [stub(server).LocalizeSequence(one_frame_then_wait(r), timeout=300) for r in releases]
            try:
                assert [next(s).index for s in streams] == [0] * MAX_STREAMS
                break
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and time.monotonic() < deadline, exc
                for s in streams:
                    s.cancel()
                time.sleep(0.5)
    finally:
        for release in releases:
            release.set()


def test_a_stalled_stream_is_closed(server, queries):
    def stalls():
        yield pb.Frame(image=queries[0].read_bytes(), index=0, options=OPTIONS)
        time.sleep(IDLE_S + 5)  # the server gives up after IDLE_S
        yield pb.Frame(image=queries[1].read_bytes(), index=1)

    start = time.monotonic()
    err = rpc_error(server, stalls())
    assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED and f"no frame for {IDLE_S} s" in err.details()
    assert time.monotonic() - start < IDLE_S + 5 + 60
    # the server still answers
    assert httpx.get(server["url"] + "/readyz", timeout=10).status_code == 200


def post_sequence(server, paths, **form):
    files = [("images", (p.name, p.read_bytes(), "image/jpeg")) for p in paths]
    data = {"options": json.dumps({"map": "corridor", "until": "retrieve"}), **form}
    return httpx.post(server["url"] + "/localize/sequence", files=files, data=data, timeout=300)


def test_rest_sequence_answers_every_frame_and_the_track(server, queries):
    frames = queries[20:28]
    r = post_sequence(server, frames, odometry_m=json.dumps([None] + [10.0] * 7))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["session"] is None and [f["index"] for f in body["frames"]] == list(range(8))
    assert all(f["answer"]["map"]["name"] == "corridor" for f in body["frames"])
    assert body["track"] == body["frames"][-1]["track"] and body["track"]["frames"] == 8
    assert haversine_m(*coords(frames[-1]), body["track"]["lat"], body["track"]["lon"]) <= 25


def test_rest_session_continues_the_track(server, queries):
    first = post_sequence(server, queries[40:43], session="new").json()
    session = first["session"]
    assert session and first["track"]["frames"] == 3
    second = post_sequence(server, queries[43:46], session=session, first_index="3").json()
    assert second["session"] == session and second["track"]["frames"] == 6
    assert haversine_m(*coords(queries[45]), second["track"]["lat"], second["track"]["lon"]) <= 25
    again = post_sequence(server, queries[46:47], session=session, first_index="2")
    assert again.status_code == 422 and "must be sent in order" in again.json()["error"]["message"]
    unknown = post_sequence(server, queries[:1], session="no-such-session")
    assert unknown.status_code == 404 and "session=new" in unknown.json()["error"]["message"]


@pytest.mark.parametrize(
    "form, status, words",
    [
        ({"odometry_m": "[NaN]"}, 422, "finite"),
        ({"odometry_m": "[1, 2]"}, 422, "one number per image"),
        ({"timestamps_s": "not json"}, 422, "JSON array"),
        ({"timestamps_s": '["noon"]'}, 422, "numbers"),
        # nesting the JSON parser would recurse into until it fails (a 500 before)
        ({"odometry_m": "[" * 3000 + "]" * 3000}, 422, "needs at most 128"),
        ({"timestamps_s": "[[[[1]]]]"}, 422, "flat JSON array"),
    ],
)
def test_rest_bad_sequence_fields(server, queries, form, status, words):
    r = post_sequence(server, queries[:1], **form)
    assert r.status_code == status and words in r.json()["error"]["message"], r.text


def test_rest_a_frame_refused_fails_the_request_before_any_work_and_keeps_the_session(server, queries):
    """Frames 2, 3 and a non-image: the 400 came after frames 2 and 3 had been localized and fed
    to the track, their answers lost, and sending them again was refused as out of order."""
    first = post_sequence(server, queries[0:2], session="new").json()
    session = first["session"]
    bad = [("images", (p.name, p.read_bytes(), "image/jpeg")) for p in queries[2:4]]
    bad.append(("images", ("4.jpg", b"not an image", "image/jpeg")))
    data = {"options": json.dumps({"map": "corridor", "until": "retrieve"}), "session": session, "first_index": "2"}
    r = httpx.post(server["url"] + "/localize/sequence", files=bad, data=data, timeout=300)
    assert r.status_code == 400, r.text
    assert r.json()["error"]["message"].startswith("frame 4: ") and "no frame of this request was localized" in r.text
    again = post_sequence(server, queries[2:4], session=session, first_index="2")
    assert again.status_code == 200, again.text
    assert [f["index"] for f in again.json()["frames"]] == [2, 3] and again.json()["track"]["frames"] == 4
    # each frame localized as /localize localizes a photo: its decode and cascade times
    assert {"decode", "cascade"} <= again.json()["frames"][0]["answer"]["timings_ms"].keys()


@pytest.mark.parametrize("pixel_limit, decodes", [(None, 3), (160 * 120, 5)])
def test_rest_sequence_frames_are_decoded_once_while_they_fit(
    corridor_map, maps_dir, queries, monkeypatch, pixel_limit, decodes
):
    """The check that refuses a bad frame before any work decoded every frame, and each was
    decoded again to be localized; now a checked frame is kept for its localization while the
    kept ones hold no more than one photo of the largest size (here, with 160x120 frames at a
    limit of 160x120 pixels, the first only)."""
    calls = []  # every decode_photo opens its bytes here, whoever imported it
    monkeypatch.setattr(images, "open_checked", lambda *a: calls.append(a) or open_checked(*a))
    limits = {"max_image_pixels": pixel_limit} if pixel_limit else {}
    client = TestClient(build_embedded_app(Settings(maps_dir=maps_dir, cache_ttl_s=0, **limits)))
    files = [("images", (p.name, p.read_bytes(), "image/jpeg")) for p in queries[:3]]
    r = client.post(
        "/localize/sequence", files=files, data={"options": json.dumps({"map": "corridor", "until": "retrieve"})}
    )
    assert r.status_code == 200, r.text
    assert len(calls) == decodes and all("decode" in f["answer"]["timings_ms"] for f in r.json()["frames"])


def test_rest_refuses_too_many_frames_and_non_images(server, queries):
    r = httpx.post(
        server["url"] + "/localize/sequence",
        files=[("images", (f"{i}.jpg", b"x", "image/jpeg")) for i in range(33)],
        data={"options": json.dumps({"map": "corridor"})},
        timeout=60,
    )
    assert r.status_code == 413 and "at most 32" in r.json()["error"]["message"]
    r = httpx.post(
        server["url"] + "/localize/sequence",
        files=[("images", ("a.jpg", b"not an image", "image/jpeg"))],
        data={"options": json.dumps({"map": "corridor"})},
        timeout=60,
    )
    assert r.status_code == 400


def test_cli_localizes_a_folder_as_a_sequence(server, queries, tmp_path):
    import subprocess
    import sys

    frames = tmp_path / "frames"
    frames.mkdir()
    for q in queries[30:36]:
        (frames / q.name).write_bytes(q.read_bytes())
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "index_builder.cli",
            "localize",
            str(frames),
            "--sequence",
            "--server",
            server["url"],
            "--map",
            "corridor",
            "--until",
            "retrieve",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    body = json.loads(out.stdout)
    assert [f["index"] for f in body["frames"]] == list(range(6)) and body["session"]
    last = body["frames"][-1]["track"]
    assert last["frames"] == 6 and haversine_m(*coords(queries[35]), last["lat"], last["lon"]) <= 25
    missing = subprocess.run(
        [
            sys.executable,
            "-m",
            "index_builder.cli",
            "localize",
            str(tmp_path / "nope"),
            "--sequence",
            "--server",
            server["url"],
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert missing.returncode == 2 and "not one" in missing.stderr
