"""Divide&Classify heads on frozen descriptors (thesis ch. 6.3.2).

One classifier per cell group (:mod:`services.index.cells`). The AAMC head of group ``g`` is a
prototype matrix ``W_g`` (S_g x d) trained with the additive angular margin (ArcFace) loss;
at inference every group scores the query by cosine ``x . W_g^T`` (both normalised), the
scores of all groups are concatenated and ranked, and the top cell over all groups is the
prediction. A plain linear softmax (cross-entropy) head is kept for comparison (``head="ce"``).

Here the descriptor network is frozen (the map's descriptors are what we have), so training is
just the heads, on the CPU. Prototypes start from the normalised mean descriptor of their cell:
with frozen descriptors that is already a nearest-class-mean classifier, and the margin loss
then separates confusable cells; starting from random prototypes needs many more epochs.

Probabilities are ``softmax(t * score)`` over the concatenated scores of all trained cells,
``t`` being the training scale ``s`` for AAMC and 1 for the CE head (whose logits already carry
their scale). They rank cells; they are not calibrated. The calibrated number is
``confidence``: P(top cell within ``localized_radius_m`` of the truth), a monotone logistic
function of two signals measured on a held-out split of the database images:

- agreement: how many of the groups' best cells lie within ``agreement_radius_m`` of the top
  cell (the thesis's expert agreement; 30 m by default, just over the 28.3 m between diagonal
  neighbours, so each of the 4 groups can agree with a correct top cell);
- margin: the top score minus the best score of a cell farther than ``agreement_radius_m``
  (a rival location, not a neighbour of the same place), among the top ``RIVAL_POOL`` cells.

Held-out database images are easier than real queries (same capture conditions), so the
calibration is optimistic on hard query sets; the held-out figures are reported as such.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from services.common.errors import InvalidOption, MapFormatError
from services.index.cells import (
    DEFAULT_CELL_SIZE_M, DEFAULT_GROUP_SIDE, DEFAULT_MIN_IMAGES, CellTable, assign_cells,
    cell_to_cell_distances_m, centre_distances_m, localization_recall, select_training_cells,
)

FORMAT = "vloc-dnc"
FORMAT_VERSION = 1
HEADS = ("aamc", "ce")
RIVAL_POOL = 32  # candidates searched for a rival cell when computing the margin
PREDICT_CHUNK = 1024  # queries scored at once: 1024 x 50k classes is 200 MB of scores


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
    localized_radius_m: float = 25.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise InvalidOption(f"head must be one of {HEADS}, got {self.head!r}")
        if not 0.0 < self.heldout_fraction < 1.0:
            raise InvalidOption(f"heldout_fraction must be in (0, 1): calibration needs held-out images, got {self.heldout_fraction}")
        if self.scale <= 0 or not 0.0 <= self.margin < math.pi / 2:
            raise InvalidOption(f"need scale > 0 and 0 <= margin < pi/2, got s={self.scale}, m={self.margin}")
        if self.epochs < 0 or self.lr <= 0 or self.batch_size < 1:
            raise InvalidOption("need epochs >= 0, lr > 0 and batch_size >= 1")

    @classmethod
    def from_dict(cls, values: dict) -> "DnCConfig":
        return cls(**values)


def arcface_logits(cosine: torch.Tensor, labels: torch.Tensor, scale: float, margin: float) -> torch.Tensor:
    """``s * cos(theta + m)`` for the true class, ``s * cos(theta)`` elsewhere (ArcFace). Past
    ``theta = pi - m`` cos(theta + m) would rise again, so it continues linearly there (the
    usual insightface form)."""
    cos_m, sin_m = math.cos(margin), math.sin(margin)
    target = cosine.gather(1, labels[:, None])
    sine = torch.sqrt((1.0 - target * target).clamp_min(1e-9))
    with_margin = target * cos_m - sine * sin_m
    with_margin = torch.where(target > math.cos(math.pi - margin), with_margin, target - math.sin(math.pi - margin) * margin)
    return scale * cosine.scatter(1, labels[:, None], with_margin)


@dataclass
class ConfidenceCalibration:
    """P(localized) = sigmoid(intercept + a * agreement_fraction + b * margin) with a, b >= 0,
    hence monotone non-decreasing in both. ``agreement_fraction = (agreement - 1) / (G - 1)``."""

    intercept: float
    agreement_weight: float
    margin_weight: float
    n_groups: int
    fitted_on: int = 0
    positive_rate: float = float("nan")
    brier: float = float("nan")

    def agreement_fraction(self, agreement) -> np.ndarray:
        agreement = np.asarray(agreement, dtype=np.float64)
        return (agreement - 1.0) / (self.n_groups - 1) if self.n_groups > 1 else np.zeros_like(agreement)

    def __call__(self, agreement, margin) -> np.ndarray:
        z = (self.intercept + self.agreement_weight * self.agreement_fraction(agreement)
             + self.margin_weight * np.asarray(margin, dtype=np.float64))
        return 1.0 / (1.0 + np.exp(-z))

    @classmethod
    def fit(cls, agreement, margin, localized, n_groups: int, l2: float = 1e-3) -> "ConfidenceCalibration":
        """Maximum likelihood with a small ridge (keeps the weights finite when the held-out
        split is separable or all one outcome); weights kept non-negative through softplus."""
        probe = cls(0.0, 0.0, 0.0, n_groups)
        features = torch.tensor(np.stack([probe.agreement_fraction(agreement), np.asarray(margin, np.float64)], 1))
        target = torch.tensor(np.asarray(localized, dtype=np.float64))
        if len(target) == 0:
            raise InvalidOption("cannot calibrate confidence on an empty held-out split")
        intercept = torch.zeros(1, dtype=torch.float64, requires_grad=True)
        raw_weights = torch.zeros(2, dtype=torch.float64, requires_grad=True)
        optimiser = torch.optim.LBFGS([intercept, raw_weights], max_iter=200, line_search_fn="strong_wolfe")

        def closure():
            optimiser.zero_grad()
            weights = F.softplus(raw_weights)
            loss = F.binary_cross_entropy_with_logits(intercept + features @ weights, target)
            loss = loss + l2 * (weights.square().sum() + intercept.square().sum())
            loss.backward()
            return loss

        optimiser.step(closure)
        weights = F.softplus(raw_weights).detach().numpy()
        fitted = cls(float(intercept.item()), float(weights[0]), float(weights[1]), n_groups, len(target),
                     float(target.mean()))
        fitted.brier = float(np.mean((fitted(agreement, margin) - target.numpy()) ** 2))
        return fitted

    def to_dict(self) -> dict:
        return {"kind": "logistic(agreement_fraction, margin)", **asdict(self)}

    @classmethod
    def from_dict(cls, values: dict) -> "ConfidenceCalibration":
        return cls(**{k: v for k, v in values.items() if k != "kind"})


@dataclass
class CellPrediction:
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
    calibration: ConfidenceCalibration | None = None
    report: dict = field(default_factory=dict)

    @property
    def temperature(self) -> float:
        return self.config.scale if self.config.head == "aamc" else 1.0

    def scores(self, descriptors: np.ndarray) -> np.ndarray:
        """(q, K) class scores; numpy's BLAS is faster than torch for a single query here."""
        x = np.ascontiguousarray(np.atleast_2d(descriptors), dtype=np.float32)
        x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        out = x @ self.weights.T
        if self.bias is not None:
            out += self.bias
        return out

    def predict(self, descriptors: np.ndarray, top_n: int = 10) -> CellPrediction:
        """Top cells and confidence per query; large batches go in chunks of ``PREDICT_CHUNK``
        queries so the (queries x classes) score matrix stays small."""
        descriptors = np.atleast_2d(descriptors)
        if len(descriptors) <= PREDICT_CHUNK:
            return self._predict_chunk(descriptors, top_n)
        parts = [self._predict_chunk(descriptors[i:i + PREDICT_CHUNK], top_n)
                 for i in range(0, len(descriptors), PREDICT_CHUNK)]
        return CellPrediction(*(np.concatenate([getattr(p, f.name) for p in parts])
                                for f in dataclasses.fields(CellPrediction)))

    def _predict_chunk(self, descriptors: np.ndarray, top_n: int) -> CellPrediction:
        scores = self.scores(descriptors)
        n_queries, n_classes = scores.shape
        top_n = min(max(int(top_n), 1), n_classes)
        pool = min(max(top_n, RIVAL_POOL), n_classes)
        rows = np.arange(n_queries)[:, None]
        if pool < n_classes:
            candidates = np.argpartition(-scores, pool - 1, axis=1)[:, :pool]
        else:
            candidates = np.broadcast_to(np.arange(n_classes), (n_queries, n_classes))
        candidates = np.take_along_axis(candidates, np.argsort(-scores[rows, candidates], axis=1, kind="stable"), 1)
        ranked_scores = scores[rows, candidates]

        # log-sum-exp over all classes, shifted by the top score (float32 is exact enough there)
        peak = self.temperature * ranked_scores[:, :1]
        log_norm = peak + np.log(np.exp(self.temperature * scores - peak).sum(axis=1, keepdims=True, dtype=np.float64))
        probabilities = np.exp(self.temperature * ranked_scores[:, :top_n] - log_norm)

        top_cell = self.class_cell[candidates[:, 0]]
        group_best = np.stack([
            self.class_cell[self.group_offsets[g] + scores[:, self.group_offsets[g]:self.group_offsets[g + 1]].argmax(1)]
            for g in range(len(self.group_offsets) - 1) if self.group_offsets[g + 1] > self.group_offsets[g]
        ], axis=1)
        agreement = (cell_to_cell_distances_m(self.cells, top_cell[:, None], group_best)
                     <= self.config.agreement_radius_m).sum(axis=1)
        pool_far = cell_to_cell_distances_m(self.cells, top_cell[:, None], self.class_cell[candidates]) > self.config.agreement_radius_m
        # no rival in the pool: the last pooled score bounds the rival's from above
        rival = np.where(pool_far.any(1), ranked_scores[rows[:, 0], pool_far.argmax(1)], ranked_scores[:, -1])
        margin = ranked_scores[:, 0] - rival
        confidence = (self.calibration(agreement, margin) if self.calibration is not None
                      else np.full(n_queries, np.nan))
        return CellPrediction(self.class_cell[candidates[:, :top_n]], probabilities.astype(np.float32),
                              ranked_scores[:, :top_n].astype(np.float32), agreement.astype(np.int64),
                              margin.astype(np.float64), confidence)

    # -- persistence: one npz (arrays + the same metadata as JSON) and a dict for the manifest

    def manifest_section(self) -> dict:
        return {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "config": asdict(self.config),
            "cells": len(self.cells), "classes": int(len(self.class_cell)),
            "classes_per_group": np.diff(self.group_offsets).astype(int).tolist(),
            "calibration": self.calibration.to_dict() if self.calibration else None,
            "report": self.report,
        }

    def save(self, path: str | Path) -> dict:
        meta = self.manifest_section()
        arrays = {**self.cells.to_arrays(), "class_cell": self.class_cell, "group_offsets": self.group_offsets,
                  "weights": self.weights, "meta_json": np.array(json.dumps(meta))}
        if self.bias is not None:
            arrays["bias"] = self.bias
        with open(path, "wb") as handle:  # a file handle: np.savez would append ".npz" to a str path
            np.savez(handle, **arrays)
        return meta

    @classmethod
    def load(cls, path: str | Path) -> "DnCModel":
        try:
            with np.load(path, allow_pickle=False) as arrays:
                meta = json.loads(str(arrays["meta_json"]))
                if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
                    raise MapFormatError(f"{path} is not a {FORMAT} v{FORMAT_VERSION} file",
                                         format=meta.get("format"), version=meta.get("format_version"))
                calibration = meta["calibration"]
                return cls(
                    config=DnCConfig.from_dict(meta["config"]), cells=CellTable.from_arrays(arrays),
                    class_cell=arrays["class_cell"], group_offsets=arrays["group_offsets"],
                    weights=arrays["weights"], bias=arrays["bias"] if "bias" in arrays else None,
                    calibration=ConfidenceCalibration.from_dict(calibration) if calibration else None,
                    report=meta["report"],
                )
        except (KeyError, ValueError, OSError) as exc:
            raise MapFormatError(f"cannot read D&C model {path}: {exc}") from exc


