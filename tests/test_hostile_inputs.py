"""A corpus of hostile uploads and options, by category, against the real server (`vloc serve`
with its REST port and its public gRPC API): every one is answered with an answer or a 4xx /
INVALID_ARGUMENT that says why, never a 5xx, UNKNOWN or INTERNAL, and the server still answers
a normal query afterwards.

Extends tests/test_gateway_e2e.py (bombs, the 100,000:1 strip, the options-part size and depth)
and tests/test_common_images.py (the decoder on its own).
"""

from __future__ import annotations

import base64
import io
import json
import math
import struct
import zlib

import grpc
import httpx
import numpy as np
import pytest
from PIL import Image, features

from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import localization_pb2_grpc
from tests.servers import free_port, running

ACCEPTED = "JPEG, PNG or WebP"
FAST = {"map": "landmarks", "until": "retrieve"}  # the cascade's cheap part: inputs are what is tested


@pytest.fixture(scope="module")
def photo(shared_data) -> Image.Image:
    with Image.open(shared_data / "pairs" / "sacre_coeur1.jpg") as img:
        return img.convert("RGB").resize((320, 240))


@pytest.fixture(scope="module")
def server(corridor_map, landmarks_map, maps_dir, tmp_path_factory):
    port, grpc_port = free_port(), free_port()
    log = tmp_path_factory.mktemp("logs") / "hostile.log"
    with running(
        ["serve", "--port", str(port), "--grpc-port", str(grpc_port), "--maps-dir", str(maps_dir)],
        ready_url=f"http://127.0.0.1:{port}/readyz",
        log_path=log,
    ):
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            grpc.channel_ready_future(channel).result(timeout=60)
            yield f"http://127.0.0.1:{port}", channel, log
    assert "Traceback" not in log.read_text(), log.read_text()[-4000:]


def encode(img: Image.Image, fmt: str, **save) -> bytes:
    buffer = io.BytesIO()
    img.save(buffer, format=fmt, **save)
    return buffer.getvalue()


def post(url: str, data: bytes, params: dict | None = None, options: str | None = None) -> httpx.Response:
    return httpx.post(
        f"{url}/localize",
        params=FAST if params is None else params,
        files={"image": ("upload", data)},
        data={"options": options} if options is not None else None,
        timeout=120,
    )


def rpc(channel, image: bytes, **options):
    stub = localization_pb2_grpc.LocalizationStub(channel)
    opts = pb.LocalizeOptions(**{"map": "landmarks", "until": "retrieve", **options})
    try:
        return grpc.StatusCode.OK, stub.Localize(pb.LocalizeRequest(image=image, options=opts), timeout=120)
    except grpc.RpcError as exc:
        return exc.code(), exc.details()


def assert_answered_or_refused(r: httpx.Response, message: str | None = None):
    """A 200 with a location, or a 400 naming what is accepted."""
    assert r.status_code in (200, 400), r.text
    if r.status_code == 200:
        assert r.json()["location"] is not None
    else:
        assert r.json()["error"]["code"] == "invalid_image"
        if message:
            assert message in r.json()["error"]["message"], r.text


def assert_grpc_like_rest(code, detail, rest_status: int):
    assert code in (grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT), (code, detail)
    assert (code == grpc.StatusCode.OK) == (rest_status == 200), (code, detail, rest_status)
    if code != grpc.StatusCode.OK:
        assert detail


# ---------------------------------------------------------------------------------------- formats


def writable_formats() -> list[str]:
    Image.init()
    return sorted(Image.SAVE)


