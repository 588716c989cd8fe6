"""Sequence descriptors and sequence matching over windows of L frames (thesis ch. 4).

Everything works in *position* space: the database's frames in travel order
(:class:`services.common.sequences.DatabaseRuns`), the query stream's frames in the order they
came. A window is named by the position of its last frame, as a robot knows only the frames it
has seen.

* **Late fusion** (``late_fusion``): the L frame descriptors concatenated, compared with a
  database window's concatenation. With unit frame descriptors the cosine of the two
  concatenations is the mean of the L aligned frame cosines, so it is computed from the frame
  similarity matrix without materialising any window vector (``tests/test_sequence_methods.py``
  checks it against FAISS over the concatenations).
* **SeqSLAM** (``seqslam``): Milford's search for straight trajectories in the frame difference
  matrix after local contrast enhancement, over a range of velocities.
* **SeqVLAD-style** (``SeqVLAD``): one VLAD over the local features of all L frames at once, so
  its size does not depend on L and the order of the frames does not matter; the codebook is
  fitted on the map's own features (no labels), then optional PCA-whitening.

A query window's frames can be taken reversed or shuffled (``query_order``), the robustness
test of the thesis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

INVALID = -np.inf  # the score of a window that does not exist (too close to a run's start)
SEQSLAM_VELOCITIES = (0.8, 0.9, 1.0, 1.1, 1.2)  # database frames per query frame (OpenSeqSLAM)
SEQSLAM_CONTRAST_WINDOW = 10  # rows of the local contrast enhancement (OpenSeqSLAM's R_window)


def _path_sum(matrix: np.ndarray, length: int, velocity: float, query_order: np.ndarray) -> np.ndarray:
    """``out[p, q]`` = mean over t of ``matrix[p - round(velocity * (L-1-t)), q - (L-1-order[t])]``:
    the straight path of the window whose last frames are database position ``p`` and query
    ``q``; NaN where the path leaves the matrix."""
    positions, queries = matrix.shape
    out = np.zeros(matrix.shape, dtype=np.float64)
    for t in range(length):
        back_db = int(round(velocity * (length - 1 - t)))
        back_q = length - 1 - int(query_order[t])
        shifted = np.full(matrix.shape, np.nan)
        if back_db < positions and back_q < queries:
            shifted[back_db:, back_q:] = matrix[: positions - back_db, : queries - back_q]
        out += shifted  # NaN where the path leaves the matrix
    return out / length


def window_scores(
    frame_similarity: np.ndarray,
    length: int,
    db_valid: np.ndarray,
    velocities=(1.0,),
    query_order: np.ndarray | None = None,
) -> np.ndarray:
    """(P, Q) similarity of the database window ending at position ``p`` with the query window
    ending at ``q``: the best straight path over ``velocities``; :data:`INVALID` where either
    window does not exist. ``frame_similarity`` is (P, Q) in position order; ``db_valid``
    (from ``DatabaseRuns.window_valid``) marks windows that stay inside one run, for the
    slowest velocity's span (a faster path reaches further back and is masked by NaN)."""
    order = np.arange(length) if query_order is None else np.asarray(query_order)
    best = np.full(frame_similarity.shape, -np.inf)
    for v in velocities:
        best = np.fmax(best, _path_sum(frame_similarity, length, v, order))
    best[~db_valid] = INVALID
    best[:, : length - 1] = INVALID
    return np.where(np.isnan(best), INVALID, best)


def late_fusion(frame_similarity: np.ndarray, length: int, db_valid: np.ndarray, query_order=None) -> np.ndarray:
    """Cosine of the concatenated (unit) frame descriptors: aligned frames, velocity 1."""
    return window_scores(frame_similarity, length, db_valid, (1.0,), query_order)


def contrast_enhance(difference: np.ndarray, window: int = SEQSLAM_CONTRAST_WINDOW) -> np.ndarray:
    """SeqSLAM's local contrast enhancement: each entry of the (P, Q) difference matrix
    standardised by the mean and deviation of its column's ``window`` neighbouring rows."""
    difference = np.asarray(difference, dtype=np.float64)  # float32 sums of squares cancel badly
    positions = difference.shape[0]
    half = window // 2
    cum = np.vstack([np.zeros((1, difference.shape[1])), np.cumsum(difference, axis=0)])
    cum2 = np.vstack([np.zeros((1, difference.shape[1])), np.cumsum(difference**2, axis=0)])
    lo = np.clip(np.arange(positions) - half, 0, positions)
    hi = np.clip(np.arange(positions) + half + 1, 0, positions)
    count = (hi - lo)[:, None]
    mean = (cum[hi] - cum[lo]) / count
    var = np.maximum((cum2[hi] - cum2[lo]) / count - mean**2, 0.0)
    return (difference - mean) / np.sqrt(var + 1e-12)


def normalise_similarity(similarity: np.ndarray, warmup: int = 10) -> np.ndarray:
    """A (P, Q) similarity matrix made comparable across frames, causally (query ``q`` uses
    queries ``<= q`` only, as a stream would): each query column standardised over the database;
    then each database row by its running mean and deviation over the queries seen so far (from
    the ``warmup``-th on), which silences database frames that resemble every query (tunnels,
    snow-blank fields); then SeqSLAM's local contrast enhancement along the database added."""
    s = np.asarray(similarity, dtype=np.float64)
    s = (s - s.mean(axis=0, keepdims=True)) / np.maximum(s.std(axis=0, keepdims=True), 1e-12)
    seen = np.arange(1, s.shape[1] + 1)
    mean = np.cumsum(s, axis=1) / seen
    std = np.sqrt(np.maximum(np.cumsum(s**2, axis=1) / seen - mean**2, 1e-12))
    rows = np.where(seen >= warmup, (s - mean) / std, s)
    return rows - contrast_enhance(-rows)


