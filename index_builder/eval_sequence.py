"""``vloc eval --sequence``: recall@N of sequence methods over windows of L frames (thesis ch. 4).

A query window is the L frames of the query traversal ending at frame q (what a robot has seen);
a database window is L consecutive frames of one database run (:mod:`services.common.sequences`).
The thesis's positive rule: a database window is right if any of its frames lies within the
threshold (25 m) of any of the query window's frames. R@N: a right window among the top N.

Per-frame front ends:

* ``cnn``: the map's own global descriptor (database vectors from the map, queries extracted
  with the map's extractor, exactly as the server does);
* ``pixels``: SeqSLAM's front end, the frame shrunk to 64 x 32 grey and patch-normalised;
* ``cnn-local``: the map's CNN feature map at level ``s16`` (the local features of SeqVLAD).

Methods (:mod:`services.sequence.methods`): late fusion (concatenated frame descriptors),
SeqSLAM (straight-path search over the contrast-enhanced difference matrix), SeqVLAD-style
(one VLAD over all L frames' local features, codebook fitted on the map's own features). Each is
run with the query frames in order, reversed, and shuffled (one fixed permutation, seed 0).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from services.common.datasets import load_dataset
from services.common.errors import InvalidOption
from services.common.geo import distances_m
from services.common.images import read_image_file
from services.common.manifest import DEFAULT_RADIUS_M
from services.common.mapstore import MapArtifact
from services.common.sequences import DatabaseRuns, database_runs
from services.descriptor.preprocessing import Preprocess
from services.descriptor.service import extractor_for, model_for
from services.sequence.methods import (
    INVALID,
    SEQSLAM_VELOCITIES,
    SeqVLAD,
    late_fusion,
    normalise_similarity,
    patch_normalise,
    seqslam,
)

log = logging.getLogger("vloc.eval")
DEFAULT_LENGTHS = (1, 3, 5, 10)
MAX_LENGTH = 50
NS = (1, 5, 10)
ORDERS = ("forward", "reversed", "shuffled")
PIXELS_SIZE = (64, 32)  # width, height: SeqSLAM's
VLAD_WORDS = 64  # SeqVLAD's (NetVLAD with 64 clusters)
# PCA-whitening is fitted on the database's single-frame VLADs, so it needs many more frames
# than dimensions: 256 on the corridor's 111 frames amplified noise (L = 3 R@1 13.8), 64 did not
VLAD_WHITEN_DIM = 64
LOCAL_LEVEL = "s16"
# the local features' input size: s16 of a 256 x 192 frame is 16 x 12 = 192 features (more
# costs seconds per frame on a shared 2-core CPU and the codebook sees plenty either way)
LOCAL_PREPROCESS = Preprocess("shorter_side", 192)


@dataclass
class Frames:
    """One traversal's per-frame evidence, in travel order."""

    cnn: np.ndarray  # (F, D) unit vectors
    pixels: np.ndarray  # (F, 64*32/...) patch-normalised
    local: list[np.ndarray]  # F arrays (n_i, C) of unit local features


def query_order(name: str, length: int, seed: int = 0) -> np.ndarray:
    if name == "forward":
        return np.arange(length)
    if name == "reversed":
        return np.arange(length)[::-1].copy()
    if name == "shuffled":
        return np.random.default_rng(seed).permutation(length)
    raise InvalidOption(f"unknown frame order '{name}'; choose from {ORDERS}")


def pixel_frontend(rgb: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return patch_normalise(cv2.resize(gray, PIXELS_SIZE, interpolation=cv2.INTER_AREA))


@torch.inference_mode()
def local_features(model, preprocess, rgb: np.ndarray, level: str = LOCAL_LEVEL) -> np.ndarray:
    """The CNN feature map at ``level`` as (h*w, C) unit rows (the dense local features that
    NetVLAD/SeqVLAD aggregate)."""
    fmap = model.backbone.forward_levels(preprocess(rgb)[None], [level])[level][0]
    feats = fmap.flatten(1).T.float().numpy()
    return feats / np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-12)