def every_format(photo: Image.Image) -> dict[str, bytes]:
    """The photo in every format this Pillow writes (those it cannot write here are left out:
    EPS without Ghostscript, ...), and the animated kinds."""
    out = {}
    for fmt in writable_formats():
        for img in (photo, photo.convert("L"), photo.convert("1")):  # XBM and friends take 1-bit only
            try:
                out[fmt] = encode(img, fmt)
                break
            except Exception:  # noqa: BLE001 - a writer that refuses this mode or needs a missing library
                continue
    frames = [photo, photo.rotate(10), photo.rotate(20)]
    out["animated GIF"] = encode(frames[0], "GIF", save_all=True, append_images=frames[1:], duration=100)
    if features.check("webp"):
        out["animated WEBP"] = encode(frames[0], "WEBP", save_all=True, append_images=frames[1:], duration=100)
    out["APNG"] = encode(frames[0], "PNG", save_all=True, append_images=frames[1:], duration=100)
    return out


def test_every_pillow_format_is_answered_or_refused_by_name(server, photo):
    url, channel, _ = server
    corpus = every_format(photo)
    assert {"BMP", "TIFF", "GIF", "ICO", "PPM", "TGA", "PNG", "JPEG", "WEBP"} <= set(corpus)
    if features.check("jpg_2000"):
        assert "JPEG2000" in corpus
    outcome = {}
    for name, data in corpus.items():
        r = post(url, data)
        assert_answered_or_refused(r, ACCEPTED)
        assert_grpc_like_rest(*rpc(channel, data), r.status_code)
        outcome[name] = r.status_code
    # the accepted formats are localized, whatever their container's extras (animation: frame 1)
    assert all(outcome[f] == 200 for f in ("JPEG", "PNG", "WEBP", "APNG", "animated WEBP") if f in outcome), outcome
    assert outcome["BMP"] == outcome["GIF"] == outcome["TIFF"] == 400


# ------------------------------------------------------------------------------------------ modes


@pytest.mark.parametrize(
    "mode,fmt",
    [("CMYK", "JPEG"), ("L", "JPEG"), ("I;16", "PNG"), ("P", "PNG"), ("LA", "PNG"), ("RGBA", "PNG"), ("1", "PNG")]
    + [("RGBA", "WEBP"), ("L", "PNG")],
)
def test_every_pixel_mode_is_localized(server, photo, mode, fmt):
    url, channel, _ = server
    if mode == "I;16":
        img = Image.fromarray(np.asarray(photo.convert("L"), dtype=np.uint16) * 257)
        assert img.mode == "I;16"
    elif mode == "P":
        img = photo.convert("P", palette=Image.Palette.ADAPTIVE, colors=64)
    else:
        img = photo.convert(mode)
    data = encode(img, fmt)
    r = post(url, data)
    assert r.status_code == 200 and r.json()["location"] is not None, r.text
    code, _ = rpc(channel, data)
    assert code == grpc.StatusCode.OK


# ----------------------------------------------------------------------------------- broken bytes


def png_chunks(data: bytes) -> list[tuple[int, bytes]]:
    """(offset, type) of each chunk of a PNG."""
    out, at = [], 8
    while at < len(data):
        (length,) = struct.unpack(">I", data[at : at + 4])
        out.append((at, data[at + 4 : at + 8]))
        at += 12 + length
    return out