def seqslam(
    difference: np.ndarray,
    length: int,
    db_valid: np.ndarray,
    velocities=SEQSLAM_VELOCITIES,
    query_order=None,
    contrast_window: int = SEQSLAM_CONTRAST_WINDOW,
) -> np.ndarray:
    """SeqSLAM over a (P, Q) frame *difference* matrix: the negated mean enhanced difference
    of the best straight path, so higher is better like the other methods."""
    enhanced = contrast_enhance(difference, contrast_window)
    return window_scores(-enhanced, length, db_valid, velocities, query_order)


def patch_normalise(gray: np.ndarray, patch: int = 8) -> np.ndarray:
    """SeqSLAM's front end: every ``patch`` x ``patch`` block of a small grey image standardised
    to zero mean and unit deviation, flattened (a flat block becomes zeros)."""
    h, w = gray.shape
    blocks = gray[: h - h % patch, : w - w % patch].astype(np.float64)
    blocks = blocks.reshape(h // patch, patch, w // patch, patch).transpose(0, 2, 1, 3)
    mean = blocks.mean(axis=(2, 3), keepdims=True)
    std = blocks.std(axis=(2, 3), keepdims=True)
    return ((blocks - mean) / np.where(std > 1e-6, std, np.inf)).ravel().astype(np.float32)


def kmeans(x: np.ndarray, k: int, iterations: int = 20, seed: int = 0) -> np.ndarray:
    """Lloyd's k-means (k-means++ seeding) on rows of ``x``: the (k, D) centroids."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x, dtype=np.float32)
    if len(x) < k:
        raise ValueError(f"a codebook of {k} words needs at least {k} local features, got {len(x)}")
    centroids = [x[rng.integers(len(x))]]
    d2 = ((x - centroids[0]) ** 2).sum(axis=1)
    for _ in range(1, k):
        centroids.append(x[rng.choice(len(x), p=d2 / d2.sum()) if d2.sum() > 0 else rng.integers(len(x))])
        d2 = np.minimum(d2, ((x - centroids[-1]) ** 2).sum(axis=1))
    c = np.stack(centroids)
    for _ in range(iterations):
        assign = _nearest(x, c)
        for j in range(k):
            members = x[assign == j]
            if len(members):
                c[j] = members.mean(axis=0)
    return c


def _nearest(x: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    d2 = (x**2).sum(axis=1)[:, None] - 2 * x @ centroids.T + (centroids**2).sum(axis=1)[None, :]
    return d2.argmin(axis=1)


@dataclass
class SeqVLAD:
    """VLAD with a fitted codebook; residual sums are additive over frames, so a window's
    descriptor is the normalised sum of its frames' (:meth:`window_descriptors`)."""

    centroids: np.ndarray  # (K, C)
    pca_mean: np.ndarray | None = None
    pca_components: np.ndarray | None = None  # (d, K*C), whitened rows

    @classmethod
    def fit(cls, local_features: list[np.ndarray], words: int = 64, whiten_dim: int | None = None) -> SeqVLAD:
        """Codebook on the map's own local features (every frame's (n_i, C)), then optionally
        PCA-whitening fitted on the database's single-frame VLADs."""
        model = cls(kmeans(np.concatenate(local_features), words))
        if whiten_dim:
            vlads = model.normalise(model.residual_sums(local_features))
            vlads = vlads.astype(np.float64)
            mean = vlads.mean(axis=0)
            _, singular, vt = np.linalg.svd(vlads - mean, full_matrices=False)
            dim = min(whiten_dim, len(singular))
            eigen = singular[:dim] ** 2 / max(1, len(vlads) - 1)
            model.pca_mean = mean.astype(np.float32)
            model.pca_components = (vt[:dim] / np.sqrt(eigen + 1e-9)[:, None]).astype(np.float32)
        return model

    def residual_sums(self, local_features: list[np.ndarray]) -> np.ndarray:
        """(F, K*C) un-normalised VLAD of each frame: per word, the sum of its features' residuals."""
        k, c = self.centroids.shape
        out = np.zeros((len(local_features), k, c), dtype=np.float32)
        for i, feats in enumerate(local_features):
            assign = _nearest(feats, self.centroids)
            np.add.at(out[i], assign, feats - self.centroids[assign])
        return out.reshape(len(local_features), k * c)

    def normalise(self, sums: np.ndarray) -> np.ndarray:
        """Intra-normalisation (per word), then L2; PCA-whitening and L2 again when fitted."""
        k, c = self.centroids.shape
        v = sums.reshape(len(sums), k, c)
        v = v / np.maximum(np.linalg.norm(v, axis=2, keepdims=True), 1e-12)
        v = v.reshape(len(sums), k * c)
        v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        if self.pca_components is not None:
            v = (v - self.pca_mean) @ self.pca_components.T
            v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        return v.astype(np.float32)

    def window_descriptors(self, frame_sums: np.ndarray, length: int) -> np.ndarray:
        """(F, D) descriptor of the window of ``length`` frames ending at each frame (rows
        before the first full window are NaN): VLAD over all their local features at once."""
        cum = np.vstack([np.zeros((1, frame_sums.shape[1]), dtype=np.float64), np.cumsum(frame_sums, axis=0)])
        sums = cum[length:] - cum[:-length]
        out = np.full((len(frame_sums), self.normalise(sums[:1]).shape[1]), np.nan, dtype=np.float32)
        out[length - 1 :] = self.normalise(sums)
        return out
