"""API keys, scopes, per-key rate limits and CORS: the key store and buckets on their own, then a
real ``vloc serve`` (REST + public gRPC) with VLOC_AUTH=required and keys made by the real
``vloc keys`` CLI, and two gateways drawing from one bucket in one Redis."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import pytest
from prometheus_client import REGISTRY

from services.common.keys import KeyStore, hash_token
from services.common.ratelimit import MemoryBuckets, RateLimiter
from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import localization_pb2_grpc
from tests.servers import free_port, running

ORIGIN = "https://app.example"


def vloc(*args: str, keys_file: Path, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "index_builder.cli", "keys", *args],
        env={**os.environ, "VLOC_KEYS_FILE": str(keys_file)},
        capture_output=True,
        text=True,
        check=check,
    )


def create_key(keys_file: Path, name: str, maps: str = "*", rate: float = 50, burst: int = 50) -> tuple[str, str]:
    """(id, token) of a new key, made by the CLI; the token is stdout's only line."""
    out = vloc(
        "create", "--name", name, "--maps", maps, "--rate", str(rate), "--burst", str(burst), keys_file=keys_file
    )
    token = out.stdout.strip()
    key_id = next(k["id"] for k in json.loads(vloc("list", "--json", keys_file=keys_file).stdout) if k["name"] == name)
    return key_id, token


# --- the store and the buckets ------------------------------------------------------------


def test_key_store_keeps_only_hashes_and_sees_revocation(tmp_path):
    store = KeyStore(tmp_path / "keys.json")
    key, token = store.create("app", ["corridor"], rate=2, burst=3)
    assert token.startswith("vloc_") and len(token) >= 48
    text = (tmp_path / "keys.json").read_text()
    assert token not in text and hash_token(token) in text
    assert oct((tmp_path / "keys.json").stat().st_mode & 0o777) == "0o600"
    reader = KeyStore(tmp_path / "keys.json")  # another process: a server
    assert reader.lookup(token).id == key.id and reader.lookup(token + "x") is None
    assert reader.lookup(token).allows("corridor") and not reader.lookup(token).allows("town")
    store.revoke(key.id)
    assert reader.lookup(token) is None  # re-read because the file changed
    assert [k.id for k in reader.keys()] == [key.id] and reader.keys()[0].revoked_at is not None


@pytest.mark.parametrize(
    "name, maps, says",
    [
        ("", ["*"], "a key needs a name"),
        ("app", ["bad/name"], "map name 'bad/name' must be"),
        ("app", [], "at least one"),
    ],
)
def test_a_key_without_a_name_or_for_a_map_name_no_map_can_have_is_refused(name, maps, says, tmp_path):
    with pytest.raises(ValueError, match=says):
        KeyStore(tmp_path / "keys.json").create(name, maps, rate=1, burst=1)
    assert not (tmp_path / "keys.json").exists()


def test_a_key_for_a_map_not_yet_published_is_made_with_a_note(tmp_path, monkeypatch, capsys):
    """A typo in --maps (corridr) made a key that never matched, without a word."""
    from index_builder.cli import main

    monkeypatch.setenv("VLOC_MAPS_DIR", str(tmp_path / "maps"))
    keys = ["keys", "create", "--keys-file", str(tmp_path / "keys.json"), "--name", "app"]
    assert main([*keys, "--maps", "corridr"]) == 0
    out, err = capsys.readouterr()
    assert f"note: no map named corridr is published under {tmp_path / 'maps'} (VLOC_MAPS_DIR) yet" in err
    assert len(out.strip()) > 20  # the token, alone on stdout
    assert main([*keys, "--maps", "*"]) == 0
    assert "note:" not in capsys.readouterr().err


@pytest.mark.parametrize("damage", ["[]", '{"keys": [1, 2]}', '{"keys": [{"id": "k"}]}', "not json", "folder"])
def test_a_damaged_key_file_keeps_a_server_on_its_last_keys_and_the_cli_says_why(tmp_path, damage):
    """A hand edit gone wrong (valid JSON but no key list, a folder in the file's place) was a
    500 on every request and a traceback at start; the server now keeps the keys it read
    before, and reading the file directly (vloc keys list, the server's start) says what is wrong."""
    from services.common.keys import KeyFileError

    path = tmp_path / "keys.json"
    key, token = KeyStore(path).create("app", ["*"], rate=5, burst=5)
    server = KeyStore(path)
    assert server.lookup(token).id == key.id
    path.unlink()
    if damage == "folder":
        path.mkdir()
    else:
        path.write_text(damage)
    assert server.lookup(token).id == key.id  # the last good keys
    with pytest.raises(KeyFileError, match=f"the key file {path}"):
        KeyStore(path).keys()
    assert KeyStore(path).lookup(token) is None  # a server that never read good keys has none
    out = vloc("list", keys_file=path, check=False)
    assert (
        out.returncode == 2 and out.stderr.startswith(f"error: the key file {path}") and "Traceback" not in out.stderr
    )


