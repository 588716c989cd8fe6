"""No NaN or infinity reaches a JSON response: the response builder (``to_response`` +
``validated``) sends a non-finite number in a free-form part (a stage's ``detail``, the pose's
blocks) as null, with a logged error, and refuses one in a typed field, loudly; what it returns is
strict JSON (``allow_nan=False``)."""

from __future__ import annotations

import json
import logging
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from services.contracts.results import Candidate, LocalizeResult, Location, StageReport
from services.contracts.stages import AnswerStatus, MapRef, Stage, StageStatus
from services.gateway.app import to_response, validated

NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)
SCALARS = st.one_of(FINITE, NON_FINITE, st.integers(-(2**53), 2**53), st.text(max_size=8), st.booleans(), st.none())
DETAILS = st.recursive(
    SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=20,
)


def result(details: list[dict], confidence: float = 0.5, pose: dict | None = None) -> LocalizeResult:
    return LocalizeResult(
        request_id="r1",
        status=AnswerStatus.OK,
        map=MapRef("town", "v1"),
        location=Location(48.8, 2.3, {"east": 1.0, "north": 2.0, "zone": 31, "letter": "U"}, 5.0, 0.7, Stage.RETRIEVE),
        candidates=[Candidate(3, "a.jpg", 48.8, 2.3, 0.9)],
        stages=[
            StageReport(stage, StageStatus.OK, confidence, 1.5, detail=detail) for stage, detail in zip(Stage, details)
        ],
        timings_ms={"decode": 1.0},
        pose=pose,
    )


def has_non_finite(value) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, dict):
        return any(has_non_finite(v) for v in value.values())
    if isinstance(value, list | tuple):
        return any(has_non_finite(v) for v in value)
    return False


@settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(details=st.lists(st.dictionaries(st.text(max_size=8), DETAILS, max_size=5), min_size=1, max_size=4))
def test_non_finite_stage_details_become_null_and_the_body_is_strict_json(details, caplog):
    caplog.clear()  # once per example: the fixture is the test's, the records each example's
    with caplog.at_level(logging.ERROR, logger="vloc.gateway"):
        body = validated(to_response(result(details)))
    text = json.dumps(body, allow_nan=False)  # raises on NaN/inf
    assert json.loads(text) == body
    assert any("non-finite" in r.getMessage() for r in caplog.records) == has_non_finite(details)


@settings(max_examples=30, deadline=2000)
@given(bad=NON_FINITE)
def test_a_non_finite_number_in_a_typed_field_fails_loudly(bad):
    with pytest.raises(ValidationError):
        validated(to_response(result([{}], confidence=bad)))


def test_a_non_finite_pose_block_is_null_and_a_non_finite_pose_score_refused():
    pose = {
        "frame": "scene",
        "position": [0.0, 1.0, 2.0],
        "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0],
        "world_to_camera": {"qvec": [1.0, 0.0, 0.0, 0.0], "tvec": [math.inf, 0.0, 0.0]},
        "lat": 48.8,
        "lon": 2.3,
        "height": math.nan,  # optional: null
        "score": 0.1,
        "steps": 3,
        "status": "ok",
        "orientation_accuracy_deg": 2.0,
        "method": "mcloc",
    }
    body = validated(to_response(result([{}], pose=pose)))
    assert body["pose"]["world_to_camera"]["tvec"][0] is None and body["pose"].get("height") is None
    json.dumps(body, allow_nan=False)
    with pytest.raises(ValidationError):
        validated(to_response(result([{}], pose={**pose, "score": math.nan})))


def test_options_part_wins_over_the_same_query_parameter_and_both_are_validated():
    """README: options may come as query parameters and as the JSON part; a field the part sets
    wins, the rest keep the query's; a bad query parameter is refused even beside a good part."""
    from services.common.errors import InvalidOption
    from services.gateway.app import parse_options

    query = {"map": "a", "until": "retrieve", "top_k": 3}
    opts = parse_options('{"map": "b", "top_k": 7}', query, (None, None, None), 10_000)
    assert (opts.map, opts.until.value, opts.top_k, opts.budget_ms) == ("b", "retrieve", 7, 10_000)
    with pytest.raises(InvalidOption, match="top_k"):
        parse_options('{"top_k": 5}', {**query, "top_k": 0}, (None, None, None), 10_000)