def broken_corpus(photo: Image.Image) -> dict[str, bytes]:
    png, jpeg, webp = encode(photo, "PNG"), encode(photo, "JPEG"), encode(photo, "WEBP")
    chunks = dict((kind, at) for at, kind in png_chunks(png))
    idat = chunks[b"IDAT"]
    (idat_len,) = struct.unpack(">I", png[idat : idat + 4])
    bad_crc = bytearray(png)
    bad_crc[idat + 8 + idat_len] ^= 0xFF  # the IDAT chunk's CRC
    bad_ihdr_crc = bytearray(png)
    bad_ihdr_crc[8 + 8 + 13] ^= 0xFF
    zeroed = bytearray(png)
    zeroed[idat + 8 : idat + 8 + idat_len] = bytes(idat_len)
    zeroed[idat + 8 + idat_len : idat + 12 + idat_len] = struct.pack(
        ">I", zlib.crc32(b"IDAT" + bytes(idat_len)) & 0xFFFFFFFF
    )
    corpus = {
        "zero bytes": b"",
        "one byte": b"\xff",
        "JPEG SOI only": b"\xff\xd8",
        "PNG bad IDAT CRC": bytes(bad_crc),
        "PNG bad IHDR CRC": bytes(bad_ihdr_crc),
        "PNG zeroed IDAT": bytes(zeroed),
        "PNG without IEND": png[: chunks[b"IEND"]],
    }
    for name, data in (("PNG", png), ("JPEG", jpeg), ("WEBP", webp)):
        for cut in (4, 16, 64, len(data) // 4, len(data) // 2, len(data) - 16, len(data) - 2):
            corpus[f"{name} cut at {cut} of {len(data)}"] = data[:cut]
    # EXIF: a 60 KB segment of well-formed tags, and one of garbage behind the Exif header
    exif = Image.Exif()
    exif[0x010E] = "x" * 60_000  # ImageDescription
    exif[0x0112] = 6
    corpus["JPEG with a 60 KB EXIF"] = encode(photo, "JPEG", exif=exif)
    garbage = b"Exif\x00\x00MM\x00\x2a\x00\x00\x00\x08" + b"\xff" * 65_000
    corpus["JPEG with a garbage EXIF"] = (
        jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(garbage) + 2) + garbage + jpeg[2:]
    )
    corpus["JPEG with 200 APP segments"] = jpeg[:2] + (b"\xff\xe2\xff\xf0" + b"\x00" * 65_518) * 200 + jpeg[2:]
    return corpus


def test_broken_and_truncated_uploads_are_refused_or_answered(server, photo):
    url, channel, _ = server
    corpus = broken_corpus(photo)
    outcome = {}
    for name, data in corpus.items():
        r = post(url, data)
        assert_answered_or_refused(r)
        assert_grpc_like_rest(*rpc(channel, data), r.status_code)
        outcome[name] = r.status_code
    # the decoder checks every PNG chunk's CRC (Pillow's load() alone skips IDAT's, and decoded a
    # damaged last IDAT with rows of black); a zeroed IDAT with a recomputed CRC is still not caught
    for name in ("zero bytes", "one byte", "JPEG SOI only", "PNG bad IHDR CRC", "PNG bad IDAT CRC", "PNG without IEND"):
        assert outcome[name] == 400, (name, outcome)
    assert all(code == 400 for name, code in outcome.items() if "cut at 16 " in name or "cut at 4 " in name)
    assert outcome["JPEG with a 60 KB EXIF"] == 200  # a big but well-formed EXIF is no reason to refuse


# ------------------------------------------------------------------------------------------ shapes


@pytest.mark.parametrize(
    "size,status",
    [((16, 16), 200), ((15, 300), 400), ((320, 16), 200), ((336, 16), 400), ((16, 320), 200), ((4000, 3), 400)],
)
def test_extreme_shapes(server, size, status):
    url, channel, _ = server
    pixels = np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    data = encode(Image.fromarray(pixels), "PNG")
    r = post(url, data)
    assert r.status_code == status, r.text
    assert_grpc_like_rest(*rpc(channel, data), r.status_code)


# ----------------------------------------------------------------------------------------- numbers

NON_FINITE = ["nan", "NaN", "inf", "-inf", "Infinity", "1e400", "-1e400"]
ABSURD = ["1e308", "-1e308", str(2**64), str(-(2**63)), "0", "-1", "1e-320"]
QUERY_NUMBERS = ["budget_ms", "top_k", "top_cells", "rerank_k", "prior_lat", "prior_lon", "prior_radius_m"]


def test_non_finite_and_absurd_query_numbers_get_a_422(server, photo):
    url, _, _ = server
    data = encode(photo, "JPEG")
    prior = {"prior_lat": "48.8867", "prior_lon": "2.3431", "prior_radius_m": "50"}
    for name in QUERY_NUMBERS:
        for value in NON_FINITE + ABSURD:
            params = {**FAST, **(prior if name.startswith("prior") else {}), name: value}
            r = post(url, data, params)
            if name.startswith("prior") and value in ("0", "-1", "1e-320") and (name, value) not in REFUSED_PRIORS:
                assert r.status_code == 200, (name, value, r.text)  # a real place, a tiny radius
                continue
            assert r.status_code == 422, (name, value, r.text)
            message = r.json()["error"]["message"]
            assert name in message or name.replace("_", ".", 1) in message, (name, value, r.text)


