"""No answer a client can provoke names the server's paths: a gateway whose maps directory has a
distinctive path is asked everything that used to put it (or a file's path under it) in an answer,
REST and gRPC, and the path is in none of the bodies; the server's log carries it for the operator,
and so does the CLI's own error line."""

from __future__ import annotations

import io
import json
import logging
import shutil

import grpc
import numpy as np
import pytest
from fastapi.testclient import TestClient

from index_builder.build import BuildOptions
from index_builder.build_job import BuildJob
from services.common.config import Settings
from services.common.mapstore import MapWriter
from services.common.readiness import MapReadiness
from services.embedded import build_embedded_app
from services.proto_gen.vloc.v1 import localization_pb2 as pb
from services.proto_gen.vloc.v1 import localization_pb2_grpc
from tests.test_build_job import queue, redis_url  # noqa: F401 (fixtures: a Redis of the tests' own)
from tests.test_mapstore import FIELDS, table

SECRET = "srv-secret-layout-7f3a"  # in the maps directory's path: no answer may contain it


def tiny_map(maps_dir, name: str, version: str) -> None:
    """A real map folder written by MapWriter (two images, descriptors), published."""
    with MapWriter(maps_dir, name, version) as writer:
        writer.save_images(table())
        np.save(writer.dir / "descriptors.npy", np.eye(2, 4, dtype=np.float32))
        writer.publish(FIELDS)


@pytest.fixture
def maps_dir(tmp_path):
    path = tmp_path / SECRET / "maps"
    path.mkdir(parents=True)
    return path


def photo() -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.new("RGB", (64, 48), (120, 90, 60)).save(out, "JPEG")
    return out.getvalue()


PHOTO = photo()


def assert_no_path(text: str, maps_dir) -> None:
    assert SECRET not in text and str(maps_dir) not in text, text


def readyz_with_readiness(app, client):
    """``/readyz`` as `vloc serve` answers it: from the gateway's MapReadiness, checked now."""
    readiness = MapReadiness(app.state.cascade.registry, lambda n, v: None, ready_without_maps=False, check_s=3600)
    readiness.start()
    readiness.stop()
    app.state.readiness = readiness
    return client.get("/readyz")


def test_rest_and_grpc_answers_name_maps_not_the_servers_paths(maps_dir, caplog):
    from services.gateway.grpc_api import public_grpc_server

    settings = Settings(maps_dir=maps_dir, cache_ttl_s=0)
    app = build_embedded_app(settings)
    bodies = []
    with caplog.at_level(logging.INFO), TestClient(app) as client:
        # no map published at all
        r = client.get("/readyz")
        assert r.status_code == 503 and r.json()["reason"] == "no map is published yet", r.text
        bodies.append(r.text)
        r = readyz_with_readiness(app, client)
        assert r.status_code == 503 and r.json()["reason"] == "no map is published yet", r.text
        bodies.append(r.text)
        app.state.readiness = None
        for url in ("/localize", "/localize?map=nowhere"):
            r = client.post(url, files={"image": ("q.jpg", PHOTO)})
            assert r.status_code == 404 and r.json()["error"]["code"] == "map_not_found", r.text
            assert "no map is published yet" in r.json()["error"]["message"]
            bodies.append(r.text)
        r = client.get("/maps/nowhere/images/0/thumbnail")
        assert r.status_code == 404, r.text
        bodies.append(r.text)

        # a map whose published version's manifest is broken, one whose CURRENT names no version
        tiny_map(maps_dir, "city", "v1")
        (maps_dir / "city" / "v1" / "manifest.json").write_text("{not json")
        tiny_map(maps_dir, "town", "v1")
        (maps_dir / "town" / "CURRENT").write_text("../../etc\n")
        r = client.get("/maps")
        assert r.status_code == 200, r.text
        errors = {m["name"]: m["error"] for m in r.json()["maps"]}
        assert "map city/v1: manifest.json is not a valid manifest" in errors["city"]["message"], errors
        assert "map town: its CURRENT names '../../etc'" in errors["town"]["message"], errors
        bodies.append(r.text)
        for name in ("city", "town"):
            r = client.post(f"/localize?map={name}", files={"image": ("q.jpg", PHOTO)})
            assert r.status_code >= 400, r.text
            bodies.append(r.text)
        r = client.get("/maps/city/images/0/thumbnail")
        bodies.append(r.text)
        r = readyz_with_readiness(app, client)
        assert r.status_code == 503 and set(r.json()["unavailable"]) == {"city", "town"}, r.text
        bodies.append(r.text)

        # the published version's folder gone (no version before it), its manifest unreadable
        shutil.rmtree(maps_dir / "town")
        tiny_map(maps_dir, "port", "v1")
        shutil.rmtree(maps_dir / "port" / "v1")
        tiny_map(maps_dir, "bay", "v1")
        (maps_dir / "bay" / "v1" / "manifest.json").unlink()
        (maps_dir / "bay" / "v1" / "manifest.json").mkdir()  # a read of it fails with an OSError
        r = readyz_with_readiness(app, client)
        unavailable = r.json()["unavailable"]
        assert r.status_code == 503 and "its version v1 is missing" in unavailable["port"], r.text
        assert "map bay/v1: manifest unreadable: IsADirectoryError" in unavailable["bay"], r.text
        bodies.append(r.text)
        for name in ("port", "bay"):
            r = client.post(f"/localize?map={name}", files={"image": ("q.jpg", PHOTO)})
            assert 400 <= r.status_code < 600, r.text
            bodies.append(r.text)

        # the public gRPC API tells the same errors
        server = public_grpc_server(
            app.state.cascade, settings, app.state.default_map, 0, app.state.auth, app.state.admission
        ).start()
        try:
            with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
                stub = localization_pb2_grpc.LocalizationStub(channel)
                for name in ("nowhere", "city", "port"):
                    request = pb.LocalizeRequest(image=PHOTO, options=pb.LocalizeOptions(map=name))
                    with pytest.raises(grpc.RpcError) as err:
                        stub.Localize(request, timeout=30)
                    bodies.append(f"{err.value.code()} {err.value.details()}")
        finally:
            server.stop(0)
    assert len(bodies) > 15
    for body in bodies:
        assert_no_path(body, maps_dir)
    assert "map_not_found" in bodies[2] and "StatusCode.NOT_FOUND" in bodies[-3], bodies
    # the operator learns where: the log of the answers, and readiness's
    logged = caplog.text
    assert f"maps directory {maps_dir}; publish one with `vloc build FOLDER" in logged, logged
    assert str(maps_dir / "city" / "v1" / "manifest.json") in logged, logged
    assert f"(maps directory {maps_dir})" in logged, logged


