"""The real REST server on loopback, real fixture photos, real maps."""

from __future__ import annotations

import io

import httpx
import pytest
from PIL import Image

from services.common.geo import haversine_m
from tests.servers import free_port, running
from tests.test_common_images import png_bomb


@pytest.fixture(scope="module")
def server(corridor_map, landmarks_map, maps_dir, tmp_path_factory):
    port = free_port()
    log = tmp_path_factory.mktemp("logs") / "gateway.log"
    with running(
        ["serve", "--port", str(port), "--maps-dir", str(maps_dir)],
        ready_url=f"http://127.0.0.1:{port}/readyz",
        log_path=log,
    ):
        yield f"http://127.0.0.1:{port}"


def post(server, path, params=None, **kw):
    with open(path, "rb") as handle:
        return post_bytes(server, handle.read(), params, **kw)


def post_bytes(server, payload, params=None, **kw):
    return httpx.post(f"{server}/localize", params=params or {}, files={"image": ("q.jpg", payload)}, timeout=120, **kw)


def query_coords(path):
    f = path.name.split("@")
    return float(f[5]), float(f[6])


def test_landmark_queries_come_back_within_25_m(server, shared_data):
    queries = sorted((shared_data / "landmarks" / "queries").glob("*.jpg"))
    within = 0
    for q in queries:
        r = post(server, q, {"map": "landmarks", "until": "retrieve"})
        assert r.status_code == 200, r.text
        body = r.json()
        loc = body["location"]
        assert loc["stage"] == "retrieve" and loc["accuracy_m"] == 25.0 and 0 <= loc["confidence"] <= 1
        within += haversine_m(*query_coords(q), loc["lat"], loc["lon"]) <= 25
    # measured: 2 of 5 at R@1 (docs/descriptor.md); the Sacre-Coeur query is one of them
    assert within >= 2


def test_sacre_coeur_query_in_detail(server, shared_data):
    q = next((shared_data / "landmarks" / "queries").glob("*sacre_coeur*"))
    r = post(server, q, {"map": "landmarks", "top_k": 3})
    body = r.json()
    assert body["status"] in ("ok", "low_confidence")
    assert haversine_m(48.88671, 2.34310, body["location"]["lat"], body["location"]["lon"]) < 1
    assert len(body["candidates"]) == 3 and all("sacre_coeur" in c["path"] for c in body["candidates"][:2])
    stages = {s["stage"]: s for s in body["stages"]}
    assert stages["retrieve"]["status"] in ("ok", "low_confidence")
    assert stages["classify"]["status"] == "skipped" and "Divide&Classify" in stages["classify"]["reason"]
    assert body["map"]["name"] == "landmarks" and len(body["request_id"]) == 16
    assert {"decode", "extract", "search", "cascade"} <= set(body["timings_ms"])
    thumb = httpx.get(server + body["candidates"][0]["thumbnail"])
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg"
    assert Image.open(io.BytesIO(thumb.content)).size[0] <= 320


def test_corridor_query_with_a_prior(server, shared_data):
    q = next((shared_data / "corridor" / "queries").glob("*frame050*"))
    lat, lon = query_coords(q)
    body = post(server, q, {"map": "corridor", "prior_lat": lat, "prior_lon": lon, "prior_radius_m": 30}).json()
    assert haversine_m(lat, lon, body["location"]["lat"], body["location"]["lon"]) <= 25
    assert all(c["distance_to_prior_m"] <= 30 for c in body["candidates"])
    assert next(s for s in body["stages"] if s["stage"] == "retrieve")["detail"]["prior"]["radius_m"] == 30


def test_maps_health_and_docs(server):
    maps = httpx.get(f"{server}/maps").json()["maps"]
    assert {m["name"] for m in maps} == {"corridor", "landmarks"}
    assert httpx.get(f"{server}/healthz").json() == {"status": "ok"}
    assert httpx.get(f"{server}/readyz").json()["status"] == "ready"
    spec = httpx.get(f"{server}/openapi.json").json()
    assert "/localize" in spec["paths"] and "LocalizeOut" in spec["components"]["schemas"]
    page = httpx.get(server + "/")
    assert page.status_code == 200 and "Localize" in page.text