def test_memory_bucket_rate_burst_and_quota():
    now = [1000.0]
    buckets = MemoryBuckets(clock=lambda: now[0], wall=lambda: 86_400 * 5 + now[0])
    from services.common.keys import ApiKey

    key = ApiKey(id="k1", name="n", hash="h", maps=["*"], rate=2.0, burst=3)
    assert [buckets.take(key) for _ in range(3)] == [None, None, None]
    assert buckets.take(key) == pytest.approx(0.5)  # one token in 1/rate seconds
    now[0] += 0.5
    assert buckets.take(key) is None
    quota = ApiKey(id="k2", name="n", hash="h", maps=["*"], rate=100.0, burst=100, quota_per_day=2)
    assert buckets.take(quota) is None and buckets.take(quota) is None
    assert buckets.take(quota) == pytest.approx(86_400 - 1000.5)  # until the next UTC day


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    """The test Redis (scripts/test.sh exports one) or a private one on a spare port."""
    if os.environ.get("VLOC_TEST_REDIS_URL"):
        yield os.environ["VLOC_TEST_REDIS_URL"]
        return
    if not shutil.which("redis-server"):
        pytest.fail("redis-server not found: apt-get install -y redis-server (scripts/setup.sh installs it)")
    port, pidfile = free_port(), tmp_path_factory.mktemp("redis") / "redis.pid"
    subprocess.run(
        ["redis-server", "--daemonize", "yes", "--port", str(port), "--bind", "127.0.0.1", "--save", ""]
        + ["--pidfile", str(pidfile)],
        check=True,
    )
    url = f"redis://127.0.0.1:{port}/0"
    import redis

    deadline = time.monotonic() + 10
    while True:
        try:
            redis.Redis.from_url(url).ping()
            break
        except redis.RedisError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    yield url
    subprocess.run(["kill", pidfile.read_text().strip()], check=False)


def test_redis_bucket_is_shared_between_limiters(redis_url, tmp_path):
    key, _ = KeyStore(tmp_path / "k.json").create("shared", ["*"], rate=0.01, burst=3, quota_per_day=None)
    a, b = RateLimiter(redis_url), RateLimiter(redis_url)  # two gateway replicas
    assert a.take(key) is None and b.take(key) is None and a.take(key) is None
    assert b.take(key) == pytest.approx(100, abs=1) and a.take(key) is not None
    quota, _ = KeyStore(tmp_path / "k.json").create("quota", ["*"], rate=100, burst=100, quota_per_day=2)
    assert a.take(quota) is None and b.take(quota) is None
    assert 0 < a.take(quota) <= 86_400


def test_unreachable_redis_falls_back_to_local_buckets_and_counts_it(tmp_path):
    key, _ = KeyStore(tmp_path / "k.json").create("x", ["*"], rate=0.01, burst=2)
    before = REGISTRY.get_sample_value("vloc_rate_limit_fallback_total") or 0
    limiter = RateLimiter(f"redis://127.0.0.1:{free_port()}/0")  # nothing listens there
    assert limiter.take(key) is None and limiter.take(key) is None
    assert limiter.take(key) is not None  # still limited, by this process's bucket
    assert REGISTRY.get_sample_value("vloc_rate_limit_fallback_total") - before == 3


# --- a real server ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def keys_file(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("keys") / "keys.json"


@pytest.fixture(scope="module")
def warm_key(keys_file):
    return create_key(keys_file, "warm")[1]


def gateway(maps_dir, keys_file, redis_url, log, grpc_port=None):
    port = free_port()
    args = ["serve", "--port", str(port), "--maps-dir", str(maps_dir), "--map", "corridor", "--redis-url", redis_url]
    env = {"VLOC_AUTH": "required", "VLOC_KEYS_FILE": str(keys_file), "VLOC_CORS_ORIGINS": ORIGIN}
    if grpc_port:
        args += ["--grpc-port", str(grpc_port)]
    return port, running(args, env=env, ready_url=f"http://127.0.0.1:{port}/readyz", log_path=log)


