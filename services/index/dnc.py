"""Divide&Classify heads on frozen descriptors (thesis ch. 6.3.2).

One classifier per cell group (:mod:`services.index.cells`). The AAMC head of group ``g`` is a
prototype matrix ``W_g`` (S_g x d) trained with the additive angular margin (ArcFace) loss;
at inference every group scores the query by cosine ``x . W_g^T`` (both normalised), the
scores of all groups are concatenated and ranked, and the top cell over all groups is the
prediction. A plain linear softmax (cross-entropy) head is kept for comparison (``head="ce"``).

This module is the serving side (numpy + FAISS): the model, its file, prediction and the
confidence function. Training the heads and fitting the confidence (torch) live in
:mod:`services.index.dnc_train`, which the index servers never import.

Probabilities are ``softmax(t * score)`` over the shortlisted cells (below), ``t`` being the
training scale ``s`` for AAMC and 1 for the CE head (whose logits already carry their scale).
They rank cells; they are not calibrated. The calibrated number is ``confidence``: P(top cell
within ``localized_radius_m`` of the truth), a monotone logistic function of two signals
measured on a held-out split of the database images:

- agreement: how many of the groups' best cells lie within ``agreement_radius_m`` of the top
  cell (the thesis's expert agreement; 30 m by default, just over the 28.3 m between diagonal
  neighbours, so each of the 4 groups can agree with a correct top cell);
- margin: the top score minus the best score of a cell farther than ``agreement_radius_m``
  (a rival location, not a neighbour of the same place).

Cells are ranked through a FAISS index over the prototypes (``prototype_index``, a factory
string; HNSW by default), which returns a shortlist of the ``SHORTLIST`` best classes per query.
Everything else (top-N, probabilities, each group's best cell, the rival) is read from that
shortlist. A dense product with every prototype costs O(cells x d) per query, 2.2 ms for the 40k
cells of a 1M-image map on this machine, 10x more at 10x the area; HNSW answers the same
shortlist in 0.16 ms (0.06 ms at 4k cells) with the same top cell on the benchmark's queries
(docs/dnc.md). ``prototype_index="Flat"`` gives the exact shortlist. Leaving the classes past
the shortlist out of the softmax's normaliser drops terms of ``exp(-t * gap)`` relative to the
top cell, ``gap`` being their score deficit.

Held-out database images are easier than real queries (same capture conditions), so the
calibration is optimistic on hard query sets; the held-out figures are reported as such, and
``vloc calibrate`` re-fits it on geotagged queries (index_builder/calibrate.py); both fits are
:func:`services.index.dnc_train.fit_confidence`, a :class:`services.common.calibration.Calibration`
like every stage's.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import faiss
import numpy as np

from services.common.calibration import Calibration
from services.common.errors import InvalidOption, MapFormatError
from services.common.manifest import DEFAULT_RADIUS_M
from services.index.cells import (
    DEFAULT_CELL_SIZE_M,
    DEFAULT_GROUP_SIDE,
    DEFAULT_MIN_IMAGES,
    CellTable,
    cell_to_cell_distances_m,
)

FORMAT = "vloc-dnc"
FORMAT_VERSION = 2  # v2: the prototype index is stored with the heads
HEADS = ("aamc", "ce")
SHORTLIST = 64  # classes ranked per query; the top-N, group agreement and rival come from them


@dataclass
class DnCConfig:
    """Training and inference options. Defaults: the thesis grid (M=20 m, N=2, 10 images) and
    margin m=0.2; s=30 rather than the thesis's 100, 4 epochs of Adam at lr 1e-3, measured on the
    structured synthetic map of tests/test_dnc_heads.py (docs/dnc.md: LR@1 0.83 at s=30, 0.83 at
    s=100, 0.76 for the untrained class means, 0.72-0.76 for CE); s=100 was no better on frozen
    descriptors and saturates the softmax probabilities."""

    cell_size_m: float = DEFAULT_CELL_SIZE_M
    group_side: int = DEFAULT_GROUP_SIDE
    min_images: int = DEFAULT_MIN_IMAGES
    head: str = "aamc"
    scale: float = 30.0
    margin: float = 0.2
    epochs: int = 4
    lr: float = 1e-3
    batch_size: int = 256
    heldout_fraction: float = 0.1
    # subsample large maps: at most this many training images per cell (None: all of them)
    max_train_images_per_cell: int | None = None
    agreement_radius_m: float = 30.0
    localized_radius_m: float = DEFAULT_RADIUS_M
    # cell ranking: FAISS factory string over the prototypes, and its search parameters in
    # faiss.ParameterSpace syntax ("efSearch=64" for HNSW, "nprobe=16" for IVF, "" for Flat).
    # HNSW16 at efSearch 64 found the exact top cell for every benchmark query at 4k and 40k
    # cells (docs/dnc.md)
    prototype_index: str = "HNSW16"
    prototype_search: str = "efSearch=64"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise InvalidOption(f"head must be one of {HEADS}, got {self.head!r}")
        if not 0.0 < self.heldout_fraction < 1.0:
            raise InvalidOption(
                f"heldout_fraction must be in (0, 1): calibration needs held-out images, got {self.heldout_fraction}"
            )
        if self.scale <= 0 or not 0.0 <= self.margin < math.pi / 2:
            raise InvalidOption(f"need scale > 0 and 0 <= margin < pi/2, got s={self.scale}, m={self.margin}")
        if self.epochs < 0 or self.lr <= 0 or self.batch_size < 1:
            raise InvalidOption("need epochs >= 0, lr > 0 and batch_size >= 1")

    @classmethod
    def from_dict(cls, values: dict) -> DnCConfig:
        return cls(**values)


def build_prototype_index(weights: np.ndarray, bias: np.ndarray | None, factory: str, search: str) -> faiss.Index:
    """An inner-product FAISS index over the class weights. A CE head's bias becomes one more
    coordinate (queries get a 1 there), so ``x . w + b`` is a plain inner product too. Built on
    one thread: HNSW's graph then depends only on the weights, so a rebuild gives the same map."""
    vectors = np.ascontiguousarray(weights if bias is None else np.hstack([weights, bias[:, None]]), dtype=np.float32)
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        index = faiss.index_factory(vectors.shape[1], factory, faiss.METRIC_INNER_PRODUCT)
        if not index.is_trained:
            index.train(vectors)
        index.add(vectors)
        if search:
            faiss.ParameterSpace().set_index_parameters(index, search)
    except RuntimeError as exc:  # FAISS reports bad factory strings and parameters this way
        raise InvalidOption(
            f"cannot build the prototype index {factory!r} with {search!r}: {exc}".splitlines()[0]
        ) from exc
    finally:
        faiss.omp_set_num_threads(threads)
    return index


