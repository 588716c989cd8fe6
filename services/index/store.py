"""The FAISS store: an index built from an index-factory string over unit-norm descriptors,
searched by inner product (= cosine similarity).

``Flat`` (exact) is the default. Compressed or approximate indexes (``IVF...,PQ...``, ``HNSW32``,
``...SQ8``) lose recall@1 (REFERENCE.md: IVF-PQ 45.4 -> 41.4 on R-SF), so their shortlist of
``rescore`` candidates is re-scored exactly against the stored float descriptors.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

log = logging.getLogger("vloc.index")

DEFAULT_FACTORY = "Flat"


def is_exact(factory: str) -> bool:
    return factory.strip() in ("Flat", "IDMap,Flat")


@dataclass
class SearchResult:
    ids: np.ndarray  # (B, k) int64, -1 where fewer than k exist
    similarities: np.ndarray  # (B, k) float32 cosine similarity, descending


def index_from_factory(dim: int, factory: str):
    """An empty inner-product FAISS index of ``factory`` for ``dim``-d vectors, or a ValueError
    saying what FAISS refused in the string."""
    try:
        return faiss.index_factory(dim, factory, faiss.METRIC_INNER_PRODUCT)
    except RuntimeError as exc:
        raise ValueError(f"invalid FAISS index factory string '{factory}': {str(exc).splitlines()[-1]}") from None


def least_training_vectors(index: faiss.Index) -> int:
    """The fewest vectors ``index`` trains on: an IVF's lists (k-means needs a point per
    centroid), a product quantiser's codebook entries per sub-space (2^bits), whichever is
    more; 0 for an index that needs no training. FAISS finds out only after the extraction."""
    least = 0
    ivf = _ivf(index)
    if ivf is not None:
        least = ivf.nlist
    inner = faiss.downcast_index(ivf if ivf is not None else index)
    if isinstance(inner, faiss.IndexPreTransform):
        inner = faiss.downcast_index(inner.index)
    pq = getattr(inner, "pq", None)
    if pq is not None:
        least = max(least, 1 << pq.nbits)
    return least


def check_enough_to_train(index: faiss.Index, factory: str, images: int) -> None:
    least = least_training_vectors(index)
    if images < least:
        raise ValueError(
            f"index '{factory}' trains on at least {least:,} vectors and this map has {images:,} images: "
            "use fewer IVF lists or PQ bits, or Flat (exact, the default)"
        )


class FaissStore:
    def __init__(self, index: faiss.Index, factory: str, descriptors: np.ndarray, rescore: int = 0, nprobe: int = 16):
        self.index = index
        self.factory = factory
        self.descriptors = descriptors  # (N, D) float32, possibly memory-mapped
        self.rescore = 0 if is_exact(factory) else max(rescore, 1)
        self.set_nprobe(nprobe)

    @property
    def ntotal(self) -> int:
        return self.index.ntotal

    @property
    def dim(self) -> int:
        return self.index.d

    def set_nprobe(self, nprobe: int) -> None:
        ivf = _ivf(self.index)
        if ivf is not None:
            ivf.nprobe = nprobe

    @classmethod
    def build(
        cls, descriptors: np.ndarray, factory: str = DEFAULT_FACTORY, rescore: int = 200, seed: int = 0
    ) -> FaissStore:
        x = np.ascontiguousarray(descriptors, dtype=np.float32)
        index = index_from_factory(x.shape[1], factory)
        if not index.is_trained:
            check_enough_to_train(index, factory, len(x))
            rng = np.random.default_rng(seed)
            train = x if len(x) <= 262_144 else x[rng.choice(len(x), 262_144, replace=False)]
            index.train(train)
        index.add(x)
        return cls(index, factory, x, rescore)

    def search(self, queries: np.ndarray, k: int) -> SearchResult:
        q = np.ascontiguousarray(np.atleast_2d(queries), dtype=np.float32)
        k = min(k, self.ntotal)
        if self.rescore:
            shortlist = max(k, self.rescore)
            _, ids = self.index.search(q, shortlist)
            return self._exact_rescore(q, ids, k)
        sims, ids = self.index.search(q, k)
        return SearchResult(ids, sims)

    def _exact_rescore(self, q: np.ndarray, ids: np.ndarray, k: int) -> SearchResult:
        return SearchResult(*exact_rescore(self.descriptors, q, ids, k))

    def save(self, path: Path) -> None:
        faiss.write_index(self.index, str(path))

    @classmethod
    def load(
        cls, path: Path, factory: str, descriptors: np.ndarray, rescore: int, nprobe: int = 16, device: str = "cpu"
    ) -> FaissStore:
        return cls(on_device(faiss.read_index(str(path)), device), factory, descriptors, rescore, nprobe)


def on_device(index: faiss.Index, device: str) -> faiss.Index:
    """``index`` on ``device`` (``cpu``, ``cuda``, ``cuda:N``, the setting ``VLOC_DEVICE``): a
    GPU copy where the installed FAISS sees a GPU (``faiss.get_num_gpus()``); otherwise (the
    CPU build of the default install, or a GPU build on a machine without one) it stays on
    the CPU and says so: the search is exact either way, only slower. A GPU number the
    machine does not have is refused."""
    if device == "cpu":
        return index
    gpus = faiss.get_num_gpus() if hasattr(faiss, "StandardGpuResources") else 0
    if gpus == 0:
        log.warning(
            "VLOC_DEVICE=%s, but this FAISS (%s, %s) sees no GPU: the index stays on the CPU "
            "(install faiss-gpu on a machine with a GPU for GPU search)",
            device,
            faiss.__version__,
            "a GPU build" if hasattr(faiss, "StandardGpuResources") else "the CPU build",
        )
        return index
    gpu = int(device.partition(":")[2] or 0)
    if gpu >= gpus:
        raise ValueError(f"VLOC_DEVICE={device}, but FAISS sees {gpus} GPU(s) (cuda:0..cuda:{gpus - 1})")
    return faiss.index_cpu_to_gpu(faiss.StandardGpuResources(), gpu, index)


def exact_rescore(
    descriptors: np.ndarray, queries: np.ndarray, ids: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Re-score each query's candidate ``ids`` (-1 padded) by the exact inner product with the
    float ``descriptors`` (read in sorted order: kind to a memory map); returns the top ``k``
    as (ids, similarities), -1 / -inf padded."""
    out_ids = np.full((len(queries), k), -1, dtype=np.int64)
    out_sims = np.full((len(queries), k), -np.inf, dtype=np.float32)
    for row, (query, cand) in enumerate(zip(queries, ids)):
        cand = np.sort(cand[cand >= 0])
        sims = np.asarray(descriptors[cand], dtype=np.float32) @ query
        order = np.argsort(-sims, kind="stable")[:k]
        out_ids[row, : len(order)] = cand[order]
        out_sims[row, : len(order)] = sims[order]
    return out_ids, out_sims


def _ivf(index: faiss.Index):
    try:
        return faiss.extract_index_ivf(index)
    except RuntimeError:
        return None
