"""Turning a stage's raw evidence (similarity margin, inlier count, expert agreement) into the
probability that its answer is right: one :class:`Calibration` type for every stage, fit at build
time (or by ``vloc calibrate``) on held-out data and stored in the manifest as a plain dict.

A logistic regression on named features, each optionally transformed (``log1p`` compresses a
long tail: 800 inliers are not much surer than 200) and standardised, fit by Newton's method
with a small L2 penalty on the weights (so a perfectly separable held-out set still gives
finite weights). Every weight is kept non-negative: more evidence never lowers the confidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.errors import InvalidInput

KIND = "logistic"
TRANSFORMS = {"identity": lambda x: x, "log1p": lambda x: np.log1p(np.maximum(x, 0.0))}


@dataclass(frozen=True)
class Calibration:
    """``P(right) = sigmoid(bias + sum_i weights_i * (t_i(x_i) - mean_i) / std_i)``, every
    weight >= 0. ``n`` and ``positives`` say what it was fit on."""

    features: tuple[str, ...]
    weights: tuple[float, ...]
    bias: float
    mean: tuple[float, ...]
    std: tuple[float, ...]
    transforms: tuple[str, ...]
    n: int = 0
    positives: int = 0

    def probability(self, **features):
        """The probability for the named features (scalars or equal-length arrays); a float for
        scalars, an array otherwise."""
        missing = set(self.features) - set(features)
        if missing:
            raise InvalidInput(f"this calibration needs the features {', '.join(sorted(missing))}")
        z = np.asarray(self.bias, dtype=np.float64)
        for name, weight, mean, std, transform in zip(
            self.features, self.weights, self.mean, self.std, self.transforms
        ):
            x = TRANSFORMS[transform](np.asarray(features[name], dtype=np.float64))
            z = z + weight * (x - mean) / std
        p = 1.0 / (1.0 + np.exp(-z))
        return float(p) if np.ndim(p) == 0 else p

    @classmethod
    def fit(
        cls,
        features: dict[str, np.ndarray],
        correct,
        transforms: dict[str, str] | None = None,
        l2: float = 1e-2,
        iterations: int = 50,
    ) -> Calibration:
        """Maximum likelihood with an L2 penalty on the (standardised) weights, the bias free.
        A feature whose unconstrained weight would be negative (it predicts failure) is held at
        0 and the rest refit, so the fit is the monotone optimum, not a clipped one."""
        names = tuple(features)
        transforms = transforms or {}
        chosen = tuple(transforms.get(name, "identity") for name in names)
        y = np.asarray(correct, dtype=np.float64).reshape(-1)
        if len(y) == 0:
            raise InvalidInput("calibration needs at least one held-out example")
        x = np.stack(
            [TRANSFORMS[t](np.asarray(features[n], dtype=np.float64).reshape(-1)) for n, t in zip(names, chosen)], 1
        )
        if len(x) != len(y):
            raise InvalidInput(f"{len(x)} feature rows but {len(y)} outcomes")
        mean, std = x.mean(axis=0), x.std(axis=0) + 1e-9
        z = (x - mean) / std
        free = np.ones(len(names), dtype=bool)
        while True:
            weights, bias = _newton(z[:, free], y, l2, iterations)
            if (weights >= 0).all():
                break
            free[np.flatnonzero(free)[np.argmin(weights)]] = False
        full = np.zeros(len(names))
        full[free] = weights
        return cls(
            names,
            tuple(float(w) for w in full),
            float(bias),
            tuple(float(m) for m in mean),
            tuple(float(s) for s in std),
            chosen,
            n=int(len(y)),
            positives=int(y.sum()),
        )

    def to_dict(self) -> dict:
        return {
            "kind": KIND,
            "features": list(self.features),
            "transforms": list(self.transforms),
            "mean": list(self.mean),
            "std": list(self.std),
            "weights": list(self.weights),
            "bias": self.bias,
            "n": self.n,
            "positives": self.positives,
        }

    @classmethod
    def from_dict(cls, data: dict) -> Calibration:
        """Reads what every vloc map has stored, including the per-stage forms of format 1
        before the stages shared this type (re-ranking's log-inlier curve, D&C's agreement and
        margin weights); fields beside the calibration (method, radius_m, ...) are ignored."""
        kind = data.get("kind")
        if kind == KIND:
            names = tuple(data["features"])
            return cls(
                names,
                tuple(data["weights"]),
                float(data["bias"]),
                tuple(data["mean"]),
                tuple(data["std"]),
                tuple(data.get("transforms") or ("identity",) * len(names)),
                int(data.get("n", 0)),
                int(data.get("positives", 0)),
            )
        if kind == "logistic-log1p-inliers":
            return cls(
                ("inliers",),
                (float(data["slope"]),),
                float(data["intercept"]),
                (0.0,),
                (1.0,),
                ("log1p",),
                int(data.get("num_samples", 0)),
            )
        if kind == "logistic(agreement_fraction, margin)":
            n = int(data.get("fitted_on", 0))
            rate = data.get("positive_rate")
            return cls(
                ("agreement_fraction", "margin"),
                (float(data["agreement_weight"]), float(data["margin_weight"])),
                float(data["intercept"]),
                (0.0, 0.0),
                (1.0, 1.0),
                ("identity", "identity"),
                n,
                int(round(rate * n)) if rate is not None and np.isfinite(rate) else 0,
            )
        raise InvalidInput(
            f"unknown calibration kind {kind!r}; this vloc reads {KIND!r}: rebuild or recalibrate the map"
        )


def is_calibration(data: dict | None) -> bool:
    """Whether a manifest's calibration entry holds a fitted curve (rather than ``kind: none``
    and the reason nothing could be fit)."""
    return bool(data) and data.get("kind") not in (None, "none")


def _newton(z: np.ndarray, y: np.ndarray, l2: float, iterations: int) -> tuple[np.ndarray, float]:
    design = np.hstack([z, np.ones((len(z), 1))])
    w = np.zeros(design.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-design @ w))
        # the bias is not penalised (the fit's mean probability matches the base rate); the
        # Hessian's ridge on it only damps the steps, so a split of one outcome stops at a large
        # finite bias after ``iterations`` instead of diverging
        gradient = design.T @ (p - y) + l2 * np.r_[w[:-1], 0.0]
        hessian = (design * (p * (1 - p))[:, None]).T @ design + l2 * np.eye(len(w))
        w -= np.linalg.solve(hessian, gradient)
    return w[:-1], float(w[-1])


def retrieval_margin(table, ids: np.ndarray, similarities: np.ndarray, radius_m: float) -> float:
    """The retrieval stage's evidence: similarity of the top candidate minus that of the best
    candidate more than ``radius_m`` from it (a rival place), or minus the last one when every
    candidate is near the top. The builder fits the calibration on it and the cascade applies
    it, so both must compute it here."""
    from services.common.geo import distances_m

    top = ids[0]
    d = distances_m(
        table.lat[top],
        table.lon[top],
        table.east[top],
        table.north[top],
        table.zone[top],
        table.lat[ids],
        table.lon[ids],
        table.east[ids],
        table.north[ids],
        table.zone[ids],
    )
    far = similarities[d > radius_m]
    return float(similarities[0] - far[0]) if len(far) else float(similarities[0] - similarities[-1])