def agreement_fraction(agreement, n_groups: int) -> np.ndarray:
    """The calibration's first feature: ``(agreement - 1) / (G - 1)`` in [0, 1] (0 with one group)."""
    agreement = np.asarray(agreement, dtype=np.float64)
    return (agreement - 1.0) / (n_groups - 1) if n_groups > 1 else np.zeros_like(agreement)


def confidence_features(agreement, margin, n_groups: int) -> dict[str, np.ndarray]:
    """The evidence D&C's confidence reads, by the names its :class:`Calibration` has."""
    return {"agreement_fraction": agreement_fraction(agreement, n_groups), "margin": np.asarray(margin)}


@dataclass
class CellScores:
    """Per query (rows): top cells best first, their probabilities, and the confidence signals."""

    cells: np.ndarray  # (q, N) int64 cell ids into the model's CellTable
    probabilities: np.ndarray  # (q, N) float32
    scores: np.ndarray  # (q, N) float32 cosine (AAMC) or logit (CE)
    agreement: np.ndarray  # (q,) int: groups whose best cell is near the top cell (1..G)
    margin: np.ndarray  # (q,) float: top score - best rival score
    confidence: np.ndarray  # (q,) calibrated P(top cell within localized_radius_m)


@dataclass
class DnCModel:
    config: DnCConfig
    cells: CellTable
    class_cell: np.ndarray  # (K,) cell id of each class, classes grouped by group, id order inside
    group_offsets: np.ndarray  # (G+1,) classes of group g are class_cell[offsets[g]:offsets[g+1]]
    weights: np.ndarray  # (K, d) float32: unit prototypes (AAMC) or linear weights (CE)
    bias: np.ndarray | None  # (K,) for CE
    prototypes: faiss.Index  # ranks the classes (build_prototype_index)
    calibration: Calibration | None = None  # P(localized) from agreement_fraction and margin
    report: dict = field(default_factory=dict)

    @property
    def temperature(self) -> float:
        return self.config.scale if self.config.head == "aamc" else 1.0

    def shortlist(self, descriptors: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
        """(scores, classes) of the ``size`` best classes per query, best first; class -1 and
        score -inf where the index found fewer."""
        x = np.ascontiguousarray(np.atleast_2d(descriptors), dtype=np.float32)
        x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        if self.bias is not None:
            x = np.hstack([x, np.ones((len(x), 1), np.float32)])
        scores, classes = self.prototypes.search(x, size)
        scores[classes < 0] = -np.inf
        return scores, classes

    def predict(self, descriptors: np.ndarray, top_n: int = 10) -> CellScores:
        """Top cells (-1 padded if the shortlist is short) and confidence per query."""
        n_classes = len(self.class_cell)
        top_n = min(max(int(top_n), 1), n_classes)
        ranked_scores, candidates = self.shortlist(descriptors, min(max(top_n, SHORTLIST), n_classes))
        valid = candidates >= 0
        rows = np.arange(len(candidates))
        cells = np.where(valid, self.class_cell[candidates], -1)
        top_cell = cells[:, 0]

        # log-sum-exp over the shortlist, shifted by the top score
        logits = self.temperature * ranked_scores.astype(np.float64)
        log_norm = logits[:, :1] + np.log(np.exp(logits - logits[:, :1]).sum(axis=1, keepdims=True))
        probabilities = np.exp(logits[:, :top_n] - log_norm)

        # distances from the top cell to every shortlisted cell, computed once for both signals
        from_top = cell_to_cell_distances_m(self.cells, top_cell[:, None], np.where(valid, cells, top_cell[:, None]))
        near = valid & (from_top <= self.config.agreement_radius_m)
        far = valid & ~near
        # a group agrees when its best shortlisted cell is near the top cell (absent: it does not)
        class_group = np.searchsorted(self.group_offsets, candidates, side="right") - 1
        agreement = np.zeros(len(cells), dtype=np.int64)
        for g in range(len(self.group_offsets) - 1):
            in_group = valid & (class_group == g)
            agreement += in_group.any(1) & near[rows, in_group.argmax(1)]
        # no rival in the shortlist: its last score bounds the rival's from above
        last = ranked_scores[rows, valid.sum(1) - 1]
        rival = np.where(far.any(1), ranked_scores[rows, far.argmax(1)], last)
        margin = ranked_scores[:, 0].astype(np.float64) - rival
        confidence = (
            self.calibration.probability(**confidence_features(agreement, margin, self.cells.n_groups))
            if self.calibration is not None
            else np.full(len(cells), np.nan)
        )
        return CellScores(
            cells[:, :top_n],
            probabilities.astype(np.float32),
            ranked_scores[:, :top_n].astype(np.float32),
            agreement,
            margin,
            confidence,
        )

    # -- persistence: one npz (arrays + the same metadata as JSON) and a dict for the manifest

    def manifest_section(self) -> dict:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config": asdict(self.config),
            "cells": len(self.cells),
            "classes": int(len(self.class_cell)),
            "classes_per_group": np.diff(self.group_offsets).astype(int).tolist(),
            "calibration": self.calibration.to_dict() if self.calibration else None,
            "report": self.report,
        }

    def save(self, path: str | Path) -> dict:
        meta = self.manifest_section()
        arrays = {
            **self.cells.to_arrays(),
            "class_cell": self.class_cell,
            "group_offsets": self.group_offsets,
            "weights": self.weights,
            "prototype_index": faiss.serialize_index(self.prototypes),
            "meta_json": np.array(json.dumps(meta)),
        }
        if self.bias is not None:
            arrays["bias"] = self.bias
        with open(path, "wb") as handle:  # a file handle: np.savez would append ".npz" to a str path
            np.savez(handle, **arrays)
        return meta

    @classmethod
    def load(cls, path: str | Path) -> DnCModel:
        try:
            with np.load(path, allow_pickle=False) as arrays:
                meta = json.loads(str(arrays["meta_json"]))
                if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
                    raise MapFormatError(
                        f"{path} is not a {FORMAT} v{FORMAT_VERSION} file; rebuild the map with `vloc build --dnc`",
                        format=meta.get("format"),
                        version=meta.get("format_version"),
                    )
                calibration = meta["calibration"]
                config = DnCConfig.from_dict(meta["config"])
                prototypes = faiss.deserialize_index(arrays["prototype_index"])
                if config.prototype_search:
                    faiss.ParameterSpace().set_index_parameters(prototypes, config.prototype_search)
                return cls(
                    config=config,
                    cells=CellTable.from_arrays(arrays),
                    class_cell=arrays["class_cell"],
                    group_offsets=arrays["group_offsets"],
                    weights=arrays["weights"],
                    bias=arrays["bias"] if "bias" in arrays else None,
                    prototypes=prototypes,
                    calibration=Calibration.from_dict(calibration) if calibration else None,
                    report=meta["report"],
                )
        except (KeyError, ValueError, OSError, RuntimeError) as exc:  # RuntimeError: FAISS
            raise MapFormatError(f"cannot read D&C model {path}: {exc}") from exc
