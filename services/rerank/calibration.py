"""The re-rank stage's calibration: the probability that its best candidate is right, a
:class:`services.common.calibration.Calibration` on the evidence :func:`rerank_evidence` reads
from a re-ranked candidate list, fit on (evidence, was the best candidate right?) pairs that the
map builder gathers by re-ranking held-out database images (``vloc calibrate``: geotagged
queries). Two features:

* ``inliers``: the best candidate's verified inlier count, on ``log1p`` (a pair with 800 inliers
  is not much surer than one with 200);
* ``place_margin``: ``log1p`` of the best's inliers less that of the best candidate more than the
  stage's radius from it (0 inliers when none is), the counterpart of retrieval's similarity
  margin. Inliers alone cannot tell a place from a look-alike (a corridor's repeated doors
  verify as well as the right ones): a look-alike with almost as many inliers can.

A map fit before the margin names only ``inliers``; its calibration reads only that."""

from __future__ import annotations

import numpy as np

from services.common.calibration import Calibration
from services.common.errors import InvalidInput

RERANK_TRANSFORMS = {"inliers": "log1p"}


def rerank_evidence(table, ranked_ids, inliers, radius_m: float) -> dict[str, float]:
    """The evidence of a re-ranked list (``ranked_ids`` best first, their ``inliers``), read alike
    by the builder's calibration and the serving stage."""
    ranked_ids, inliers = np.asarray(ranked_ids, dtype=np.int64), np.asarray(inliers, dtype=np.float64)
    if len(ranked_ids) == 0 or len(ranked_ids) != len(inliers):
        raise InvalidInput(f"{len(ranked_ids)} candidates and {len(inliers)} inlier counts")
    rivals = inliers[table.distances_m(int(ranked_ids[0]), ranked_ids) > radius_m]
    rival = float(rivals.max()) if len(rivals) else 0.0
    return {"inliers": float(inliers[0]), "place_margin": float(np.log1p(inliers[0]) - np.log1p(rival))}


def evidence_columns(evidence: list[dict[str, float]]) -> dict[str, np.ndarray]:
    """Many lists' :func:`rerank_evidence` (at least one) as one array per feature, what a fit takes."""
    return {name: np.array([e[name] for e in evidence]) for name in evidence[0]}


def fit_rerank_calibration(evidence: dict[str, np.ndarray], correct, sample_weight=None) -> Calibration:
    """The curve on :func:`rerank_evidence`'s features (or any subset of them, ``inliers`` alone
    as before the margin); needs both outcomes: a curve fit on one class says nothing about the
    other."""
    y = np.asarray(correct, dtype=bool).reshape(-1)
    for name, values in evidence.items():
        if len(np.reshape(values, -1)) != len(y):
            raise InvalidInput(f"{len(np.reshape(values, -1))} values of {name} but {len(y)} labels")
    if len(y) < 2 or y.min() == y.max():
        raise InvalidInput("calibrating confidence needs both correct and wrong candidates")
    features = {name: np.asarray(values, dtype=np.float64) for name, values in evidence.items()}
    return Calibration.fit(features, y, RERANK_TRANSFORMS, sample_weight=sample_weight)


def fit_inlier_calibration(inliers, correct) -> Calibration:
    """The curve on the inlier count alone (a :class:`services.rerank.Reranker`'s per-candidate
    confidence)."""
    return fit_rerank_calibration({"inliers": inliers}, correct)