def test_undeclared_query_parameters_and_form_fields_get_a_422_naming_them(server, photo):
    """A misspelt option is refused, not ignored: answered with the defaults, the user would
    believe it had been read. /localize/sequence reads no query parameter at all."""
    url, _, _ = server
    data = encode(photo, "JPEG")
    r = post(url, data, {**FAST, "topk": "5", "stages": "all"})
    assert r.status_code == 422, r.text
    message = r.json()["error"]["message"]
    assert "'stages', 'topk'" in message and "top_k" in message and "budget_ms" in message, message
    r = httpx.post(
        f"{url}/localize/sequence",
        params={"map": "landmarks"},
        files=[("images", ("a.jpg", data)), ("images", ("b.jpg", data))],
        timeout=120,
    )
    assert r.status_code == 422, r.text
    assert "'map'" in r.json()["error"]["message"] and "'options' part" in r.json()["error"]["message"], r.text
    r = httpx.post(
        f"{url}/localize", params=FAST, files={"image": ("q.jpg", data)}, data={"option": '{"top_k": 5}'}, timeout=120
    )
    assert r.status_code == 422, r.text
    assert "'option'" in r.json()["error"]["message"] and "image, options" in r.json()["error"]["message"], r.text
    assert post(url, data, {**FAST, "top_k": "5"}, options='{"top_k": 4}').status_code == 200  # declared ones pass
    # a part sent twice: the last was localized and the first dropped without a word
    r = httpx.post(
        f"{url}/localize", params=FAST, files=[("image", ("a.jpg", data)), ("image", ("b.jpg", data))], timeout=120
    )
    assert r.status_code == 422 and "form field 'image' sent 2 times; /localize takes one" in r.text, r.text
    # ... and the OpenAPI document says so, so a schema-valid request never carries another field
    bodies = httpx.get(f"{url}/openapi.json", timeout=60).json()["components"]["schemas"]
    forms = {name: b for name, b in bodies.items() if name.startswith("Body_localize")}
    assert len(forms) == 2 and all(b["additionalProperties"] is False for b in forms.values()), forms


def test_the_map_endpoints_refuse_undeclared_parameters_and_name_a_missing_image(server):
    """A thumbnail took ?size=10 and answered the same picture, unlike /localize; an image id
    the map does not have was 'map_not_found'."""
    url, _, _ = server
    r = httpx.get(f"{url}/maps/landmarks/images/0/thumbnail", params={"size": 10}, timeout=60)
    assert r.status_code == 422 and "unknown query parameter 'size'" in r.json()["error"]["message"], r.text
    assert "takes version" in r.json()["error"]["message"], r.text
    r = httpx.get(f"{url}/maps", params={"name": "landmarks"}, timeout=60)
    assert r.status_code == 422 and r.json()["error"]["message"].endswith("/maps takes no query parameters"), r.text
    r = httpx.get(f"{url}/maps/landmarks/images/999999/thumbnail", timeout=60)
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", r.text
    assert "has no image 999999 (its ids are 0 to 17)" in r.json()["error"]["message"], r.text
    assert httpx.get(f"{url}/maps/landmarks/images/0/thumbnail", timeout=60).headers["content-type"] == "image/jpeg"