def frames_of(paths: list[Path], artifact: MapArtifact, database: bool, progress: bool, what: str) -> Frames:
    extractor = extractor_for(artifact)
    model = model_for(artifact)  # the PyTorch network itself: its feature maps, whatever runs the descriptor
    cnn, pixels, local = [], [], []
    for path in tqdm(paths, desc=f"{what} frames", disable=not progress, unit="img"):
        rgb = read_image_file(path)
        if not database:
            cnn.append(extractor.extract(rgb))
        pixels.append(pixel_frontend(rgb))
        local.append(local_features(model, LOCAL_PREPROCESS, rgb))
    return Frames(np.stack(cnn) if cnn else np.zeros((0, extractor.dim), np.float32), np.stack(pixels), local)


def window_positives(frame_positive: np.ndarray, length: int) -> np.ndarray:
    """(P, Q) booleans: any frame of the database window ending at p is a positive of any
    frame of the query window ending at q (windows clipped at the matrix's start)."""
    cum = np.zeros((frame_positive.shape[0] + 1, frame_positive.shape[1] + 1), dtype=np.int64)
    cum[1:, 1:] = np.cumsum(np.cumsum(frame_positive, axis=0), axis=1)
    p_hi, q_hi = np.arange(1, cum.shape[0]), np.arange(1, cum.shape[1])
    p_lo, q_lo = np.maximum(p_hi - length, 0), np.maximum(q_hi - length, 0)
    total = cum[p_hi][:, q_hi] - cum[p_lo][:, q_hi] - cum[p_hi][:, q_lo] + cum[p_lo][:, q_lo]
    return total > 0


def recalls(scores: np.ndarray, positives: np.ndarray, evaluated: np.ndarray) -> tuple[dict, np.ndarray]:
    """R@N over the evaluated query windows (columns) and the top-1 database position of each."""
    cols = np.flatnonzero(evaluated)
    s = scores[:, cols]
    top = np.argsort(-s, axis=0, kind="stable")[: max(NS)]
    ranked_valid = np.take_along_axis(s, top, axis=0) > INVALID
    hits = np.take_along_axis(positives[:, cols], top, axis=0) & ranked_valid
    out = {f"R@{n}": round(float(100.0 * hits[:n].any(axis=0).mean()), 1) if len(cols) else 0.0 for n in NS}
    return out, top[0]


