"""Int8 MCLoc features: NNCF post-training quantisation of the OpenVINO feature graphs.

A schedule stage with ``feature_precision="int8"`` runs EfficientNet-Lite0 quantised to 8 bits (weights
per channel, activations per tensor): on the 2-core AVX-512 VM of docs/pose.md a step's batch
takes about half the time of f32 (24 renders at 96x72: 56 -> 31 ms).

NNCF picks each activation's range from sample inputs. Every graph is calibrated on the same
fixed views: street-level renders of a procedural town whose seed no benchmark, test or demo
uses (:data:`CALIBRATION_TOWN_SEED`), so a graph quantises the same in every process and for
every map (not after whichever map or query came first), and the town protocol that measures
int8's accuracy runs on scenes it was not calibrated on. EfficientNet-Lite's ReLU6 bounds its
activations, which keeps the ranges from depending much on the images: real photos (landmarks)
agree with f32 as closely as renders of another town do (docs/pose.md "Int8 features").
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import time

import numpy as np

from services.common.errors import InvalidOption

log = logging.getLogger("vloc.pose")

PRECISIONS = ("f32", "int8", "bf16")  # a stage's feature precision (bf16: services/pose/openvino_runtime.py)
CALIBRATION_TOWN_SEED = 101
CALIBRATION_SPACING_M = 24.0  # views every 24 m along the streets, six headings: 120 views


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise InvalidOption(f"unknown feature precision {precision!r}; choose one of {list(PRECISIONS)}")
    return precision


@functools.lru_cache(maxsize=1)
def calibration_views() -> np.ndarray:
    """The calibration renders, (N, 240, 320, 3) uint8 (seconds, once per process)."""
    from services.pose.town import generate_town, render_street_database

    return render_street_database(generate_town(seed=CALIBRATION_TOWN_SEED), spacing=CALIBRATION_SPACING_M).images


def quantize(graph, inputs: list[np.ndarray]):
    """``graph`` (an ``openvino.Model``) quantised on ``inputs``, each a network input (1, 3, H, W)."""
    import nncf  # seconds to import (scikit-learn, scipy): only where an int8 graph is made

    # NNCF reports each pass with INFO lines and a progress bar on stdout (no switch turns the
    # bar off): noise in a server's log, where vloc logs to stderr; this module logs instead
    logging.getLogger("nncf").setLevel(logging.WARNING)
    started = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        quantized = nncf.quantize(graph, nncf.Dataset(inputs), subset_size=len(inputs), fast_bias_correction=True)
    log.info(
        "quantised a feature graph to int8 on %d calibration views in %.1f s",
        len(inputs),
        time.perf_counter() - started,
    )
    return quantized