def test_a_thumbnail_version_cannot_reach_outside_its_map(server):
    """?version=../corridor/<v> answered corridor's image under the landmarks URL (and so past
    a key scoped to landmarks), ?version=../../x reached outside the maps directory: a version
    is one folder name, anything else is refused (422) before any file is opened."""
    url, _, _ = server
    maps = httpx.get(f"{url}/maps", timeout=60).json()["maps"]
    corridor = next(m["version"] for m in maps if m["name"] == "corridor")
    for version in (f"../corridor/{corridor}", "../../escape", "..", ".", "v1/../v2"):
        r = httpx.get(f"{url}/maps/landmarks/images/0/thumbnail", params={"version": version}, timeout=60)
        assert r.status_code == 422, (version, r.status_code, r.text[:200])
        assert "version: String should match pattern" in r.json()["error"]["message"], r.text
    r = httpx.get(f"{url}/maps/landmarks/images/0/thumbnail", params={"version": corridor}, timeout=60)
    assert r.status_code == 404 and r.json()["error"]["code"] == "map_not_found", r.text


def test_what_starlette_refuses_comes_in_the_error_shape_too(server):
    """A body the multipart parser cannot read, a path that does not exist, a method a path does
    not take: refused before any handler runs, and still {"error": {"code", "message"}}, not
    Starlette's bare {"detail"} (schemathesis found the first)."""
    url, _, _ = server
    broken = b'--abc\r\nContent-Disposition: form-data; name="image"; filename="a"\r\nBad\rHeader: x\r\n\r\nxx\r\n--abc--\r\n'
    # each endpoint names its own parts: /localize/sequence takes 'images', not 'image'
    for path, parts in (
        ("/localize", "'image', 'options'"),
        ("/localize/sequence", "'first_index', 'images', 'odometry_m', 'options', 'session', 'timestamps_s'"),
    ):
        r = httpx.post(
            f"{url}{path}", content=broken, headers={"content-type": "multipart/form-data; boundary=abc"}, timeout=60
        )
        assert r.status_code == 400 and r.json()["error"]["code"] == "invalid_request", r.text
        assert r.json()["error"]["message"].endswith(f"send multipart/form-data with the parts {parts}"), r.text
    r = httpx.post(f"{url}/localise", timeout=60)
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", r.text
    assert "POST /localise" in r.json()["error"]["message"] and "/docs" in r.json()["error"]["message"], r.text
    r = httpx.get(f"{url}/localize", timeout=60)
    assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed", r.text
    assert r.headers["allow"] == "POST", r.headers


REFUSED_PRIORS = {("prior_radius_m", "0"), ("prior_radius_m", "-1")}
# a sub-normal 1e-320 is in bounds where 0 is: a coordinate, a radius, a translation, a principal point
REFUSED_TINY = {"budget_ms", "top_k", "top_cells", "rerank_k", "intrinsics.width", "intrinsics.height"}
REFUSED_TINY |= {"init_pose.0", "intrinsics.params.0", "intrinsics.params.1"}


def json_options() -> list[tuple[str, str]]:
    """(field, options JSON) with a non-finite or absurd number in each numeric field."""
    valid = {
        "map": "landmarks",
        "until": "retrieve",
        "budget_ms": 5000,
        "top_k": 5,
        "top_cells": 10,
        "rerank_k": 5,
        "prior": {"lat": 48.8867, "lon": 2.3431, "radius_m": 50},
        "init_pose": [1, 0, 0, 0, 0, 0, 0],
        "intrinsics": {"model": "PINHOLE", "width": 320, "height": 240, "params": [300, 300, 160, 120]},
    }
    values = ["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1e308", "-1e308", str(10**30), "1e-320"]
    out = []

    def put(path: list, value: str):
        doc = json.loads(json.dumps(valid))
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = "@@"
        return json.dumps(doc).replace('"@@"', value)

    paths = [["budget_ms"], ["top_k"], ["top_cells"], ["rerank_k"]]
    paths += [["prior", k] for k in ("lat", "lon", "radius_m")]
    paths += [["init_pose", i] for i in range(7)]
    paths += [["intrinsics", "width"], ["intrinsics", "height"]] + [["intrinsics", "params", i] for i in range(4)]
    for path in paths:
        for value in values:
            out.append((".".join(map(str, path)), value, put(path, value)))
    return out