def evaluate_sequences(
    artifact: MapArtifact,
    queries_source: Path,
    lengths=DEFAULT_LENGTHS,
    threshold_m: float = DEFAULT_RADIUS_M,
    out_dir: Path | None = None,
    database_source: Path | None = None,
    progress: bool = True,
) -> dict:
    """Every method's R@1/5/10 at every L, each with the query frames forward, reversed and
    shuffled. The database's pixel and local-feature front ends are read from its images
    (``database_source``, default the folder the map was built from)."""
    lengths = sorted({int(x) for x in lengths})
    if not lengths or lengths[0] < 1 or lengths[-1] > MAX_LENGTH:
        raise InvalidOption(f"sequence lengths must lie in 1..{MAX_LENGTH}, got {lengths}")
    start = time.perf_counter()
    db_runs = runs_of(artifact)
    queries = load_dataset(queries_source)
    q_runs = database_runs(queries.records)
    q_records = [queries.records[i] for i in q_runs.order]
    table = artifact.images
    db_root = Path(database_source or artifact.manifest.source.get("path", ""))
    db_paths = [db_root / table.path[i] for i in db_runs.order]
    if not db_paths[0].is_file():  # the build's path was relative to where it ran
        raise InvalidOption(f"the map's database images are not under {db_root}; pass --database DIR")

    db = frames_of(db_paths, artifact, database=True, progress=progress, what="database")
    db.cnn = artifact.descriptors()[db_runs.order]
    qf = frames_of(
        [queries.root / r.path for r in q_records], artifact, database=False, progress=progress, what="query"
    )
    whitened = SeqVLAD.fit(db.local, VLAD_WORDS, VLAD_WHITEN_DIM)
    vlad = SeqVLAD(whitened.centroids)  # the same codebook, unwhitened
    db_sums, q_sums = vlad.residual_sums(db.local), vlad.residual_sums(qf.local)

    frame_positive = np.stack(
        [
            distances_m(
                q.lat, q.lon, q.east, q.north, q.zone, table.lat, table.lon, table.east, table.north, table.zone
            )[db_runs.order]
            <= threshold_m
            for q in q_records
        ],
        axis=1,
    )  # (P, Q)
    cnn_sim = db.cnn @ qf.cnn.T
    px_unit = _unit(db.pixels) @ _unit(qf.pixels).T
    px_diff = sad_matrix(db.pixels, qf.pixels)
    cnn_norm, px_norm = normalise_similarity(cnn_sim), normalise_similarity(px_unit)
    methods = {
        "late fusion (cnn)": lambda n, o: late_fusion(cnn_sim, n, db_runs.window_valid(n), o),
        "late fusion (pixels)": lambda n, o: late_fusion(px_unit, n, db_runs.window_valid(n), o),
        "normalised fusion (cnn)": lambda n, o: late_fusion(cnn_norm, n, db_runs.window_valid(n), o),
        "normalised fusion (pixels)": lambda n, o: late_fusion(px_norm, n, db_runs.window_valid(n), o),
        "seqslam (pixels)": lambda n, o: seqslam(px_diff, n, _slam_valid(db_runs, n), query_order=o),
        "seqslam (cnn)": lambda n, o: seqslam(1.0 - cnn_sim, n, _slam_valid(db_runs, n), query_order=o),
        "seqvlad (cnn s16)": lambda n, o: _seqvlad_scores(vlad, db_sums, q_sums, n, db_runs),
        f"seqvlad whitened {VLAD_WHITEN_DIM} (cnn s16)": lambda n, o: _seqvlad_scores(
            whitened, db_sums, q_sums, n, db_runs
        ),
    }
    # one VLAD over the set of a window's local features: the frames' order cannot enter
    order_free = {name for name in methods if name.startswith("seqvlad")}
    tables: dict[str, dict] = {}
    paths: dict[str, np.ndarray] = {}
    for name, method in methods.items():
        tables[name] = {}
        for n in lengths:
            evaluated = q_runs.window_valid(n)
            positives = window_positives(frame_positive, n)
            row = {}
            for order in ORDERS:
                if name in order_free and order != "forward":
                    row[order] = row["forward"]  # the same descriptors (tests/test_sequence_methods.py)
                    continue
                scores = method(n, query_order(order, n))
                row[order], top1 = recalls(scores, positives, evaluated)
                if order == "forward" and n == 5:
                    paths[name] = np.full(len(q_records), -1)
                    paths[name][evaluated] = top1
            row["queries"] = int(evaluated.sum())
            tables[name][str(n)] = row
    report = {
        "map": {"name": artifact.name, "version": artifact.version},
        "queries": str(queries_source),
        "database_runs": {"runs": db_runs.runs, "source": db_runs.source, "step_m": db_runs.step_m},
        "query_runs": {"runs": q_runs.runs, "source": q_runs.source},
        "threshold_m": threshold_m,
        "lengths": lengths,
        "positive_rule": "a database window is right if any of its frames lies within the threshold of any query frame",
        "frontends": {
            "cnn": f"{artifact.manifest.model.name}, {artifact.manifest.descriptor.preprocessing}",
            "pixels": f"grey {PIXELS_SIZE[0]}x{PIXELS_SIZE[1]}, patch-normalised 8x8",
            "cnn-local": f"{LOCAL_LEVEL} feature map at {LOCAL_PREPROCESS}, VLAD {VLAD_WORDS} words (optionally PCA-whitened to {VLAD_WHITEN_DIM})",
        },
        "methods": tables,
        "seconds": round(time.perf_counter() - start, 1),
    }
    if out_dir:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        best = max((m for m in tables if "5" in tables[m]), key=lambda m: tables[m]["5"]["forward"]["R@1"])
        n = 5 if 5 in lengths else lengths[-1]
        plot_sequence_matrix(
            methods[best](n, query_order("forward", n)),
            paths.get(best),
            frame_positive,
            best,
            n,
            out_dir / "sequence.png",
        )
        save_json(report, out_dir / "sequence.json")
        report["files"] = {"json": str(out_dir / "sequence.json"), "png": str(out_dir / "sequence.png")}
    return report


