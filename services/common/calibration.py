"""Turning a stage's raw evidence (similarity margin, inlier count, expert agreement) into the
probability that its answer is right: one :class:`Calibration` type for every stage, fit at build
time (or by ``vloc calibrate``) on held-out data and stored in the manifest as a plain dict.

A logistic regression on named features, each optionally transformed (``log1p`` compresses a
long tail: 800 inliers are not much surer than 200) and standardised, fit by Newton's method
with a small L2 penalty on the weights (so a perfectly separable held-out set still gives
finite weights). Every weight is kept non-negative: more evidence never lowers the confidence.
The fit is shrunk toward a prior rate by a few pseudo-observations at the features' mean, so a
held-out split of one outcome (every answer right, or every one wrong) gives a confidence near,
not at, 1 or 0: (n·rate + strength·prior) / (n + strength) at the mean evidence.

Beside the probability, the accuracy radius: :class:`AccuracyRadius` is a split-conformal
radius, the distance that held-out errors stay within for a stated share of them, optionally per
bin of a score (Mondrian conformal), so a stage states a wider radius where its evidence is weak.
:func:`reliability` is the report: reliability-diagram bins, the expected calibration error and
the gap between mean confidence and the fraction right.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from services.common.errors import InvalidInput

KIND = "logistic"
RADIUS_KIND = "split-conformal"
DEFAULT_COVERAGE = 0.9  # the share of answers a stated radius must hold for
# pseudo-observations at the mean evidence pulling the fit toward ``prior`` (2: one right and one
# wrong answer at the default prior 0.5, Laplace's rule of succession)
DEFAULT_PRIOR_STRENGTH = 2.0
DEFAULT_PRIOR = 0.5
# ``Calibration.updated``: how many new examples the map's own curve may be worth (0: the new
# examples alone), never more than the new examples themselves or UPDATE_FLOOR, whichever is
# more, and the folds that choose among them
UPDATE_STRENGTHS = (0.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0)
UPDATE_FLOOR = 50.0
UPDATE_FOLDS = 10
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
    prior: float | None = None  # the rate it was shrunk toward, and by how many pseudo-observations
    prior_strength: float = 0.0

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
        p = _sigmoid(z)
        return float(p) if np.ndim(p) == 0 else p

    @classmethod
    def fit(
        cls,
        features: dict[str, np.ndarray],
        correct,
        transforms: dict[str, str] | None = None,
        l2: float = 1e-2,
        iterations: int = 50,
        prior: float = DEFAULT_PRIOR,
        prior_strength: float = DEFAULT_PRIOR_STRENGTH,
        sample_weight=None,
    ) -> Calibration:
        """Maximum likelihood with an L2 penalty on the (standardised) weights, the bias free,
        plus ``prior_strength`` pseudo-observations at the features' mean whose outcome is
        ``prior`` (0 turns the shrinkage off). A feature whose unconstrained weight would be
        negative (it predicts failure) is held at 0 and the rest refit, so the fit is the
        monotone optimum, not a clipped one. ``sample_weight`` (default 1 each) says how much
        each example counts: several pseudo-queries of one database image are one image's worth
        of evidence, not several, so the prior keeps its pull against the images, not the draws."""
        if not 0.0 < prior < 1.0 or prior_strength < 0:
            raise InvalidInput(f"the prior must be in (0, 1) and its strength >= 0, got {prior}, {prior_strength}")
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
        weight = np.ones(len(y)) if sample_weight is None else np.asarray(sample_weight, dtype=np.float64).reshape(-1)
        if len(weight) != len(y) or not (np.isfinite(weight).all() and (weight > 0).all()):
            raise InvalidInput(f"{len(weight)} sample weights for {len(y)} outcomes, or a weight that is not positive")
        mean = np.average(x, axis=0, weights=weight)
        std = np.sqrt(np.average((x - mean) ** 2, axis=0, weights=weight)) + 1e-9
        z = (x - mean) / std
        # the pseudo-observations: one row at the mean evidence (z = 0) of each outcome,
        # weighted so they count prior_strength in all and prior of it positive
        z_fit = np.vstack([z, np.zeros((2, len(names)))])
        y_fit = np.r_[y, 1.0, 0.0]
        weight_fit = np.r_[weight, prior_strength * prior, prior_strength * (1 - prior)]
        free = np.ones(len(names), dtype=bool)
        while True:
            weights, bias = _newton(z_fit[:, free], y_fit, l2, iterations, weight_fit)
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
            prior=float(prior) if prior_strength > 0 else None,
            prior_strength=float(prior_strength),
        )

    def updated(
        self, features: dict[str, np.ndarray], correct, transforms: dict[str, str] | None = None
    ) -> tuple[Calibration, float]:
        """A curve fit on new outcomes (geotagged queries) with this one as its prior, and how
        many of the new examples this curve was worth.

        The prior is data: beside each new example, a pseudo-example at the same evidence whose
        outcome is this curve's probability there, the pseudo-examples weighing ``strength`` in
        all. With ten queries the fit stays near this curve (ten outcomes refit alone gave the
        corridor's D&C 0.48 against 73 % right, where the build's curve said 0.76); with many
        that disagree, it follows them. ``strength`` is chosen from :data:`UPDATE_STRENGTHS`, up to
        the number of new examples or :data:`UPDATE_FLOOR` whichever is more, by
        :data:`UPDATE_FOLDS`-fold cross-validated log-likelihood on the new examples themselves:
        the strongest within one standard error of the best. ``features`` may name more than this
        curve reads (the evidence a newer vloc computes): the new curve reads them all."""
        y = np.asarray(correct, dtype=np.float64).reshape(-1)
        x = {name: np.asarray(values, dtype=np.float64).reshape(-1) for name, values in features.items()}
        missing = set(self.features) - set(x)
        if missing:
            raise InvalidInput(f"updating this calibration needs the features {', '.join(sorted(missing))}")
        transforms = transforms or dict(zip(self.features, self.transforms))
        # contiguous folds: queries in capture order keep their neighbours on one side, so a fold
        # is judged on another stretch of the route, not on the twins of its training frames
        folds = np.arange(len(y)) * min(UPDATE_FOLDS, len(y)) // max(len(y), 1)
        # at most as many as the queries (or the floor): at Nordland's 5 % right a 0.03
        # over-confidence costs so little likelihood that 300 queries could not reject a curve
        # weighed as 500 of them, and it kept the over-confidence (docs/calibration.md)
        strengths = [s for s in UPDATE_STRENGTHS if s <= max(len(y), UPDATE_FLOOR)]
        # each strength's held-out log-likelihood, per example
        held_out = np.zeros((len(strengths), len(y)))
        for row, strength in enumerate(strengths):
            for fold in np.unique(folds) if len(y) > 1 else ():
                train, test = folds != fold, folds == fold
                curve = self._fit_with_prior({k: v[train] for k, v in x.items()}, y[train], transforms, strength)
                p = np.clip(np.atleast_1d(curve.probability(**{k: v[test] for k, v in x.items()})), 1e-6, 1 - 1e-6)
                held_out[row, test] = y[test] * np.log(p) + (1 - y[test]) * np.log(1 - p)
        # the one-standard-error rule: the strongest prior whose held-out log-likelihood is short
        # of the best's by no more than the standard error of that difference (ten queries cannot
        # tell a curve off by 0.1 from a right one; their best score alone would follow them)
        top = int(np.argmax(held_out.sum(1)))
        shortfall = held_out[top] - held_out
        within = shortfall.sum(1) <= np.sqrt(len(y)) * shortfall.std(1)
        best = strengths[int(np.flatnonzero(within).max())]
        return self._fit_with_prior(x, y, transforms, best), best

    def _fit_with_prior(self, x: dict, y: np.ndarray, transforms: dict, strength: float) -> Calibration:
        if strength == 0:
            return Calibration.fit(x, y, transforms)
        prior_outcome = np.atleast_1d(self.probability(**{name: x[name] for name in self.features}))
        fitted = Calibration.fit(
            {name: np.r_[values, values] for name, values in x.items()},
            np.r_[y, prior_outcome],
            transforms,
            sample_weight=np.r_[np.ones(len(y)), np.full(len(y), strength / len(y))],
        )
        # what it was fit on: the new outcomes (the pseudo-examples are the prior, not data)
        return replace(fitted, n=len(y), positives=int(y.sum()))

    def report(self, correct, bins: int = 10, **features) -> dict:
        """:func:`reliability` of this calibration's probabilities for ``features`` against the
        outcomes ``correct`` (queries it was not fit on, to mean anything)."""
        return reliability(np.atleast_1d(self.probability(**features)), correct, bins)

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
            "prior": self.prior,
            "prior_strength": self.prior_strength,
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
                data.get("prior"),
                float(data.get("prior_strength", 0.0)),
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


def _sigmoid(z):
    """1 / (1 + e^-z) without overflowing e^-z (a query far below the evidence a curve was fit
    on has z of -1000: the probability is 0, and no RuntimeWarning)."""
    return np.exp(-np.logaddexp(0.0, -z))


def _newton(
    z: np.ndarray, y: np.ndarray, l2: float, iterations: int, sample_weight: np.ndarray
) -> tuple[np.ndarray, float]:
    design = np.hstack([z, np.ones((len(z), 1))])
    w = np.zeros(design.shape[1])
    for _ in range(iterations):
        p = _sigmoid(design @ w)
        # the bias is not penalised (the fit's mean probability matches the base rate); the
        # Hessian's ridge on it only damps the steps, so a split of one outcome without a prior
        # stops at a large finite bias after ``iterations`` instead of diverging
        gradient = design.T @ (sample_weight * (p - y)) + l2 * np.r_[w[:-1], 0.0]
        hessian = (design * (sample_weight * p * (1 - p))[:, None]).T @ design + l2 * np.eye(len(w))
        w -= np.linalg.solve(hessian, gradient)
    return w[:-1], float(w[-1])


def retrieval_margin(table, ids: np.ndarray, similarities: np.ndarray, radius_m: float) -> float:
    """The retrieval stage's evidence: similarity of the top candidate minus that of the best
    candidate more than ``radius_m`` from it (a rival place), or minus the last one when every
    candidate is near the top. The builder fits the calibration on it and the cascade applies
    it, so both must compute it here."""
    d = table.distances_m(ids[0], ids)
    far = similarities[d > radius_m]
    return float(similarities[0] - far[0]) if len(far) else float(similarities[0] - similarities[-1])


def conformal_quantile(errors, coverage: float) -> float:
    """The split-conformal radius of held-out ``errors``: the ceil((n + 1) * coverage)-th
    smallest, which a new error from the same distribution stays within with probability at
    least ``coverage`` (inf when n is too small for that: below coverage / (1 - coverage))."""
    e = np.sort(np.asarray(errors, dtype=np.float64).reshape(-1))
    if np.isnan(e).any():
        raise InvalidInput("accuracy errors must be numbers (inf for an answer with no location)")
    k = int(np.ceil((len(e) + 1) * coverage))
    return float(e[k - 1]) if k <= len(e) else float("inf")


def min_conformal_samples(coverage: float) -> int:
    """The fewest held-out errors whose conformal radius at ``coverage`` is finite."""
    return int(np.ceil(coverage / (1.0 - coverage) - 1e-9))


@dataclass(frozen=True)
class AccuracyRadius:
    """A split-conformal accuracy radius: ``radius(score)`` is the distance (metres) that the
    true position lies within for at least ``coverage`` of answers like the held-out ones it was
    fit on. With a score (``feature``: a similarity margin, inliers, the pose's render score),
    the held-out errors are split into bins of the score (``edges``: the inner bin edges,
    ascending) and each bin gets its own radius (Mondrian conformal: the coverage holds within
    each bin), made non-increasing toward better scores so more evidence never widens it.
    ``higher_is_better`` says which way the score points (False for a residual)."""

    coverage: float
    radii_m: tuple[float, ...]
    edges: tuple[float, ...] = ()
    counts: tuple[int, ...] = ()
    feature: str | None = None
    higher_is_better: bool = True

    @classmethod
    def fit(
        cls,
        errors_m,
        coverage: float = DEFAULT_COVERAGE,
        scores=None,
        feature: str | None = None,
        bins: int = 3,
        higher_is_better: bool = True,
    ) -> AccuracyRadius:
        """The radius from held-out ``errors_m`` (metres from each answer to its truth; inf for
        an answer that had no location), per score bin when ``scores`` are given: at most
        ``bins`` bins of equal counts, fewer when there are too few errors for a finite radius
        in each (:func:`min_conformal_samples`). Raises ``InvalidInput`` when even one bin
        cannot have a finite radius."""
        if not 0.0 < coverage < 1.0:
            raise InvalidInput(f"coverage must be in (0, 1), got {coverage}")
        errors = np.asarray(errors_m, dtype=np.float64).reshape(-1)
        need = min_conformal_samples(coverage)
        if len(errors) < need:
            raise InvalidInput(
                f"a {100 * coverage:g}% conformal radius needs at least {need} held-out errors, got {len(errors)}"
            )
        if scores is None:
            return cls(float(coverage), (conformal_quantile(errors, coverage),), (), (len(errors),), None)
        if feature is None:
            raise InvalidInput("a radius per score bin needs the score's name (feature)")
        s = np.asarray(scores, dtype=np.float64).reshape(-1)
        if len(s) != len(errors) or not np.isfinite(s).all():
            raise InvalidInput(f"{len(s)} scores for {len(errors)} errors, or a score that is not finite")
        oriented = s if higher_is_better else -s
        order = np.argsort(oriented, kind="stable")
        n_bins = int(max(1, min(bins, len(errors) // need)))
        groups = np.array_split(order, n_bins)
        # inner edges halfway between neighbouring bins' scores (in the score's own direction)
        edges = [float((oriented[a[-1]] + oriented[b[0]]) / 2) for a, b in zip(groups[:-1], groups[1:])]
        radii = np.array([conformal_quantile(errors[g], coverage) for g in groups])
        # a better-score bin never states more than a worse one: a larger radius for the worse
        # bins only raises their coverage
        radii = np.maximum.accumulate(radii[::-1])[::-1]
        if not np.isfinite(radii).all():
            raise InvalidInput("held-out answers without a location leave no finite radius at this coverage")
        return cls(
            float(coverage),
            tuple(float(r) for r in radii),
            tuple(edges),
            tuple(len(g) for g in groups),
            feature,
            higher_is_better,
        )

    def radius(self, score=None):
        """The radius (metres) for an answer with this ``score`` (a scalar or an array); the
        score is required when the radius was fit per score bin."""
        radii = np.asarray(self.radii_m)
        if self.feature is None:
            return float(radii[0]) if score is None or np.ndim(score) == 0 else np.full(np.shape(score), radii[0])
        if score is None:
            raise InvalidInput(f"this accuracy radius needs the score {self.feature!r}")
        s = np.asarray(score, dtype=np.float64)
        oriented = s if self.higher_is_better else -s
        # a score that is not a number (NaN) says nothing: the widest radius
        b = np.where(np.isnan(oriented), 0, np.searchsorted(np.asarray(self.edges), oriented, side="right"))
        r = radii[b]
        return float(r) if np.ndim(r) == 0 else r

    def to_dict(self) -> dict:
        return {
            "kind": RADIUS_KIND,
            "coverage": self.coverage,
            "radii_m": list(self.radii_m),
            "edges": list(self.edges),
            "counts": list(self.counts),
            "feature": self.feature,
            "higher_is_better": self.higher_is_better,
        }

    @classmethod
    def from_dict(cls, data: dict) -> AccuracyRadius:
        if data.get("kind") != RADIUS_KIND:
            raise InvalidInput(f"unknown accuracy radius kind {data.get('kind')!r}; this vloc reads {RADIUS_KIND!r}")
        return cls(
            float(data["coverage"]),
            tuple(float(r) for r in data["radii_m"]),
            tuple(float(e) for e in data.get("edges", ())),
            tuple(int(c) for c in data.get("counts", ())),
            data.get("feature"),
            bool(data.get("higher_is_better", True)),
        )


def reliability(confidence, correct, bins: int = 10) -> dict:
    """How honest confidences are on answers whose outcome is known: the reliability diagram
    (per equal-width confidence bin: count, mean confidence, fraction right), the expected
    calibration error (the count-weighted mean |confidence - fraction right| over bins) and the
    overall gap |mean confidence - fraction right|."""
    c = np.asarray(confidence, dtype=np.float64).reshape(-1)
    y = np.asarray(correct, dtype=np.float64).reshape(-1)
    if len(c) != len(y):
        raise InvalidInput(f"{len(c)} confidences but {len(y)} outcomes")
    if len(c) == 0:
        return {"n": 0, "mean_confidence": None, "fraction_right": None, "gap": None, "ece": None, "bins": []}
    index = np.minimum((c * bins).astype(int), bins - 1)
    table, ece = [], 0.0
    for b in range(bins):
        inside = index == b
        if inside.any():
            mean_c, right = float(c[inside].mean()), float(y[inside].mean())
            ece += inside.sum() / len(c) * abs(mean_c - right)
            table.append(
                {"lo": b / bins, "hi": (b + 1) / bins, "n": int(inside.sum()), "confidence": mean_c, "right": right}
            )
    return {
        "n": int(len(c)),
        "mean_confidence": float(c.mean()),
        "fraction_right": float(y.mean()),
        "gap": float(abs(c.mean() - y.mean())),
        "ece": float(ece),
        "bins": table,
    }


def radius_coverage(errors_m, radii_m) -> dict:
    """How often the stated radii held: the share of answers whose error is within the radius
    each stated (errors inf for an answer with no location)."""
    e = np.asarray(errors_m, dtype=np.float64).reshape(-1)
    r = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    if len(e) != len(r):
        raise InvalidInput(f"{len(e)} errors but {len(r)} radii")
    held = e <= r
    return {
        "n": int(len(e)),
        "held": int(held.sum()),
        "coverage": float(held.mean()) if len(e) else None,
        "median_radius_m": float(np.median(r)) if len(r) else None,
    }