def test_non_finite_and_absurd_json_numbers_get_a_422(server, photo):
    url, _, _ = server
    data = encode(photo, "JPEG")
    for field, value, options in json_options():
        r = post(url, data, {}, options)
        if value == "1e-320" and field not in REFUSED_TINY:
            assert r.status_code == 200, (field, value, r.text)
            continue
        assert r.status_code == 422, (field, value, r.text)
        assert field.split(".")[0] in r.json()["error"]["message"], (field, value, r.text)


def test_non_finite_and_absurd_grpc_numbers_get_invalid_argument(server, photo):
    _, channel, _ = server
    data = encode(photo, "JPEG")
    bad = [math.nan, math.inf, -math.inf, 1e308, -1e308]
    cases = [dict(prior=pb.Prior(lat=v, lon=2.3, radius_m=50)) for v in bad]
    cases += [dict(prior=pb.Prior(lat=48.8, lon=v, radius_m=50)) for v in bad]
    cases += [dict(prior=pb.Prior(lat=48.8, lon=2.3, radius_m=v)) for v in bad]
    cases += [
        dict(init_pose=[1, 0, 0, 0, 0, 0, 0][:i] + [v] + [1, 0, 0, 0, 0, 0, 0][i + 1 :]) for i in range(7) for v in bad
    ]
    cases += [dict(init_pose=[1, 0, 0]), dict(init_pose=[0] * 7), dict(init_pose=[1.0] * 700)]
    cases += [
        dict(intrinsics=pb.Intrinsics(model="PINHOLE", width=320, height=240, params=[v, 300, 160, 120])) for v in bad
    ]
    cases += [dict(intrinsics=pb.Intrinsics(model="PINHOLE", width=2**32 - 1, height=240, params=[300, 300, 160, 120]))]
    cases += [dict(intrinsics=pb.Intrinsics(model="FISHEYE", width=320, height=240, params=[300]))]
    cases += [dict(budget_ms=2**32 - 1), dict(top_k=2**32 - 1), dict(top_cells=2**32 - 1), dict(rerank_k=2**32 - 1)]
    cases += [dict(until="teleport")]
    # echoed strings past gRPC's 16 KB metadata hard limit: without a bound on the message the
    # call is refused with RESOURCE_EXHAUSTED (between 8 and 16 KB only sometimes)
    cases += [dict(map="x" * 100_000), dict(until="u" * 100_000)]
    cases += [dict(intrinsics=pb.Intrinsics(model="F" * 100_000, width=320, height=240, params=[300]))]
    for options in cases:
        code, detail = rpc(channel, data, **options)
        assert code in (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND), (options, code, detail)
        assert detail, options
        assert len(detail) < 2_000, (options, len(detail))


def test_a_name_no_map_can_have_is_malformed_not_missing(server, photo):
    """A map name outside the names a map may have was answered 404 / NOT_FOUND, as if the map
    could still be built; it is a malformed request. A well-formed unknown name stays not found."""
    url, channel, _ = server
    data = encode(photo, "JPEG")
    for bad in ("../../etc/passwd", "x" * 65, "-leading-dash"):
        code, detail = rpc(channel, data, map=bad)
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "must be 1-64 characters" in detail, (bad, code, detail)
        r = post(url, data, {"map": bad})
        assert r.status_code == 422 and "must be 1-64 characters" in r.json()["error"]["message"], (bad, r.text)
        r = post(url, data, {}, options=json.dumps({"map": bad}))
        assert r.status_code == 422, (bad, r.text)
    code, detail = rpc(channel, data, map="no-such-map")
    assert code == grpc.StatusCode.NOT_FOUND and "landmarks" in detail, detail
    r = post(url, data, {"map": "no-such-map"})
    assert r.status_code == 404 and "landmarks" in r.json()["error"]["message"], r.text