@pytest.mark.parametrize(
    "case,status,code,message",
    [
        ("truncated", 400, "invalid_image", "truncated or corrupt"),
        ("text", 400, "invalid_image", "not an image"),
        ("bomb", 413, "image_too_large", "decompression bomb"),
        ("empty", 400, "invalid_image", "empty"),
    ],
)
def test_bad_uploads_get_a_clear_4xx(server, shared_data, case, status, code, message):
    photo = (shared_data / "pairs" / "sacre_coeur1.jpg").read_bytes()
    data = {
        "truncated": photo[: len(photo) // 3],
        "text": b"this is not an image\n" * 50,
        "bomb": png_bomb(20000, 20000),
        "empty": b"",
    }[case]
    r = post_bytes(server, data, {"map": "landmarks"})
    assert r.status_code == status, r.text
    assert r.json()["error"]["code"] == code and message in r.json()["error"]["message"]


def test_oversized_upload_is_refused_before_reading(server):
    r = post_bytes(server, b"\xff" * (21 * 1024 * 1024), {"map": "landmarks"})
    message = r.json()["error"]["message"]
    assert r.status_code == 413 and "(the photo and the form around it); a photo may have" in message, message


@pytest.mark.parametrize(
    "params,message",
    [
        ({"map": "atlantis"}, "unknown map 'atlantis'; maps available: corridor, landmarks"),
        ({"map": "landmarks", "until": "teleport"}, "until"),
        ({"map": "landmarks", "top_k": 0}, "top_k"),
        ({"map": "landmarks", "budget_ms": -5}, "budget_ms"),
        ({"map": "landmarks", "prior_lat": 10}, "a prior needs all of prior_lat, prior_lon and prior_radius_m"),
        ({"map": "landmarks", "prior_lat": 95, "prior_lon": 0, "prior_radius_m": 10}, "prior.lat"),
        ({}, "name a map with ?map=..."),
    ],
)
def test_bad_options_get_a_clear_4xx(server, shared_data, params, message):
    r = post(server, shared_data / "pairs" / "sacre_coeur1.jpg", params)
    assert r.status_code in (404, 422), r.text
    assert message in r.json()["error"]["message"]


def test_options_as_a_json_part(server, shared_data):
    q = next((shared_data / "landmarks" / "queries").glob("*sacre_coeur*"))
    r = post(server, q, data={"options": '{"map": "landmarks", "top_k": 2, "until": "retrieve"}'})
    assert r.status_code == 200 and len(r.json()["candidates"]) == 2
    r = post(server, q, data={"options": '{"map": "landmarks", "warp": 9}'})
    assert r.status_code == 422 and "warp" in r.json()["error"]["message"]
    r = post(server, q, data={"options": "{not json"})
    assert r.status_code == 422 and "not valid JSON" in r.json()["error"]["message"]


def test_missing_image_part(server):
    r = httpx.post(
        f"{server}/localize", params={"map": "landmarks"}, headers={"x-request-id": "no-image-1"}, timeout=30
    )
    assert r.status_code == 422 and "image" in r.json()["error"]["message"]
    assert r.json()["request_id"] == "no-image-1"  # the framework's own 422s carried none


def test_a_photo_sent_as_a_text_field_says_how_to_send_the_file(server):
    """curl -F image=photo.jpg (no @) sends the text: the answer read "Value error, Expected
    UploadFile, received: <class 'str'>"."""
    r = httpx.post(f"{server}/localize", params={"map": "landmarks"}, data={"image": "photo.jpg"}, timeout=30)
    assert r.status_code == 422
    assert "image: this is a text field, not a file: " in r.json()["error"]["message"]
    assert "curl -F image=@photo.jpg" in r.json()["error"]["message"]


def test_cli_client_prints_the_answer(server, shared_data):
    import subprocess
    import sys

    q = next((shared_data / "landmarks" / "queries").glob("*sacre_coeur*"))
    out = subprocess.run(
        # HOST:PORT, as curl takes it (it said "Request URL is missing an 'http://' or 'https://' protocol")
        [sys.executable, "-m", "index_builder.cli", "localize", str(q), "--server", server.removeprefix("http://")]
        + ["--map", "landmarks"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "location: 48.88671" in out.stdout and "from stage 'retrieve'" in out.stdout


def test_cli_client_says_what_went_wrong(server, shared_data, tmp_path):
    """No traceback and no build's wording: a photo that is not there, an HTTP server that is
    not vloc, a vloc error of a sequence (its message, not the body's repr)."""
    import http.server
    import subprocess
    import sys
    import threading

    def vloc(*args):
        return subprocess.run(
            [sys.executable, "-m", "index_builder.cli", "localize", *args], capture_output=True, text=True, timeout=120
        )

    out = vloc(str(tmp_path / "missing.jpg"), "--server", server)
    assert out.returncode == 2 and out.stderr.strip() == f"error: no photo at {tmp_path / 'missing.jpg'}", out.stderr
    out = vloc(str(tmp_path), "--server", server)  # a folder: "no photo at" it, it said
    assert out.returncode == 2 and out.stderr.strip().endswith(
        "is a folder: add --sequence to localize its frames in order, or name one photo"
    ), out.stderr
    other = http.server.HTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)  # POST: a 501 page
    threading.Thread(target=other.serve_forever, daemon=True).start()
    try:
        q = next((shared_data / "landmarks" / "queries").glob("*sacre_coeur*"))
        out = vloc(str(q), "--server", f"http://127.0.0.1:{other.server_port}")
        assert out.returncode == 2 and "answered HTTP 501 (text/html" in out.stderr, out.stderr
        assert "not vloc's JSON" in out.stderr and "Traceback" not in out.stderr, out.stderr
    finally:
        other.shutdown()
    out = vloc(str(shared_data / "landmarks" / "queries"), "--sequence", "--map", "nope", "--server", server)
    assert out.returncode == 1 and "error 404: unknown map 'nope'" in out.stderr, out.stderr


def test_cli_client_ends_quietly_when_its_reader_goes_away(server, shared_data):
    """`vloc localize ... | head -0`: the pipe's reader is gone before the answer is printed.
    A shell tool ends quietly with 128 + SIGPIPE; vloc said "error: Broken pipe"."""
    import signal
    import subprocess
    import sys

    q = next((shared_data / "landmarks" / "queries").glob("*sacre_coeur*"))
    args = [sys.executable, "-m", "index_builder.cli", "localize", str(q), "--server", server, "--map", "landmarks"]
    cli = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    cli.stdout.close()  # before the interpreter has even started: the answer comes seconds later
    _, stderr = cli.communicate(timeout=120)
    assert cli.returncode == 128 + signal.SIGPIPE and stderr == b"", stderr


def test_an_extreme_aspect_ratio_upload_is_refused_and_the_server_keeps_answering(server, shared_data):
    """The upload that once took the server down: 1.6 MP, 6250:1, which a shorter-side-512
    resize would have turned into 1.6 G pixels."""
    from tests.test_common_images import png_strip

    r = post_bytes(server, png_strip(100_000, 16), {"map": "landmarks", "until": "retrieve"})
    assert r.status_code == 400 and "aspect ratio" in r.json()["error"]["message"], r.text
    r = post_bytes(server, png_strip(1900, 100), {"map": "landmarks", "until": "retrieve"})  # 19:1 is served
    assert r.status_code == 200 and r.json()["location"] is not None, r.text
    assert post(server, shared_data / "pairs" / "sacre_coeur1.jpg", {"map": "landmarks"}).status_code == 200


@pytest.mark.parametrize(
    "options,message",
    [
        ("[" * 100_000 + "]" * 100_000, "bytes; at most"),
        ('{"prior":' * 100 + "1" + "}" * 100, "nests deeper than"),
        (
            '{"map": "landmarks", "intrinsics": {"model": "PINHOLE", "width": 160, "height": 120, "params": [NaN, 1, 80, 60]}}',
            "finite number",
        ),
        (
            '{"map": "landmarks", "intrinsics": {"model": "PINHOLE", "width": 160, "height": 120, '
            '"params": [1e308, 1e308, 1e308, -1e308]}}',
            "focal length",
        ),
        ('{"map": "landmarks", "init_pose": [Infinity, 0, 0, 0, 0, 0, 0]}', "finite number"),
        ('{"map": "landmarks", "init_pose": [0, 0, 0, 0, 0, 0, 0]}', "quaternion"),
        ('{"map": "landmarks", "prior": {"lat": NaN, "lon": 0, "radius_m": 5}}', "finite number"),
    ],
)
def test_hostile_options_get_a_422_with_the_reason(server, shared_data, options, message):
    r = post(server, shared_data / "pairs" / "sacre_coeur1.jpg", data={"options": options})
    assert r.status_code == 422, r.text
    assert message in r.json()["error"]["message"]


def test_serve_refuses_stage_addresses_without_a_distributed_gateway(tmp_path, capsys):
    """--rerank / --pose without --descriptor and --index were dropped: the gateway ran every
    stage itself and never called the services it was given."""
    from index_builder.cli import main

    assert main(["serve", "--maps-dir", str(tmp_path), "--rerank", "127.0.0.1:50063", "--pose", "127.0.0.1:50064"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --rerank and --pose name stage services of a distributed gateway"), err


@pytest.mark.parametrize(
    "argv, says",
    [
        (
            ["index", "--map", "corridor", "--redis-url", "redis://h:6379/0"],
            "--map and --redis-url apply to the gateway",
        ),
        (["pose", "--grpc-port", "50051"], "--grpc-port applies to the gateway, not to `vloc serve pose`"),
        (["--metrics-port", "9100"], "--metrics-port applies to a stage service, not to `vloc serve gateway`"),
    ],
)
def test_serve_refuses_flags_of_the_other_role(argv, says, tmp_path, capsys):
    """`vloc serve index --map corridor` served without the flag, and the gateway ignored
    --metrics-port: a flag the role does not read is refused, naming the role it is for."""
    from index_builder.cli import main

    assert main(["serve", *argv, "--maps-dir", str(tmp_path)]) == 2
    assert says in capsys.readouterr().err


def test_demo_refuses_a_taken_port_before_it_builds(tmp_path, capsys):
    """The port was tried only after the 2.5-minute build."""
    import socket

    from index_builder.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["demo", "--workdir", str(tmp_path / "demo"), "--port", str(port)]) == 2
    assert f"cannot serve on 127.0.0.1:{port}" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()  # nothing was generated


@pytest.mark.parametrize("target", ["localhost", "localhost:0", "127.0.0.1:99999", ":50061", "127.0.0.1:port"])
def test_probe_refuses_a_target_it_cannot_dial(target, capsys):
    """A bare host or an impossible port was dialled, and reported UNAVAILABLE after the
    timeout as if a server were down; it is a usage error (exit 2) saying what is accepted."""
    from index_builder.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["probe", target])
    assert stop.value.code == 2
    assert "neither HOST:PORT (a port 1-65535) nor a URL" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, says",
    [
        (["serve", "--port", "99999"], "argument --port: '99999' is not a port: it must be 1-65535"),
        (["serve", "--grpc-port", "0"], "argument --grpc-port: '0' is not a port"),
        (["serve", "index", "--metrics-port", "-1"], "argument --metrics-port: '-1' is not a port"),
        (["demo", "--port", "70000"], "argument --port: '70000' is not a port"),
        (["serve", "--descriptor", "nonsense", "--index", "127.0.0.1:50062"], "'nonsense' is not HOST:PORT"),
        (["serve", "--descriptor", "http://127.0.0.1:50061"], "is not HOST:PORT with a port 1-65535"),
        (["serve", "--index", "127.0.0.1:99999"], "'127.0.0.1:99999' is not HOST:PORT"),
        (["jobs", "--limit", "0"], "argument --limit: '0': it must be a whole number above 0"),
    ],
)
def test_ports_addresses_and_counts_are_checked_by_the_parser(argv, says, capsys):
    """--port 99999 was bind()'s OverflowError traceback, --grpc-port 0 no gRPC API without a
    word, --descriptor nonsense a gateway answering 503 to every request (a port of 99999
    wrapped round to 34463), --limit 0 every job."""
    from index_builder.cli import main

    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2 and says in capsys.readouterr().err


def test_a_stage_address_from_the_environment_is_checked_and_rest_and_grpc_need_two_ports(monkeypatch, capsys):
    from index_builder.cli import main

    monkeypatch.setenv("VLOC_INDEX_ADDR", "127.0.0.1:99999")
    assert main(["serve"]) == 2
    assert capsys.readouterr().err == (
        "error: VLOC_INDEX_ADDR='127.0.0.1:99999': '127.0.0.1:99999' is not HOST:PORT with a port 1-65535 "
        "(for example 127.0.0.1:50061)\n"
    )
    monkeypatch.delenv("VLOC_INDEX_ADDR")
    assert main(["serve", "--port", "8123", "--grpc-port", "8123"]) == 2
    assert "--port and --grpc-port are both 8123" in capsys.readouterr().err
