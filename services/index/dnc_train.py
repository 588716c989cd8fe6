"""Training Divide&Classify heads and fitting their confidence (build time, torch).

Produces the :class:`services.index.dnc.DnCModel` that the index service loads and runs with
numpy + FAISS only; this module is imported by ``vloc build`` and ``vloc calibrate``
(index_builder), by the benchmarks and the tests, never by a server.

Here the descriptor network is frozen (the map's descriptors are what we have), so training is
just the heads, on the CPU. Prototypes start from the normalised mean descriptor of their cell:
with frozen descriptors that is already a nearest-class-mean classifier, and the margin loss
then separates confusable cells; starting from random prototypes needs many more epochs.
The model, its options, the prediction and the confidence signals are described in
:mod:`services.index.dnc`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from services.common.calibration import Calibration
from services.common.errors import InvalidOption
from services.index.cells import (
    CellAssignment,
    TrainingSelection,
    assign_cells,
    centre_distances_m,
    localization_recall,
    select_training_cells,
)
from services.index.dnc import DnCConfig, DnCModel, build_prototype_index, confidence_features


def arcface_logits(cosine: torch.Tensor, labels: torch.Tensor, scale: float, margin: float) -> torch.Tensor:
    """``s * cos(theta + m)`` for the true class, ``s * cos(theta)`` elsewhere (ArcFace). Past
    ``theta = pi - m`` cos(theta + m) would rise again, so it continues linearly there (the
    usual insightface form)."""
    cos_m, sin_m = math.cos(margin), math.sin(margin)
    target = cosine.gather(1, labels[:, None])
    sine = torch.sqrt((1.0 - target * target).clamp_min(1e-9))
    with_margin = target * cos_m - sine * sin_m
    with_margin = torch.where(
        target > math.cos(math.pi - margin), with_margin, target - math.sin(math.pi - margin) * margin
    )
    return scale * cosine.scatter(1, labels[:, None], with_margin)


def fit_confidence(agreement, margin, localized, n_groups: int, sample_weight=None) -> Calibration:
    """P(localized) on (agreement fraction, margin): the shared :class:`Calibration` (monotone
    logistic, weights >= 0, a small ridge that keeps them finite on a separable split)."""
    if len(localized) == 0:
        raise InvalidOption("cannot calibrate confidence on an empty held-out split")
    return Calibration.fit(
        confidence_features(agreement, margin, n_groups),
        localized,
        sample_weight=sample_weight,
    )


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


def _train_group(
    x: torch.Tensor, labels: torch.Tensor, n_classes: int, config: DnCConfig, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor | None, list[float]]:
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
            batch = order[start : start + config.batch_size]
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


def held_out_share(images: int) -> str:
    """The smallest ``heldout_fraction`` (as typed) that holds out one of a cell's ``images``:
    the split takes int(images x fraction), so 1 / images itself, rounded up, not down."""
    return f"{math.ceil(1000 / images) / 1000:g}"


@dataclass(frozen=True)
class CellSplit:
    """The images' cells, the cells trained on and the held-out mask (:func:`split_cells`), and
    the state of the seed's generator past the split's draws, which the training goes on from."""

    assignment: CellAssignment
    selection: TrainingSelection
    heldout: np.ndarray
    rng_state: dict

    def rng(self) -> np.random.Generator:
        """A generator where the split left the seed's (each call afresh: a split trains alike)."""
        rng = np.random.default_rng()
        rng.bit_generator.state = self.rng_state
        return rng


def split_cells(east, north, zone, letter, config: DnCConfig) -> CellSplit:
    """The split of the images for training (:class:`CellSplit`): the coordinates and
    ``config`` alone decide it, so a build makes it before it extracts, and trains with it.
    InvalidOption says what to change when no cell can be trained or nothing is held out."""
    rng = np.random.default_rng(config.seed)
    assignment = assign_cells(east, north, zone, letter, config.cell_size_m, config.group_side)
    selection = select_training_cells(assignment, config.min_images)
    largest = int(assignment.table.image_count.max())
    if not selection.trained.any():
        # what would train: every cell as full as the fullest, and a held-out share that takes
        # at least one of its images (else the next refusal below)
        fraction = "" if int(largest * config.heldout_fraction) else f" heldout_fraction={held_out_share(largest)}"
        raise InvalidOption(
            f"no cell of {config.cell_size_m:g} m has {config.min_images} images (the fullest has {largest}): "
            f"lower min_images (vloc build --dnc-config min_images={largest}{fraction}), make the cells larger "
            "(cell_size_m) or add images",
            **selection.report(),
        )
    heldout = _split_heldout(assignment.image_cell, config.heldout_fraction, rng)
    if not (heldout & selection.image_trained).any():
        raise InvalidOption(
            f"heldout_fraction={config.heldout_fraction} holds out no image (the largest cell has {largest} images), "
            f"so the confidence cannot be calibrated: raise heldout_fraction to at least {held_out_share(largest)}",
            heldout_fraction=config.heldout_fraction,
            largest_cell_images=largest,
        )
    return CellSplit(assignment, selection, heldout, rng.bit_generator.state)


