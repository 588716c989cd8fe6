"""Batched descriptor extraction, with optional PCA (or PCA-whitening) learned at build time."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.contracts.query_processing import QueryProcessing, one_vector
from services.descriptor.batching import MicroBatcher
from services.descriptor.preprocessing import Preprocess, normalise, query_views
from services.descriptor.runtime import OpenVINONetwork, TorchNetwork

Network = TorchNetwork | OpenVINONetwork


@dataclass
class PCA:
    """Projection ``(x - mean) @ components.T`` (optionally whitened), then L2 normalisation."""

    mean: np.ndarray  # (D,)
    components: np.ndarray  # (d, D), rows already divided by sqrt(eigenvalue) when whitened
    whiten: bool

    @property
    def dim(self) -> int:
        return self.components.shape[0]

    @classmethod
    def fit(cls, x: np.ndarray, dim: int, whiten: bool = False) -> PCA:
        x = np.asarray(x, dtype=np.float64)
        if dim > min(x.shape):
            raise ValueError(f"PCA to {dim} dims needs at least {dim} images and input dims; have {x.shape}")
        mean = x.mean(axis=0)
        _, singular, vt = np.linalg.svd(x - mean, full_matrices=False)
        components = vt[:dim]
        if whiten:
            eigen = (singular[:dim] ** 2) / max(1, len(x) - 1)
            components = components / np.sqrt(eigen + 1e-9)[:, None]
        return cls(mean.astype(np.float32), components.astype(np.float32), whiten)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = (np.asarray(x, dtype=np.float32) - self.mean) @ self.components.T
        return y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)

    def save(self, path: Path) -> None:
        np.savez(path, mean=self.mean, components=self.components, whiten=self.whiten)

    @classmethod
    def load(cls, path: Path) -> PCA:
        data = np.load(path)
        return cls(data["mean"], data["components"], bool(data["whiten"]))


class DescriptorExtractor:
    """Preprocess, batch images of equal output size, run the network, apply PCA.

    ``network`` is a :mod:`services.descriptor.runtime` network (or a bare ``nn.Module``, run
    as PyTorch eager on the CPU)."""

    def __init__(
        self, network: Network | nn.Module, preprocess: Preprocess, pca: PCA | None = None, batch_size: int = 8
    ):
        self.network = TorchNetwork(network) if isinstance(network, nn.Module) else network
        self.preprocess = preprocess
        self.pca = pca
        self.batch_size = batch_size
        self.raw_dim = self.network.dim
        self.dim = pca.dim if pca else self.raw_dim
        self.model_seconds = 0.0  # time inside the forward pass, for the throughput benchmark

    def forward(self, batch: torch.Tensor) -> np.ndarray:
        start = time.perf_counter()
        out = self.network(batch)
        self.model_seconds += time.perf_counter() - start
        return out

    def extract(self, rgb: np.ndarray) -> np.ndarray:
        """One image -> ``(D,)`` float32 unit vector."""
        return self.extract_many([rgb])[0]

    def extract_batched(self, rgb: np.ndarray, batcher: MicroBatcher) -> np.ndarray:
        """One image -> ``(D,)``, its forward shared with concurrent callers of ``batcher``
        (built over this extractor's network)."""
        raw = batcher(self.preprocess(rgb))[None]
        return (self.pca(raw) if self.pca else raw)[0]

    def extract_views(
        self,
        rgb: np.ndarray,
        processing: QueryProcessing,
        database_hw: tuple[int, int] | None = None,
        batcher: MicroBatcher | None = None,
    ) -> np.ndarray:
        """One image -> ``(processing.searched_rows, D)`` unit rows: its views' descriptors,
        averaged into one where the processing merges by the mean. Views of one size run as
        one batch (the five crops: one forward of five); a single view goes through
        ``batcher``, shared with concurrent callers, where one is given."""
        tensors = [normalise(view) for view in query_views(rgb, self.preprocess, processing.views, database_hw)]
        if len(tensors) == 1 and batcher is not None:
            raw = batcher(tensors[0])[None]
        else:
            raw = self._forward_by_shape(len(tensors), tensors.__getitem__)
        rows = self.pca(raw) if self.pca else raw
        if processing.merge == "mean":
            rows = one_vector(rows)[None]
        return rows.astype(np.float32, copy=False)

    def extract_many(self, images: Sequence[np.ndarray]) -> np.ndarray:
        return self.extract_stream(len(images), lambda i: images[i])

    def extract_stream(
        self, count: int, load: Callable[[int], np.ndarray], progress: Iterable | None = None
    ) -> np.ndarray:
        """Extract ``count`` images fetched by ``load(i)``; images are grouped by their
        preprocessed size so that batches never need padding. ``progress`` (a tqdm bar) is
        advanced per image."""
        out = self._forward_by_shape(count, lambda i: self.preprocess(load(i)), progress)
        return self.pca(out) if self.pca else out

    def _forward_by_shape(
        self, count: int, tensor: Callable[[int], torch.Tensor], progress: Iterable | None = None
    ) -> np.ndarray:
        """The network's raw ``(count, raw_dim)`` rows for the network inputs ``tensor(i)``, run in
        batches of one input size (up to ``batch_size``), never holding many inputs at once."""
        out = np.empty((count, self.raw_dim), dtype=np.float32)
        pending: dict[tuple[int, int], list[tuple[int, torch.Tensor]]] = {}

        def flush(shape: tuple[int, int]) -> None:
            items = pending.pop(shape)
            batch = torch.stack([tensor for _, tensor in items])
            out[[i for i, _ in items]] = self.forward(batch)

        for i in range(count):
            x = tensor(i)
            shape = tuple(x.shape[1:])
            pending.setdefault(shape, []).append((i, x))
            if len(pending[shape]) >= self.batch_size:
                flush(shape)
            elif sum(map(len, pending.values())) >= 4 * self.batch_size:
                # photos of many different sizes: do not hold them all in memory
                for key in list(pending):
                    flush(key)
            if progress is not None:
                progress.update(1)
        for shape in list(pending):
            flush(shape)
        return out
