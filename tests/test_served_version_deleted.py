"""The published version's folder deleted while a gateway serves it, on the real corridor map:
the gateway answers from the version before it and /readyz says ready with the deleted one
under ``refused``; with no version left on disk, /readyz is a 503 and a request a 404, never a
500 (readiness and serving agree on which version answers)."""

from __future__ import annotations

import json
import shutil
import time

import pytest
from fastapi.testclient import TestClient

from services.common.config import Settings
from services.embedded import build_embedded_app
from services.gateway.warmup import start_gateway_readiness
from tests.test_distributed_topology import queries

pytestmark = pytest.mark.slow

EARLIER = "v0-earlier"  # sorts before any version a build names (vYYYYMMDD-...)


@pytest.fixture
def two_versions(corridor_map, maps_dir, tmp_path):
    """A private maps directory holding the built corridor map twice: its own version and the
    same files as an earlier version (its manifest naming that version)."""
    private = tmp_path / "maps"
    shutil.copytree(maps_dir / "corridor", private / "corridor")
    built = (private / "corridor" / "CURRENT").read_text().strip()
    shutil.copytree(private / "corridor" / built, private / "corridor" / EARLIER)
    manifest = private / "corridor" / EARLIER / "manifest.json"
    manifest.write_text(json.dumps({**json.loads(manifest.read_text()), "version": EARLIER}))
    return private, built


def ready_body(client, readiness):
    readiness.check()
    r = client.get("/readyz")
    return r.status_code, r.json()


def test_a_deleted_published_version_is_served_from_the_one_before_and_readyz_says_so(two_versions, shared_data):
    private, built = two_versions
    settings = Settings(maps_dir=private, cache_ttl_s=0, map_check_s=3600)
    app = build_embedded_app(settings)
    image = queries(shared_data, "corridor")[7].read_bytes()

    def localize():
        return client.post("/localize?map=corridor&top_k=3", files={"image": ("q.jpg", image)})

    with TestClient(app) as client:
        readiness = start_gateway_readiness(app, settings)
        deadline = time.monotonic() + 300
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, client.get("/readyz").text
            time.sleep(0.2)
        readiness.stop()
        first = localize()
        assert first.status_code == 200 and first.json()["map"]["version"] == built, first.text

        shutil.rmtree(private / "corridor" / built)  # deleted while loaded and served
        answer = localize()
        assert answer.status_code == 200 and answer.json()["map"]["version"] == EARLIER, answer.text
        assert answer.json()["status"] == first.json()["status"]
        status, body = ready_body(client, readiness)
        assert status == 200 and body["maps"] == ["corridor"] and "unavailable" not in body, body
        assert body["refused"]["corridor"]["version"] == built, body
        assert body["refused"]["corridor"]["serving"] == EARLIER, body
        thumbnail = client.get(answer.json()["candidates"][0]["thumbnail"])
        assert thumbnail.status_code == 200 and thumbnail.headers["content-type"] == "image/jpeg"

        shutil.rmtree(private / "corridor" / EARLIER)  # nothing left to serve
        status, body = ready_body(client, readiness)
        assert status == 503 and "is missing" in body["unavailable"]["corridor"], body
        refused = localize()
        assert refused.status_code == 404 and refused.json()["error"]["code"] == "map_not_found", refused.text
        assert str(private) not in refused.text and str(private) not in json.dumps(body)