def test_the_cli_tells_its_operator_the_paths(maps_dir, capsys):
    from index_builder.cli import main

    assert main(["publish", "city", "--maps-dir", str(maps_dir)]) == 2
    err = capsys.readouterr().err
    assert "unknown map 'city'; no map is published yet" in err
    assert f"maps directory {maps_dir}; publish one with `vloc build FOLDER --name NAME --maps-dir {maps_dir}`" in err


def test_a_failed_jobs_error_on_rest_names_no_path_and_vloc_jobs_has_it(queue, redis_url, maps_dir, monkeypatch):  # noqa: F811
    import index_builder.build_job as build_job
    from services.common.jobs import build_worker

    removed = maps_dir.parent / "datasets" / "photos"  # a dataset removed before its job ran
    job_id = queue.enqueue(BuildJob(source=str(removed), name="m", options=BuildOptions()).to_spec())
    monkeypatch.setattr(build_job, "WORKER_MAPS_DIR", maps_dir)
    build_worker(queue).work(burst=True)
    operator = queue.get(job_id)
    assert operator["status"] == "failed" and str(removed) in operator["error_detail"], operator
    with TestClient(build_embedded_app(Settings(maps_dir=maps_dir, redis_url=redis_url))) as client:
        r = client.get(f"/jobs/{job_id}")
    assert r.status_code == 200 and r.json()["status"] == "failed", r.text
    assert "photos" in r.json()["error"] and "error_detail" not in r.json(), r.text
    assert_no_path(r.text, maps_dir)
    assert_no_path(json.dumps(r.json()), maps_dir)


def test_a_server_fault_message_loses_this_machines_paths_and_keeps_routes(tmp_path):
    """A 5xx message written from an OSError names files by their last component; a route
    ("POST /localize/sequence"), a URL, a ratio or a date is not a path of this machine and
    stays as written (they had been cut to 'POST sequence')."""
    from services.common.errors import without_paths

    maps = tmp_path / "srv-maps" / "city" / "v1"
    assert without_paths(f"cannot read {maps / 'index.faiss'}: truncated") == "cannot read index.faiss: truncated"
    assert without_paths(f"unix://{tmp_path / 'redis.sock'} is down") == "unix://redis.sock is down"
    for text in ("POST /localize/sequence", "GET /jobs/abc", "/v1/localize", "redis://h:6379/0", "3/5 on 2024/01/02"):
        assert without_paths(text) == text
