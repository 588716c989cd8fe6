"""Retrieval restricted to a few geographic cells (thesis ch. 6: D&C top-N cells + retrieval).

The database is a FAISS ``IndexIVFFlat`` whose inverted lists ARE the cells of
:mod:`services.index.cells`: list ``c`` holds the raw descriptors of the images of cell ``c``.
A query is searched with ``search_preassigned`` over the lists of its predicted cells, so FAISS
scans only those images, straight from the lists (no per-query copy of descriptors), in C++ and
in parallel over a batch of queries. Scores are exact inner products (IVF-Flat stores the
vectors uncompressed), so the result equals a brute-force search over the same images.

Why IVF rather than a selector on a flat index: a selector over several cells either scans the
whole index testing membership or loses the BLAS path for batches (REFERENCE: 987 ms vs 56 ms
for 100 queries over 50 cells); inverted lists touch only the rows they hold.

Cells dropped from classifier training (fewer than ``min_images`` images) still own a list, and
every image is in its own cell's list. The classifier never predicts such a cell, so each one is
*attached* to its trained neighbours within ``attach_radius_cells`` (same UTM frame): searching a
trained cell also scans the lists of the untrained cells attached to it. An image whose cell has
no trained neighbour is reachable only by an unrestricted search (a GPS prior naming its cell, or
exhaustive retrieval); :attr:`CellRestrictedIndex.unreachable_images` counts them.

The IVF quantizer holds the mean descriptor of each cell, so ``index.search`` with an ``nprobe``
also works, as a plain IVF over geographic cells (no classifier needed).

Codecs: ``"Flat"`` (default) keeps the raw vectors in the lists: exact, 4 bytes per dimension.
``"PQ<m>"`` keeps m-byte product-quantisation codes instead (the codebooks trained on the map,
not residuals: the lists are geographic, not clusters) and re-scores the best ``rescore`` codes
of the searched cells exactly from the map's float descriptors, memory-mapped from disk as the
FAISS store's compressed indexes do. At 512-d, PQ64 lists hold 72 bytes per image instead of 2056.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import faiss
import numpy as np

from services.common.errors import InvalidInput, InvalidOption
from services.index.cells import CellAssignment
from services.index.store import exact_rescore

DEFAULT_ATTACH_RADIUS_CELLS = 1
DEFAULT_RESCORE = 100  # PQ codes re-scored exactly per query
PQ_TRAINING_IMAGES = 256 * 39  # FAISS's minimum for 8-bit codebooks (39 points per centroid)
PQ_TRAINING_SAMPLE = 256 * 256  # FAISS's k-means uses at most 256 points per centroid


def check_cell_lists_trainable(codec: str, images: int) -> None:
    if codec != "Flat" and images < PQ_TRAINING_IMAGES:
        raise InvalidOption(
            f"{codec} cell lists need at least {PQ_TRAINING_IMAGES:,} images to train their "
            f"codebooks; this map has {images:,}: keep the Flat lists"
        )


def _codec_index(codec: str, quantizer: faiss.Index, dim: int, n_cells: int) -> faiss.IndexIVF:
    if codec == "Flat":
        return faiss.IndexIVFFlat(quantizer, dim, n_cells, faiss.METRIC_INNER_PRODUCT)
    match = re.fullmatch(r"PQ(\d+)", codec)
    if not match or dim % int(match[1]):
        raise InvalidOption(f"cell-list codec must be 'Flat' or 'PQ<m>' with m dividing {dim}, got {codec!r}")
    index = faiss.IndexIVFPQ(quantizer, dim, n_cells, int(match[1]), 8, faiss.METRIC_INNER_PRODUCT)
    index.by_residual = False  # codes of the vectors themselves: a cell is not a cluster to subtract
    return index


def _cell_means(descriptors: np.ndarray, image_cell: np.ndarray, n_cells: int, chunk: int = 2048) -> np.ndarray:
    """Normalised mean descriptor per cell. ``np.add.at`` over the flattened sums, a chunk of rows
    at a time (copies one chunk, not the map; adds in row order in float32, as the torch
    ``index_add_`` this replaced did): 0.3 s per 200k 512-d images on two cores."""
    dim = descriptors.shape[1]
    sums = np.zeros(n_cells * dim, dtype=np.float32)
    columns = np.arange(dim, dtype=np.int64)
    for start in range(0, len(descriptors), chunk):
        rows = slice(start, start + chunk)
        np.add.at(sums, (image_cell[rows, None] * dim + columns).ravel(), descriptors[rows].ravel())
    sums = sums.reshape(n_cells, dim)
    return sums / np.maximum(np.linalg.norm(sums, axis=1, keepdims=True), 1e-12)


def attachment_lists(
    assignment: CellAssignment, trained: np.ndarray, radius_cells: int = DEFAULT_ATTACH_RADIUS_CELLS
) -> tuple[np.ndarray, np.ndarray]:
    """For each cell, the cells to scan when it is predicted: itself, plus (for a trained cell)
    the untrained cells within ``radius_cells`` on either axis in the same UTM frame.

    Returned as CSR: the lists of cell ``c`` are ``members[offsets[c]:offsets[c + 1]]``."""
    table = assignment.table
    n_cells = len(table)
    trained = np.asarray(trained, dtype=bool)
    owners, attached = [np.arange(n_cells)], [np.arange(n_cells)]
    untrained_ids = np.flatnonzero(~trained)
    for dx in range(-radius_cells, radius_cells + 1):
        for dy in range(-radius_cells, radius_cells + 1):
            if (dx, dy) == (0, 0) or len(untrained_ids) == 0:
                continue
            neighbour = table.ids_of(
                table.zone[untrained_ids],
                table.northern[untrained_ids],
                table.cx[untrained_ids] + dx,
                table.cy[untrained_ids] + dy,
            )
            ok = neighbour >= 0
            ok[ok] = trained[neighbour[ok]]
            owners.append(neighbour[ok])
            attached.append(untrained_ids[ok])
    owners_all, attached_all = np.concatenate(owners), np.concatenate(attached)
    order = np.lexsort((attached_all, owners_all))
    owners_all, members = owners_all[order], attached_all[order]
    offsets = np.zeros(n_cells + 1, dtype=np.int64)
    np.cumsum(np.bincount(owners_all, minlength=n_cells), out=offsets[1:])
    return offsets, members.astype(np.int64)


@dataclass
class CellRestrictedIndex:
    index: faiss.IndexIVF  # IVF-Flat, or IVF-PQ (then ``descriptors`` re-score its shortlist)
    attach_offsets: np.ndarray  # (C+1,) CSR offsets into attach_members
    attach_members: np.ndarray  # cells scanned when a cell is predicted
    unreachable_images: int  # images in untrained cells with no trained neighbour
    codec: str = "Flat"
    rescore: int = 0  # PQ: codes re-scored exactly per query
    descriptors: np.ndarray | None = None  # PQ: the map's float descriptors (memory-mapped)

    @classmethod
    def build(
        cls,
        descriptors: np.ndarray,
        assignment: CellAssignment,
        trained: np.ndarray | None = None,
        attach_radius_cells: int = DEFAULT_ATTACH_RADIUS_CELLS,
        codec: str = "Flat",
        rescore: int = DEFAULT_RESCORE,
        seed: int = 0,
    ) -> CellRestrictedIndex:
        """``descriptors[i]`` is database image i (its FAISS id is i), L2-normalised float32.
        ``trained`` marks the cells a classifier predicts (all cells when None)."""
        descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
        image_cell = np.ascontiguousarray(assignment.image_cell, dtype=np.int64)
        if descriptors.ndim != 2 or len(descriptors) != len(image_cell):
            raise InvalidInput(f"need one descriptor row per image: {descriptors.shape} vs {len(image_cell)} images")
        n_cells = len(assignment.table)
        trained = np.ones(n_cells, bool) if trained is None else np.asarray(trained, dtype=bool)
        dim = descriptors.shape[1]
        quantizer = faiss.IndexFlatIP(dim)
        quantizer.add(_cell_means(descriptors, image_cell, n_cells))
        index = _codec_index(codec, quantizer, dim, n_cells)
        index.own_fields = True
        quantizer.this.disown()  # the IVF index frees it
        if codec != "Flat":
            check_cell_lists_trainable(codec, len(descriptors))
            rng = np.random.default_rng(seed)
            sample = rng.choice(len(descriptors), min(len(descriptors), PQ_TRAINING_SAMPLE), replace=False)
            index.pq.train(descriptors[np.sort(sample)])
        index.is_trained = True  # the lists are given by geography, not learned
        image_ids = np.arange(len(descriptors), dtype=np.int64)  # named: swig_ptr does not keep it alive
        index.add_core(
            len(descriptors), faiss.swig_ptr(descriptors), faiss.swig_ptr(image_ids), faiss.swig_ptr(image_cell)
        )
        offsets, members = attachment_lists(assignment, trained, attach_radius_cells)
        reachable_cells = np.zeros(n_cells, bool)
        reachable_cells[members[np.repeat(trained, np.diff(offsets))]] = True
        unreachable = int(assignment.table.image_count[~reachable_cells].sum())
        return cls(
            index,
            offsets,
            members,
            unreachable,
            codec,
            0 if codec == "Flat" else max(rescore, 1),
            None if codec == "Flat" else descriptors,
        )

    @property
    def ntotal(self) -> int:
        return int(self.index.ntotal)

    def lists_for(self, cells: np.ndarray) -> np.ndarray:
        """Inverted lists to scan for each query's predicted cells, deduplicated (a list scanned
        twice would return its images twice), padded with -1 (FAISS skips negative lists)."""
        cells = np.atleast_2d(np.asarray(cells, dtype=np.int64))
        per_query = []
        for row in cells:
            row = row[row >= 0]
            if (row >= len(self.attach_offsets) - 1).any():
                raise InvalidInput(
                    f"cell id {int(row.max())} is not in this map ({len(self.attach_offsets) - 1} cells)"
                )
            starts, stops = self.attach_offsets[row], self.attach_offsets[row + 1]
            spans = [self.attach_members[a:b] for a, b in zip(starts, stops)]
            per_query.append(np.unique(np.concatenate(spans)) if spans else np.empty(0, np.int64))
        width = max(1, max(len(lists) for lists in per_query))
        out = np.full((len(per_query), width), -1, dtype=np.int64)
        for i, lists in enumerate(per_query):
            out[i, : len(lists)] = lists
        return out

    def search(self, queries: np.ndarray, cells: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-``k`` database images (inner product) among the images of ``cells[q]`` (and their
        attached cells) for each query ``q``. ``cells`` is (n_queries, n_cells), -1 padded.
        Returns (scores, ids), (n_queries, k); missing results are id -1, score -inf. Scores are
        exact for either codec (PQ: the best ``rescore`` codes are re-scored)."""
        queries = np.ascontiguousarray(np.atleast_2d(queries), dtype=np.float32)
        lists = self.lists_for(cells)
        if len(lists) != len(queries):
            raise InvalidInput(f"{len(queries)} queries but cells for {len(lists)}")
        shortlist = max(k, self.rescore)
        scores = np.empty((len(queries), shortlist), dtype=np.float32)
        ids = np.empty((len(queries), shortlist), dtype=np.int64)
        coarse = np.zeros(lists.shape, dtype=np.float32)  # unused: the codes are not residuals
        # per-call parameters instead of index.nprobe: safe when threads search concurrently
        params = faiss.SearchParametersIVF(nprobe=lists.shape[1])
        self.index.search_preassigned_c(
            len(queries),
            faiss.swig_ptr(queries),
            shortlist,
            faiss.swig_ptr(lists),
            faiss.swig_ptr(coarse),
            faiss.swig_ptr(scores),
            faiss.swig_ptr(ids),
            False,
            params,
        )
        if self.rescore:
            ids, scores = exact_rescore(self.descriptors, queries, ids, k)
        return scores, ids

    def memory_bytes(self) -> int:
        """Bytes held in RAM: codes (raw vectors for Flat) and ids in the lists, quantizer,
        attachment lists. PQ's float descriptors for the re-score stay memory-mapped on disk."""
        lists_bytes = self.ntotal * (self.index.code_size + 8)
        return int(
            lists_bytes + self.index.nlist * self.index.d * 4 + self.attach_offsets.nbytes + self.attach_members.nbytes
        )

    def to_arrays(self, prefix: str = "restricted_") -> dict[str, np.ndarray]:
        return {
            prefix + "faiss": faiss.serialize_index(self.index),
            prefix + "attach_offsets": self.attach_offsets,
            prefix + "attach_members": self.attach_members,
            prefix + "unreachable_images": np.array(self.unreachable_images, dtype=np.int64),
            prefix + "codec": np.array(self.codec),
            prefix + "rescore": np.array(self.rescore, dtype=np.int64),
        }

    @classmethod
    def from_arrays(
        cls, arrays, prefix: str = "restricted_", descriptors: np.ndarray | None = None
    ) -> CellRestrictedIndex:
        """``descriptors`` (the map's float descriptors) are needed by PQ-coded lists only."""
        index = faiss.deserialize_index(np.asarray(arrays[prefix + "faiss"]))
        codec = str(arrays[prefix + "codec"]) if prefix + "codec" in arrays else "Flat"  # maps before codecs
        if codec != "Flat" and descriptors is None:
            raise InvalidInput(f"{codec}-coded cell lists re-score from the map's descriptors: pass them")
        return cls(
            index,
            np.asarray(arrays[prefix + "attach_offsets"]),
            np.asarray(arrays[prefix + "attach_members"]),
            int(arrays[prefix + "unreachable_images"]),
            codec,
            int(arrays[prefix + "rescore"]) if codec != "Flat" else 0,
            None if codec == "Flat" else descriptors,
        )
