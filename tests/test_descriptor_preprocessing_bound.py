"""The bound on enlarging small images (docs/speed.md): the default enlarges at most 4x, a
map built before the bound existed keeps its unbounded rule, bad bounds are refused."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from index_builder.cli.args import parse_resize
from services.descriptor.models import DEFAULT_MODEL, MODELS
from services.descriptor.preprocessing import Preprocess


@pytest.mark.parametrize(
    "height,width,expected",
    [
        (32, 64, (128, 256)),  # a Nordland frame: 4x, not 16x
        (120, 160, (480, 640)),  # a corridor frame: 4x, short of 512
        (570, 1011, (512, 908)),  # a photo larger than 512 is shrunk as before
        (128, 200, (512, 800)),  # exactly 4x reaches 512
    ],
)
def test_default_enlarges_at_most_four_times(height, width, expected):
    preprocess = MODELS[DEFAULT_MODEL].preprocess
    assert preprocess.output_shape(height, width) == expected
    assert tuple(preprocess(np.zeros((height, width, 3), np.uint8)).shape) == (3, *expected)


def test_a_manifest_without_the_bound_keeps_the_unbounded_rule():
    # what maps built before the bound recorded (services/common/manifest.py keeps it as is)
    old = Preprocess(**{"mode": "shorter_side", "size": 512, "width": None, "max_side": 1024})
    assert old.output_shape(32, 64) == (512, 1024)
    assert Preprocess(**MODELS[DEFAULT_MODEL].preprocess.to_dict()) == MODELS[DEFAULT_MODEL].preprocess


@given(height=st.integers(16, 5000), width=st.integers(16, 5000), bound=st.sampled_from([1.0, 2.0, 4.0]))
def test_never_enlarged_past_the_bound(height, width, bound):
    h, w = Preprocess("shorter_side", 512, max_upscale=bound).output_shape(height, width)
    assert h <= round(height * bound) and w <= round(width * bound)
    if bound == 1.0:
        assert h <= height and w <= width


def test_bad_bounds_are_refused_with_the_rule():
    with pytest.raises(ValueError, match="at least 1"):
        Preprocess("shorter_side", 512, max_upscale=0.5)
    with pytest.raises(ValueError, match="shorter_side"):
        Preprocess("hard_resize", 512, max_upscale=2.0)
    with pytest.raises(ValueError, match="at least 1"):
        parse_resize("shorter_side:512:0.5")
    assert parse_resize("shorter_side:384:2") == Preprocess("shorter_side", 384, max_upscale=2.0)
    assert parse_resize("shorter_side:512").max_upscale is None
