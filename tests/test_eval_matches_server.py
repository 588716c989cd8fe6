"""`vloc eval` measures what the server answers: on a Divide&Classify map of the real corridor,
every query's answer in eval.json (candidates in order, the stage that produced the location, the
answer's status) is the one `vloc serve` gives when the same query is POSTed with the same
options. The oracle is the real server over HTTP, in its own process; this test reads its JSON
and nothing of evaluate's code.

All 111 queries are compared, each through eval and through the server."""

from __future__ import annotations

import json

import httpx
import pytest

from index_builder.build import BuildOptions, build_map
from index_builder.evaluate import evaluate
from services.common.datasets import read_vpr_folder
from services.common.geo import haversine_m
from services.common.mapstore import MapArtifact
from services.index.dnc import DnCConfig
from tests.servers import free_port, running

# what eval asks the cascade for (until retrieve without --rerank, top_k = the largest N it
# scores), written out here so the server gets the very same request
OPTIONS = {"map": "corridor", "until": "retrieve", "top_k": 20, "budget_ms": 600_000}


@pytest.fixture(scope="module")
def corridor_dnc(shared_data, tmp_path_factory):
    """The corridor with D&C cells, as docs/dnc.md builds it ("Real fixtures"): the map
    restricts retrieval to the classified cells."""
    maps = tmp_path_factory.mktemp("eval-vs-serve") / "maps"
    built = build_map(
        shared_data / "corridor" / "database",
        maps,
        "corridor",
        BuildOptions(progress=False, dnc=DnCConfig(min_images=2, heldout_fraction=0.5)),
    )
    assert built.manifest.dnc.restrict_retrieval is True
    return maps


@pytest.fixture(scope="module")
def eval_report(corridor_dnc, shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval-out")
    report = evaluate(
        MapArtifact.open(corridor_dnc, "corridor"), shared_data / "corridor" / "queries", out_dir=out, progress=False
    )
    return report, json.loads((out / "eval.json").read_text())


@pytest.fixture(scope="module")
def served(corridor_dnc, shared_data, tmp_path_factory):
    """Every query POSTed to `vloc serve` on the same map: {query path: response JSON}."""
    port = free_port()
    log = tmp_path_factory.mktemp("logs") / "serve.log"
    root = shared_data / "corridor" / "queries"
    answers = {}
    with running(
        ["serve", "--port", str(port), "--maps-dir", str(corridor_dnc)],
        ready_url=f"http://127.0.0.1:{port}/readyz",
        log_path=log,
    ):
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) as client:
            for record in read_vpr_folder(root).records:
                response = client.post(
                    "/localize",
                    files={"image": ("q.jpg", (root / record.path).read_bytes())},
                    data={"options": json.dumps(OPTIONS)},
                )
                assert response.status_code == 200, response.text
                answers[record.path] = response.json()
    return answers


def test_eval_asked_what_the_test_posts(eval_report):
    report, saved = eval_report
    assert {k: report["answer"]["options"][k] for k in OPTIONS} == OPTIONS
    assert saved["per_query"] == report["per_query"] and len(saved["per_query"]) == 111


def test_every_answer_is_the_servers(eval_report, served):
    _, saved = eval_report
    assert len(served) == 111
    for answer in saved["per_query"]:
        body = served[answer["query"]]
        where = answer["query"]
        assert answer["image_ids"] == [c["image_id"] for c in body["candidates"]], where
        assert answer["paths"] == [c["path"] for c in body["candidates"]], where
        assert answer["scores"] == pytest.approx([c["score"] for c in body["candidates"]], abs=1e-6), where
        assert answer["status"] == body["status"], where
        assert answer["stage"] == body["location"]["stage"], where
        assert (answer["location"]["lat"], answer["location"]["lon"]) == (
            body["location"]["lat"],
            body["location"]["lon"],
        ), where
        assert answer["stages"] == {s["stage"]: s["status"] for s in body["stages"]}, where
        retrieve = next(s for s in body["stages"] if s["stage"] == "retrieve")
        assert answer["retrieve_scope"] == retrieve["detail"]["scope"], where


def test_recall_is_the_servers_answers_scored(eval_report, served, shared_data):
    """R@N recomputed from the server's candidates (their lat/lon against the query's, 25 m)."""
    report, _ = eval_report
    truth = {r.path: (r.lat, r.lon) for r in read_vpr_folder(shared_data / "corridor" / "queries").records}
    for n in (1, 5, 10, 20):
        hits = [
            any(haversine_m(*truth[path], c["lat"], c["lon"]) <= 25.0 for c in body["candidates"][:n])
            for path, body in served.items()
        ]
        assert report["retrieval"][f"R@{n}"] == pytest.approx(100.0 * sum(hits) / len(hits)), n
    # the D&C map restricted the server's search to the classified cells, and eval's with it
    scopes = [
        next(s for s in body["stages"] if s["stage"] == "retrieve")["detail"]["scope"] for body in served.values()
    ]
    assert report["answer"]["retrieve_scope"] == {scope: scopes.count(scope) for scope in set(scopes)}
    assert "cells" in scopes
    # docs/speed.md (bench_preprocess, frames enlarged at most 4x): exhaustive R@1 95 and R@5 109 of 111;
    # docs/dnc.md: restricted to the classified cells the search loses at most 2 of 111 at R@1, none by R@10
    exhaustive = report["diagnostics"]["exhaustive retrieval"]
    assert exhaustive["R@1"] == pytest.approx(100 * 95 / 111) and exhaustive["R@5"] == pytest.approx(100 * 109 / 111)
    assert report["retrieval"]["R@1"] >= exhaustive["R@1"] - 100 * 2 / 111 - 1e-9 and report["retrieval"]["R@10"] == 100
    assert set(report["diagnostics"]) == {"exhaustive retrieval", "D&C LR", "restricted top-10 cells"}
