"""Turning a stage's raw evidence (similarity margin, inlier count, expert agreement) into a
probability that its answer is right, fit at build time on held-out data and stored in the
manifest as a plain dict.

A one-feature-or-more logistic regression, fit by Newton's method with a small L2 penalty
(so a perfectly separable held-out set still gives finite weights). With one feature and a
non-negative weight it is monotone, which :func:`fit_logistic` enforces for the features it is
told are "more is better".
"""

from __future__ import annotations

import numpy as np


def fit_logistic(features: np.ndarray, correct: np.ndarray, names: list[str], l2: float = 1e-2,
                 monotone: bool = True, iterations: int = 50) -> dict:
    """``features`` is ``(N, F)`` with ``F == len(names)``; ``correct`` is ``(N,)`` booleans."""
    x = np.asarray(features, dtype=np.float64).reshape(len(correct), len(names))
    y = np.asarray(correct, dtype=np.float64)
    if len(y) == 0:
        raise ValueError("calibration needs at least one held-out example")
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-9
    z = np.hstack([(x - mean) / std, np.ones((len(x), 1))])
    w = np.zeros(z.shape[1])
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-z @ w))
        grad = z.T @ (p - y) + l2 * np.r_[w[:-1], 0]
        hess = (z * (p * (1 - p))[:, None]).T @ z + l2 * np.eye(len(w))
        w -= np.linalg.solve(hess, grad)
        if monotone:
            w[:-1] = np.maximum(w[:-1], 0.0)
    return {
        "kind": "logistic", "features": list(names), "mean": mean.tolist(), "std": std.tolist(),
        "weights": w[:-1].tolist(), "bias": float(w[-1]),
        "n": int(len(y)), "positives": int(y.sum()),
    }


def apply_calibration(calibration: dict, features) -> float:
    """Probability in [0, 1] for one example (``features`` in the order of ``calibration["features"]``)."""
    x = (np.asarray(features, dtype=np.float64) - calibration["mean"]) / np.asarray(calibration["std"])
    return float(1 / (1 + np.exp(-(x @ np.asarray(calibration["weights"]) + calibration["bias"]))))


def retrieval_margin(table, ids: np.ndarray, similarities: np.ndarray, radius_m: float = 25.0) -> float:
    """The retrieval stage's evidence: similarity of the top candidate minus that of the best
    candidate more than ``radius_m`` from it (a rival place), or minus the last one when every
    candidate is near the top. The builder fits the calibration on it and the cascade applies
    it, so both must compute it here."""
    from services.common.geo import distances_m

    top = ids[0]
    d = distances_m(table.lat[top], table.lon[top], table.east[top], table.north[top], table.zone[top],
                    table.lat[ids], table.lon[ids], table.east[ids], table.north[ids], table.zone[ids])
    far = similarities[d > radius_m]
    return float(similarities[0] - far[0]) if len(far) else float(similarities[0] - similarities[-1])