def _split_heldout(image_cell: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A held-out mask: ``fraction`` of each cell's images (rounded down, at least none), so every
    trained cell keeps most of its images for training."""
    heldout = np.zeros(len(image_cell), dtype=bool)
    order = np.argsort(image_cell, kind="stable")
    sorted_cells = image_cell[order]
    starts = np.flatnonzero(np.r_[True, sorted_cells[1:] != sorted_cells[:-1]])
    stops = np.r_[starts[1:], len(order)]
    for start, stop in zip(starts, stops):
        take = int((stop - start) * fraction)
        if take:
            heldout[rng.choice(order[start:stop], take, replace=False)] = True
    return heldout


def _train_group(x: torch.Tensor, labels: torch.Tensor, n_classes: int, config: DnCConfig,
                 generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor | None, list[float]]:
    """Train one group's head; returns (weights, bias or None, mean loss per epoch)."""
    means = torch.zeros((n_classes, x.shape[1]), dtype=torch.float32).index_add_(0, labels, x)
    weight = torch.nn.Parameter(F.normalize(means, dim=1))
    params = [weight]
    bias = None
    if config.head == "ce":
        bias = torch.nn.Parameter(torch.zeros(n_classes))
        params.append(bias)
    optimiser = torch.optim.Adam(params, lr=config.lr)
    losses = []
    for _ in range(config.epochs):
        order = torch.randperm(len(x), generator=generator)
        total = 0.0
        for start in range(0, len(x), config.batch_size):
            batch = order[start:start + config.batch_size]
            xb, yb = x[batch], labels[batch]
            if config.head == "aamc":
                logits = arcface_logits(xb @ F.normalize(weight, dim=1).T, yb, config.scale, config.margin)
            else:
                logits = xb @ weight.T + bias
            loss = F.cross_entropy(logits, yb)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += loss.item() * len(batch)
        losses.append(total / max(len(x), 1))
    with torch.no_grad():
        final = F.normalize(weight, dim=1) if config.head == "aamc" else weight.detach().clone()
    return final.detach(), (bias.detach().clone() if bias is not None else None), losses


def train_dnc(descriptors: np.ndarray, east, north, zone, letter, lat, lon,
              config: DnCConfig | None = None) -> DnCModel:
    """Cells, held-out split, one head per group, and the confidence calibration, from the map's
    database descriptors (row i = image i) and coordinates. Deterministic for a given seed."""
    config = config or DnCConfig()
    started = time.perf_counter()
    x_all = np.ascontiguousarray(descriptors, dtype=np.float32)
    x_all = x_all / np.maximum(np.linalg.norm(x_all, axis=1, keepdims=True), 1e-12)
    assignment = assign_cells(east, north, zone, letter, config.cell_size_m, config.group_side)
    selection = select_training_cells(assignment, config.min_images)
    table, image_cell = assignment.table, assignment.image_cell
    if not selection.trained.any():
        raise InvalidOption(f"no cell has {config.min_images} images: lower min_images or add images",
                            **selection.report())
    rng = np.random.default_rng(config.seed)
    heldout = _split_heldout(image_cell, config.heldout_fraction, rng)
    train_mask = selection.image_trained & ~heldout
    if config.max_train_images_per_cell is not None:
        # keep a random max_train_images_per_cell of each cell: shuffle, group by cell (stable
        # sort keeps the shuffle inside a cell), rank within the cell
        pool = rng.permutation(np.flatnonzero(train_mask))
        pool = pool[np.argsort(image_cell[pool], kind="stable")]
        pool_cells = image_cell[pool]
        rank_in_cell = np.arange(len(pool)) - np.searchsorted(pool_cells, pool_cells)
        train_mask[pool[rank_in_cell >= config.max_train_images_per_cell]] = False

    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    groups = table.group
    class_cells, weights, biases, losses = [], [], [], []
    offsets = [0]
    for g in range(table.n_groups):
        cells_g = np.flatnonzero(selection.trained & (groups == g))
        rows = np.flatnonzero(train_mask & np.isin(image_cell, cells_g))
        label_of_cell = np.full(len(table), -1, dtype=np.int64)
        label_of_cell[cells_g] = np.arange(len(cells_g))
        if len(cells_g):
            w, b, group_losses = _train_group(torch.from_numpy(x_all[rows]), torch.from_numpy(label_of_cell[image_cell[rows]]),
                                              len(cells_g), config, generator)
            weights.append(w.numpy())
            biases.append(b.numpy() if b is not None else None)
            losses.append(group_losses)
        class_cells.append(cells_g)
        offsets.append(offsets[-1] + len(cells_g))
    train_s = time.perf_counter() - started

    model = DnCModel(
        config=config, cells=table, class_cell=np.concatenate(class_cells).astype(np.int64),
        group_offsets=np.asarray(offsets, dtype=np.int64),
        weights=np.ascontiguousarray(np.concatenate(weights), dtype=np.float32),
        bias=np.concatenate(biases).astype(np.float32) if config.head == "ce" else None,
    )
    heldout_rows = np.flatnonzero(heldout)
    east, north, lat, lon = (np.asarray(v, dtype=np.float64) for v in (east, north, lat, lon))
    zone, letter = np.asarray(zone), np.asarray(letter)
    prediction = model.predict(x_all[heldout_rows], top_n=20)
    distances = centre_distances_m(table, prediction.cells, east[heldout_rows], north[heldout_rows],
                                   zone[heldout_rows], letter[heldout_rows], lat[heldout_rows], lon[heldout_rows])
    localized = distances[:, 0] <= config.localized_radius_m
    model.calibration = ConfidenceCalibration.fit(prediction.agreement, prediction.margin, localized, table.n_groups)
    model.report = {
        **selection.report(),
        "train_images": int(train_mask.sum()), "heldout_images": len(heldout_rows),
        "train_seconds": round(train_s, 3), "loss_per_epoch_per_group": losses,
        "heldout_lr": {str(n): v for n, v in localization_recall(distances, (1, 5, 10, 20), config.localized_radius_m).items()},
        "note": "held-out database images: optimistic for real queries",
    }
    return model