@pytest.fixture(scope="module")
def server(corridor_map, maps_dir, keys_file, warm_key, redis_url, shared_data, tmp_path_factory):
    grpc_port = free_port()
    port, proc = gateway(maps_dir, keys_file, redis_url, tmp_path_factory.mktemp("logs") / "gw.log", grpc_port)
    with proc:
        url = f"http://127.0.0.1:{port}"
        # one answer computed, so later requests for this photo are cache hits (milliseconds)
        assert post(url, shared_data, warm_key).status_code == 200
        yield {"url": url, "grpc": f"127.0.0.1:{grpc_port}"}


def query_photo(shared_data) -> bytes:
    return next((shared_data / "corridor" / "queries").glob("*frame050*")).read_bytes()


def post(url, shared_data, token=None, params=None, headers=None):
    headers = dict(headers or {})
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return httpx.post(
        f"{url}/localize",
        params=params or {},
        files={"image": ("q.jpg", query_photo(shared_data))},
        headers=headers,
        timeout=120,
    )


@pytest.mark.slow
def test_rest_keys_and_scopes(server, keys_file, shared_data):
    _, token = create_key(keys_file, "corridor-only", maps="corridor")
    url = server["url"]
    missing = post(url, shared_data)
    assert missing.status_code == 401 and missing.json()["error"]["code"] == "unauthenticated"
    assert missing.headers["www-authenticate"].startswith("Bearer")
    wrong = post(url, shared_data, "vloc_" + "x" * 43)
    assert wrong.status_code == 401 and wrong.json()["error"]["code"] == "unauthenticated"
    assert post(url, shared_data, headers={"Authorization": f"Basic {token}"}).status_code == 401
    ok = post(url, shared_data, token)
    assert ok.status_code == 200, ok.text
    assert ok.json()["map"]["name"] == "corridor"
    denied = post(url, shared_data, token, {"map": "landmarks"})
    assert denied.status_code == 403 and denied.json()["error"]["code"] == "permission_denied"
    assert "corridor" in denied.json()["error"]["message"]
    # the other data endpoints need the key too; a key lists only the maps it may query
    assert httpx.get(f"{url}/maps").status_code == 401
    assert [
        m["name"] for m in httpx.get(f"{url}/maps", headers={"Authorization": f"Bearer {token}"}).json()["maps"]
    ] == ["corridor"]
    thumb = ok.json()["candidates"][0]["thumbnail"]
    assert httpx.get(url + thumb).status_code == 401
    assert httpx.get(url + thumb, headers={"Authorization": f"Bearer {token}"}).status_code == 200
    # probes, metrics and the docs stay open
    for path in ("/healthz", "/readyz", "/metrics", "/openapi.json", "/docs", "/"):
        assert httpx.get(url + path).status_code == 200, path


@pytest.mark.slow
def test_the_cli_client_sends_its_api_key(server, warm_key, shared_data, tmp_path):
    """`vloc localize` had no way to send a key: a server with VLOC_AUTH=required answered it 401."""
    photo = tmp_path / "q.jpg"
    photo.write_bytes(query_photo(shared_data))

    def localize(*extra: str, env: dict | None = None) -> subprocess.CompletedProcess:
        command = [sys.executable, "-m", "index_builder.cli", "localize", str(photo), "--server", server["url"]]
        environment = {k: v for k, v in os.environ.items() if k != "VLOC_API_KEY"}
        return subprocess.run(
            [*command, *extra], capture_output=True, text=True, timeout=120, env={**environment, **(env or {})}
        )

    refused = localize()
    assert refused.returncode == 1 and "error 401: " in refused.stderr, refused.stderr
    for answered in (localize("--api-key", warm_key), localize(env={"VLOC_API_KEY": warm_key})):
        assert answered.returncode == 0, answered.stderr
        assert answered.stdout.startswith("status: ") and "https://www.openstreetmap.org/?mlat=" in answered.stdout