@torch.inference_mode()
def sad_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SeqSLAM's (P, Q) mean absolute difference of frames (by torch's cdist: the numpy broadcast takes minutes on Nordland's 1800 x 1800)."""
    return (torch.cdist(torch.from_numpy(a)[None], torch.from_numpy(b)[None], p=1)[0] / a.shape[1]).numpy()


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def _slam_valid(runs: DatabaseRuns, length: int) -> np.ndarray:
    """SeqSLAM's fastest path spans more database frames than L: its whole span in one run."""
    span = int(round(max(SEQSLAM_VELOCITIES) * (length - 1))) + 1
    return runs.window_valid(span)


def _seqvlad_scores(vlad: SeqVLAD, db_sums, q_sums, length: int, runs: DatabaseRuns) -> np.ndarray:
    """Order does not enter: one VLAD over the set of the window's local features."""
    db_desc = vlad.window_descriptors(db_sums, length)
    q_desc = vlad.window_descriptors(q_sums, length)
    scores = np.nan_to_num(db_desc, nan=0.0) @ np.nan_to_num(q_desc, nan=0.0).T
    scores[~runs.window_valid(length)] = INVALID
    scores[:, : length - 1] = INVALID
    return scores


def format_sequence_table(report: dict) -> str:
    lines = [
        f"sequence R@1/5/10 (%), {report['threshold_m']:g} m rule, windows of L frames: forward | reversed | shuffled"
    ]
    for name, rows in report["methods"].items():
        for n, row in rows.items():
            cells = " | ".join("/".join(f"{row[o][f'R@{k}']:.1f}" for k in NS) for o in ORDERS)
            lines.append(f"  {name:<22} L={n:<3} {cells}   ({row['queries']} query windows)")
    return "\n".join(lines)


def runs_of(artifact: MapArtifact) -> DatabaseRuns:
    section = artifact.manifest.sequences
    if section is None:
        raise InvalidOption(
            f"map {artifact.name}/{artifact.version} has no database sequences (built before they existed); "
            "rebuild it with vloc build"
        )
    return DatabaseRuns.load(artifact.path(section.RUNS_FILE))


def save_json(report: dict, path: Path) -> None:
    path.write_text(json.dumps(report, indent=1, allow_nan=False))


def plot_sequence_matrix(scores, found, frame_positive, method: str, length: int, path: Path) -> None:
    """The (database position x query frame) score matrix of ``method`` at L = ``length``, the
    ground truth's positives outlined and each query window's top-1 database window marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = np.where(scores > INVALID, scores, np.nan)
    fig, ax = plt.subplots(figsize=(7, 6))
    im = ax.imshow(shown, aspect="auto", cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=ax, label="window score")
    ax.contour(frame_positive.astype(float), levels=[0.5], colors="white", linewidths=0.6)
    if found is not None:
        q = np.flatnonzero(found >= 0)
        ax.scatter(q, found[q], s=3, c="red", label="top-1 window (found path)")
        ax.legend(loc="upper left", fontsize=7)
    ax.set_xlabel("query frame (window end)")
    ax.set_ylabel("database position (window end, travel order)")
    ax.set_title(f"{method}, L = {length} (white: within the threshold)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