def train_dnc(
    descriptors: np.ndarray,
    east,
    north,
    zone,
    letter,
    lat,
    lon,
    config: DnCConfig | None = None,
    describe_heldout=None,
    split: CellSplit | None = None,
) -> DnCModel:
    """Cells, held-out split, one head per group, and the confidence calibration, from the map's
    database descriptors (row i = image i) and coordinates. Deterministic for a given seed.
    ``describe_heldout(rows) -> (drawn, (len(drawn), D))``: pseudo-queries of the held-out
    images ``rows`` (``index_builder.pseudo_queries``) to fit the confidence on, ``drawn[r]``
    the position in ``rows`` of pseudo-query ``r``'s image (a small split is drawn several times,
    and each image's draws weigh as one image); without it the held-out images themselves,
    near-duplicates of their training neighbours (an optimistic fit).
    ``split``: :func:`split_cells` of these coordinates and ``config``, when made already."""
    config = config or DnCConfig()
    started = time.perf_counter()
    x_all = np.ascontiguousarray(descriptors, dtype=np.float32)
    x_all = x_all / np.maximum(np.linalg.norm(x_all, axis=1, keepdims=True), 1e-12)
    split = split or split_cells(east, north, zone, letter, config)
    selection, heldout, rng = split.selection, split.heldout, split.rng()
    table, image_cell = split.assignment.table, split.assignment.image_cell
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
    class_cells, group_weights, group_biases, losses = [], [], [], []
    offsets = [0]
    for g in range(table.n_groups):
        cells_g = np.flatnonzero(selection.trained & (groups == g))
        rows = np.flatnonzero(train_mask & np.isin(image_cell, cells_g))
        label_of_cell = np.full(len(table), -1, dtype=np.int64)
        label_of_cell[cells_g] = np.arange(len(cells_g))
        if len(cells_g):
            w, b, group_losses = _train_group(
                torch.from_numpy(x_all[rows]),
                torch.from_numpy(label_of_cell[image_cell[rows]]),
                len(cells_g),
                config,
                generator,
            )
            group_weights.append(w.numpy())
            group_biases.append(b.numpy() if b is not None else None)
            losses.append(group_losses)
        class_cells.append(cells_g)
        offsets.append(offsets[-1] + len(cells_g))
    train_s = time.perf_counter() - started

    weights = np.ascontiguousarray(np.concatenate(group_weights), dtype=np.float32)
    bias = np.concatenate(group_biases).astype(np.float32) if config.head == "ce" else None
    started = time.perf_counter()
    prototypes = build_prototype_index(weights, bias, config.prototype_index, config.prototype_search)
    index_s = time.perf_counter() - started
    model = DnCModel(
        config=config,
        cells=table,
        class_cell=np.concatenate(class_cells).astype(np.int64),
        group_offsets=np.asarray(offsets, dtype=np.int64),
        weights=weights,
        bias=bias,
        prototypes=prototypes,
    )
    heldout_rows = np.flatnonzero(heldout)
    east, north, lat, lon = (np.asarray(v, dtype=np.float64) for v in (east, north, lat, lon))
    zone, letter = np.asarray(zone), np.asarray(letter)
    prediction = model.predict(x_all[heldout_rows], top_n=20)

    def centre_distances(rows: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Metres from each image of ``rows`` to the centres of its predicted ``cells``."""
        return centre_distances_m(table, cells, east[rows], north[rows], zone[rows], letter[rows], lat[rows], lon[rows])

    distances = centre_distances(heldout_rows, prediction.cells)
    localized = distances[:, 0] <= config.localized_radius_m
    weights = None
    if describe_heldout is not None:
        drawn, queries = describe_heldout(heldout_rows)
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        queries = queries / np.maximum(np.linalg.norm(queries, axis=1, keepdims=True), 1e-12)
        fit_on = model.predict(queries, top_n=1)
        fit_localized = centre_distances(heldout_rows[drawn], fit_on.cells)[:, 0] <= config.localized_radius_m
        weights = 1.0 / np.bincount(drawn)[drawn]
    else:
        fit_on, fit_localized = prediction, localized
    model.calibration = fit_confidence(fit_on.agreement, fit_on.margin, fit_localized, table.n_groups, weights)
    model.report = {
        **selection.report(),
        "train_images": int(train_mask.sum()),
        "heldout_images": len(heldout_rows),
        "confidence_fit_on": "pseudo-queries of the held-out images" if describe_heldout else "the held-out images",
        "confidence_fit_localized": float(fit_localized.mean()) if len(fit_localized) else None,
        "confidence_fit_queries": len(fit_localized),
        "train_seconds": round(train_s, 3),
        "prototype_index_seconds": round(index_s, 3),
        "loss_per_epoch_per_group": losses,
        "heldout_lr": {
            str(n): v for n, v in localization_recall(distances, (1, 5, 10, 20), config.localized_radius_m).items()
        },
        "note": "held-out database images: optimistic for real queries",
    }
    return model