@pytest.mark.slow
def test_revoked_key_is_refused_by_the_running_server(server, keys_file):
    key_id, token = create_key(keys_file, "revoke-me")
    auth = {"Authorization": f"Bearer {token}"}
    assert httpx.get(f"{server['url']}/maps", headers=auth).status_code == 200
    vloc("revoke", key_id, keys_file=keys_file)
    deadline = time.monotonic() + 2
    while httpx.get(f"{server['url']}/maps", headers=auth).status_code != 401:
        assert time.monotonic() < deadline, "the revoked key still works after 2 s"
        time.sleep(0.1)
    listing = vloc("list", keys_file=keys_file).stdout
    assert key_id in listing and token not in listing and token[9:] not in listing


@pytest.mark.slow
def test_burst_beyond_the_rate_is_429_with_retry_after(server, keys_file, shared_data):
    _, token = create_key(keys_file, "bursty", rate=0.5, burst=2)
    codes = [post(server["url"], shared_data, token) for _ in range(3)]  # cache hits: milliseconds each
    assert [r.status_code for r in codes[:2]] == [200, 200]
    limited = codes[2]
    assert limited.status_code == 429 and limited.json()["error"]["code"] == "rate_limited"
    retry = int(limited.headers["retry-after"])
    assert 1 <= retry <= 2
    time.sleep(retry)
    assert post(server["url"], shared_data, token).status_code == 200


@pytest.mark.slow
def test_grpc_keys_scopes_and_limits(server, keys_file, shared_data):
    _, token = create_key(keys_file, "grpc", maps="corridor", rate=0.02, burst=2)
    photo = query_photo(shared_data)
    with grpc.insecure_channel(server["grpc"]) as channel:
        stub = localization_pb2_grpc.LocalizationStub(channel)

        def call(metadata=(), image=photo, map_name=""):
            return stub.Localize(
                pb.LocalizeRequest(image=image, options=pb.LocalizeOptions(map=map_name)),
                metadata=metadata,
                timeout=120,
            )

        def code(**kw):
            with pytest.raises(grpc.RpcError) as err:
                call(**kw)
            return err.value

        assert code().code() == grpc.StatusCode.UNAUTHENTICATED
        assert code(metadata=(("authorization", "Bearer vloc_nope"),)).code() == grpc.StatusCode.UNAUTHENTICATED
        auth = (("authorization", f"Bearer {token}"),)
        denied = code(metadata=auth, map_name="landmarks")  # refused before its token is taken
        assert denied.code() == grpc.StatusCode.PERMISSION_DENIED and "corridor" in denied.details()
        assert call(metadata=auth).map.name == "corridor"
        assert code(metadata=auth, image=b"").code() == grpc.StatusCode.INVALID_ARGUMENT  # takes a token too
        limited = code(metadata=auth)
        assert limited.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        trailers = dict(limited.trailing_metadata())
        assert int(trailers["retry-after"]) >= 1 and trailers["vloc-error-code"] == "rate_limited"
        # a stream is refused before its first frame without a key
        frames = iter([pb.Frame(index=0, image=photo)])
        with pytest.raises(grpc.RpcError) as err:
            list(stub.LocalizeSequence(frames, timeout=60))
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED


@pytest.mark.slow
def test_two_gateways_share_one_bucket_in_redis(
    server, corridor_map, maps_dir, keys_file, redis_url, shared_data, tmp_path
):
    _, token = create_key(keys_file, "replicas", rate=0.01, burst=2)
    port, proc = gateway(maps_dir, keys_file, redis_url, tmp_path / "gw2.log")
    with proc:
        other = f"http://127.0.0.1:{port}"
        assert post(server["url"], shared_data, token).status_code == 200
        assert post(other, shared_data, token).status_code == 200
        # the bucket held 2: each gateway sees what the other took
        assert post(server["url"], shared_data, token).status_code == 429
        assert post(other, shared_data, token).status_code == 429


@pytest.mark.slow
def test_cors_preflight_only_for_allowed_origins(server):
    preflight = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "authorization"}
    ok = httpx.options(f"{server['url']}/localize", headers={"Origin": ORIGIN, **preflight})
    assert ok.status_code == 200 and ok.headers["access-control-allow-origin"] == ORIGIN
    assert "authorization" in ok.headers["access-control-allow-headers"].lower()
    other = httpx.options(f"{server['url']}/localize", headers={"Origin": "https://evil.example", **preflight})
    assert "access-control-allow-origin" not in other.headers
    # an error answer carries the headers too, so a page can read why it was refused
    refused = httpx.get(f"{server['url']}/maps", headers={"Origin": ORIGIN})
    assert refused.status_code == 401 and refused.headers["access-control-allow-origin"] == ORIGIN
