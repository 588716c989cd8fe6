"""Schemathesis against the real REST app (in-process, over ASGI, on real maps): every request
the OpenAPI document allows, and many it does not, get an answer the document declares.

All of schemathesis' checks run (no 5xx, status codes, content types and bodies as declared,
schema-valid inputs accepted, schema-invalid ones refused). Bounded: a fixed number of examples
per mode and a deadline (``--hypothesis-profile=ci`` derandomises the draw).
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    positive_data_acceptance,
    response_schema_conformance,
    status_code_conformance,
)

from services.common.config import Settings

FORMATS = {"image/png": "PNG", "image/jpeg": "JPEG", "image/webp": "WEBP"}


def photos(fmt: str) -> st.SearchStrategy[bytes]:
    """Real images of the accepted kinds: 16..96 px a side (aspect ratio within the server's
    20:1), random pixels, modes the decoder takes."""

    @st.composite
    def draw(draw) -> bytes:
        width, height = draw(st.integers(16, 96)), draw(st.integers(16, 96))
        mode = draw(st.sampled_from(["RGB", "L"] if fmt == "JPEG" else ["RGB", "L", "RGBA"]))
        seed = draw(st.integers(0, 2**16))
        channels = {"RGB": 3, "L": 1, "RGBA": 4}[mode]
        pixels = np.random.default_rng(seed).integers(0, 255, (height, width, channels), dtype=np.uint8)
        buffer = io.BytesIO()
        Image.fromarray(pixels.squeeze(-1) if channels == 1 else pixels, mode).save(buffer, format=fmt)
        return buffer.getvalue()

    return draw()


for _media_type, _fmt in FORMATS.items():
    schemathesis.openapi.media_type(_media_type, photos(_fmt))


@pytest.fixture(scope="module")
def api_schema(corridor_map, landmarks_map, maps_dir):
    from services.embedded import build_embedded_app

    app = build_embedded_app(Settings(maps_dir=maps_dir, default_map="landmarks", cache_ttl_s=0))
    return schemathesis.openapi.from_asgi("/openapi.json", app)


def partial_prior(case) -> bool:
    """A prior in query parameters needs all three of them: a rule between parameters that
    OpenAPI cannot state (their descriptions do); such a request is answered 422."""
    given_ = [name in (case.query or {}) for name in ("prior_lat", "prior_lon", "prior_radius_m")]
    return any(given_) and not all(given_)


ALL_CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    positive_data_acceptance,
    negative_data_rejection,
]


# (operation, mode, examples): a localization is the costly one (a few hundred ms each)
RUNS = [
    ("POST /localize", GenerationMode.POSITIVE, 25),
    ("POST /localize", GenerationMode.NEGATIVE, 25),
    # negative only: its form fields timestamps_s / odometry_m are JSON arrays with one number per
    # image, a rule between fields that OpenAPI cannot state, so a "schema-valid" draw is mostly a
    # 422 by design (tests/test_sequence_api.py sends the valid ones)
    ("POST /localize/sequence", GenerationMode.NEGATIVE, 10),
    ("GET /maps/{name}/images/{image_id}/thumbnail", GenerationMode.POSITIVE, 10),
    ("GET /maps/{name}/images/{image_id}/thumbnail", GenerationMode.NEGATIVE, 10),
    ("GET /jobs/{job_id}", GenerationMode.POSITIVE, 5),
    ("GET /maps", GenerationMode.POSITIVE, 3),
    ("GET /healthz", GenerationMode.POSITIVE, 2),
    ("GET /readyz", GenerationMode.POSITIVE, 2),
]


def test_every_operation_is_fuzzed(api_schema):
    fuzzed = {label for label, _, _ in RUNS}  # in one mode at least
    assert {result.ok().label for result in api_schema.get_all_operations()} == fuzzed


@pytest.mark.parametrize("label,mode,examples", RUNS, ids=[f"{label}-{mode.value}" for label, mode, _ in RUNS])
def test_schemathesis_finds_nothing(api_schema, label, mode, examples):
    method, path = label.split(" ", 1)
    operation = api_schema[path][method]

    @given(case=operation.as_strategy(generation_mode=mode).filter(lambda c: not partial_prior(c)))
    @settings(
        max_examples=examples,
        deadline=None,  # the examples are few and fixed; each is bounded by the request's own budget
        suppress_health_check=list(HealthCheck),
        database=None,
    )
    def run(case):
        statuses.append(case.call_and_validate(checks=ALL_CHECKS).status_code)

    statuses: list[int] = []
    run()
    print(label, mode.value, sorted(statuses))
    if label == "POST /localize" and mode == GenerationMode.POSITIVE:
        assert 200 in statuses  # schema-valid requests reached the cascade and were answered
