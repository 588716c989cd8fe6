"""Confidence from verified inliers: a logistic curve fit on (inlier count, was the candidate
right?) pairs, which the map builder gathers by re-ranking held-out database images.

``confidence(n) = sigmoid(intercept + slope * log(1 + n))``. The log compresses the long tail
(a pair with 800 inliers is not much surer than one with 200) and the slope is kept >= 0, so the
confidence never drops as inliers grow. A small L2 penalty on the slope keeps the fit finite when
the calibration set is perfectly separable, which small held-out sets often are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.errors import InvalidInput

KIND = "logistic-log1p-inliers"


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


@dataclass(frozen=True)
class InlierCalibration:
    intercept: float
    slope: float
    num_samples: int = 0

    def confidence(self, inliers):
        """Confidence in [0, 1] for an inlier count (or an array of counts)."""
        x = np.log1p(np.maximum(np.asarray(inliers, dtype=np.float64), 0.0))
        value = _sigmoid(self.intercept + self.slope * x)
        return float(value) if np.ndim(value) == 0 else value

    def to_dict(self) -> dict:
        return {"kind": KIND, "intercept": self.intercept, "slope": self.slope, "num_samples": self.num_samples}

    @classmethod
    def from_dict(cls, data: dict) -> "InlierCalibration":
        if data.get("kind") != KIND:
            raise InvalidInput(f"unknown inlier calibration kind {data.get('kind')!r}; expected {KIND}")
        return cls(intercept=float(data["intercept"]), slope=float(data["slope"]), num_samples=int(data.get("num_samples", 0)))

    @classmethod
    def fit(cls, inliers, correct, l2: float = 1e-2, iterations: int = 100) -> "InlierCalibration":
        """Fit by Newton's method (IRLS) on the penalised log-likelihood.

        inliers: verified inlier counts; correct: whether each candidate was the right place.
        Needs both outcomes in the data: a curve fit on one class says nothing about the other.
        """
        x = np.log1p(np.maximum(np.asarray(inliers, dtype=np.float64).reshape(-1), 0.0))
        y = np.asarray(correct, dtype=np.float64).reshape(-1)
        if len(x) != len(y):
            raise InvalidInput(f"{len(x)} inlier counts but {len(y)} labels")
        if len(y) < 2 or y.min() == y.max():
            raise InvalidInput("calibrating confidence needs both correct and wrong candidates")
        design = np.stack([np.ones_like(x), x], axis=1)
        penalty = np.diag([0.0, l2 * len(y)])  # scale with n so the penalty's weight does not fade
        weights = np.zeros(2)
        for _ in range(iterations):
            probability = _sigmoid(design @ weights)
            gradient = design.T @ (probability - y) + penalty @ weights
            hessian = design.T @ (design * (probability * (1 - probability))[:, None]) + penalty
            step = np.linalg.solve(hessian + 1e-9 * np.eye(2), gradient)
            weights -= step
            if np.abs(step).max() < 1e-8:
                break
        intercept, slope = weights
        if slope < 0:  # more inliers never means less confidence: fall back to the base rate
            slope = 0.0
            base_rate = np.clip(y.mean(), 1e-6, 1 - 1e-6)
            intercept = float(np.log(base_rate / (1 - base_rate)))
        return cls(intercept=float(intercept), slope=float(slope), num_samples=len(y))