def test_request_ids_that_would_forge_log_lines_are_refused(server, photo):
    """A client's request id is written into every log line of its request and echoed back: a
    line break in it forged log lines, 100 KB of it came back in the answer."""
    url, channel, log = server
    data = encode(photo, "JPEG")
    good = "robot-7.frame-0042"
    r = httpx.post(
        f"{url}/localize", params=FAST, files={"image": ("q.jpg", data)}, headers={"x-request-id": good}, timeout=60
    )
    assert r.status_code == 200 and r.headers["x-request-id"] == good and r.json()["request_id"] == good
    for bad in ("two words", "x" * 129, "tab\there"):
        r = httpx.post(
            f"{url}/localize", params=FAST, files={"image": ("q.jpg", data)}, headers={"x-request-id": bad}, timeout=60
        )
        assert r.status_code == 400 and r.json()["error"]["code"] == "invalid_input", (bad, r.text)
        assert "request id" in r.json()["error"]["message"] and r.headers["x-request-id"] != bad
    stub = localization_pb2_grpc.LocalizationStub(channel)
    options = pb.LocalizeOptions(map="landmarks", until="retrieve")
    for bad in ("forged\n07:00:00 INFO    vloc.gateway: all is well", "y" * 100_000):
        with pytest.raises(grpc.RpcError) as refused:
            stub.Localize(pb.LocalizeRequest(image=data, options=options, request_id=bad), timeout=60)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "request id" in refused.value.details()
    assert "all is well" not in log.read_text()


# ---------------------------------------------------------------------------------- malformed gRPC


