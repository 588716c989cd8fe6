"""The re-rank stage's calibration: confidence from the verified inlier count, a
:class:`services.common.calibration.Calibration` on ``log1p(inliers)`` fit on (inlier count, was
the candidate right?) pairs, which the map builder gathers by re-ranking held-out database
images. The log compresses the long tail: a pair with 800 inliers is not much surer than one
with 200."""

from __future__ import annotations

import numpy as np

from services.common.calibration import Calibration
from services.common.errors import InvalidInput

INLIER_TRANSFORMS = {"inliers": "log1p"}


def fit_inlier_calibration(inliers, correct) -> Calibration:
    """Needs both outcomes in the data: a curve fit on one class says nothing about the other."""
    y = np.asarray(correct, dtype=bool).reshape(-1)
    if len(y) != len(np.reshape(inliers, -1)):
        raise InvalidInput(f"{len(np.reshape(inliers, -1))} inlier counts but {len(y)} labels")
    if len(y) < 2 or y.min() == y.max():
        raise InvalidInput("calibrating confidence needs both correct and wrong candidates")
    return Calibration.fit({"inliers": np.asarray(inliers, dtype=np.float64)}, y, INLIER_TRANSFORMS)