def test_malformed_grpc_messages_get_invalid_argument(server, photo):
    _, channel, _ = server
    localize = channel.unary_unary(
        "/vloc.v1.Localization/Localize", request_serializer=None, response_deserializer=None
    )
    valid = pb.LocalizeRequest(
        image=encode(photo, "JPEG"), options=pb.LocalizeOptions(map="landmarks")
    ).SerializeToString()
    corpus = [
        b"\xff" * 64,  # field 31, wire type 7: no such wire type
        b"\x0a\xff\xff\xff\xff\x0f",  # image: a length far beyond the message
        b"\x12\x05\x0a\x03ab",  # options: a length longer than what follows
        valid[: len(valid) // 2],  # truncated inside the image bytes
        b"\x0a",  # a tag without its field
        b"\x08" + b"\xff" * 11,  # a varint longer than 10 bytes
        b"\x1a\x02\xc3\x28",  # request_id: invalid UTF-8 in a string field
    ]
    for raw in corpus:
        with pytest.raises(grpc.RpcError) as info:
            localize(raw, timeout=60)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (
            raw[:16],
            info.value.code(),
            info.value.details(),
        )
        assert info.value.details(), raw[:16]
    # an empty message parses (every field default): no map, no image, refused as such
    with pytest.raises(grpc.RpcError) as info:
        localize(b"", timeout=60)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and info.value.details()


# -------------------------------------------------------------------------------- still answering


def test_the_server_still_answers_after_the_corpus(server, shared_data):
    """Runs last in this module (pytest keeps the file's order): after every case above."""
    url, channel, _ = server
    photo_bytes = (shared_data / "pairs" / "sacre_coeur1.jpg").read_bytes()
    r = post(url, photo_bytes, {"map": "landmarks"})
    assert r.status_code == 200 and r.json()["status"] in ("ok", "low_confidence"), r.text
    code, answer = rpc(channel, photo_bytes, until="rerank")
    assert code == grpc.StatusCode.OK and answer.location.lat


# ------------------------------------------------------------------ input-driven allocations (town)


@pytest.fixture(scope="module")
def town_server(town, tmp_path_factory):
    """`vloc serve` on the demo town: every stage, refinement included (renders sized from the
    request's image and intrinsics)."""
    artifact, queries = town
    port = free_port()
    log = tmp_path_factory.mktemp("logs") / "town.log"
    with running(
        ["serve", "--port", str(port), "--maps-dir", str(artifact.dir.parent.parent)],
        ready_url=f"http://127.0.0.1:{port}/readyz",
        log_path=log,
    ):
        yield f"http://127.0.0.1:{port}", artifact, sorted(queries.glob("*.png")) + sorted(queries.glob("*.jpg"))
    assert "Traceback" not in log.read_text(), log.read_text()[-4000:]


def test_inputs_that_size_allocations_are_bounded_and_the_server_keeps_answering(town_server):
    """Each input here sizes an allocation: a 36 MP image (descriptor preprocessing, re-ranking's
    downscale, the refine cameras, the match and render PNGs), intrinsics at their bounds (the
    camera is resized to the query image, never allocated at the request's width x height), a
    pose looking away from the scene and a budget too small to score a pose (both once answered
    500: a NaN pose score reached the response)."""
    url, artifact, queries = town_server
    name = artifact.name
    pose = [float(v) for v in (*artifact.images.qvec[0], *artifact.images.tvec[0])]
    ramp = np.tile(np.linspace(0, 255, 6000, dtype=np.uint8), (6000, 1))
    huge = encode(Image.fromarray(np.stack([ramp, ramp.T, ramp], -1)), "PNG", compress_level=1)
    assert len(huge) < 20 * 1024 * 1024
    far = [1, 0, 0, 0, 1e7, 1e7, 1e7]  # in bounds, nowhere near the scene
    # at the bounds: the largest focal length, the principal point at the schema's bound and half
    # the image above it
    intrinsics = {"model": "PINHOLE", "width": 100_000, "height": 100_000, "params": [1e6, 1e6, 1e5, -5e4]}
    cases = [
        (huge, {"map": name, "matches_png": True}),
        (huge, {"map": name, "init_pose": pose, "intrinsics": intrinsics, "matches_png": True}),
        (queries[0].read_bytes(), {"map": name, "init_pose": far}),
        (queries[0].read_bytes(), {"map": name, "init_pose": pose, "budget_ms": 1}),
        (
            queries[0].read_bytes(),
            {"map": name, "init_pose": pose, "intrinsics": {**intrinsics, "width": 1, "height": 1}},
        ),
    ]
    for data, options in cases:
        r = post(url, data, {}, json.dumps(options))
        assert r.status_code == 200, (options, r.text[:2000])
        body = r.json()
        refine = next(s for s in body["stages"] if s["stage"] == "refine")
        assert refine["status"] in ("ok", "low_confidence", "no_match", "timeout", "skipped"), refine
        if "pose" in body:
            assert math.isfinite(body["pose"]["score"])
        if options.get("init_pose") == far:  # PnP needs no start: it answers from the candidates
            # (MCLoc from this pose, with nothing to score, is test_cascade_stages' on a map without SfM)
            assert refine["status"] == "ok" and body["pose"]["method"] in ("pnp", "pnp+mcloc"), refine
        for png in body.get("images", {}).values():
            with Image.open(io.BytesIO(base64.b64decode(png))) as img:
                assert max(img.size) <= 10_000, img.size  # drawn at a bounded size, not the upload's
        if options.get("intrinsics", {}).get("width") == 1:
            # a 1x1 camera is not this 320x240 photo's: refine says so (it was stretched to fit)
            assert refine["status"] == "skipped" and "the aspect ratios differ" in refine["reason"], refine
    # the sensor's intrinsics with the photo turned: refine skipped, naming the turn, the answer stands
    turned = {"model": "PINHOLE", "width": 240, "height": 320, "params": [300.0, 300.0, 120.0, 160.0]}
    r = post(url, queries[0].read_bytes(), {}, json.dumps({"map": name, "intrinsics": turned}))
    refine = next(s for s in r.json()["stages"] if s["stage"] == "refine")
    assert r.status_code == 200 and r.json()["location"] is not None, r.text
    assert refine["status"] == "skipped" and "is 320x240 (turned: give the width and height" in refine["reason"], refine
    r = post(url, queries[0].read_bytes(), {"map": name})
    assert r.status_code == 200 and r.json()["location"] is not None, r.text
