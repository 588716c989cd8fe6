"""The index stage's algorithm side, per map version: the FAISS store for exhaustive search,
and, where the map has Divide&Classify heads, the cell classifier and the cell-restricted
index."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.config import Settings
from services.common.errors import InvalidOption
from services.common.mapstore import MapArtifact
from services.common.registry import MapRegistry, VersionCache
from services.contracts.query_processing import VOTING_TOP, QueryProcessing
from services.contracts.stages import CellPrediction, MapRef, SearchHits, Stage
from services.index.dnc import DnCModel
from services.index.query_merge import MERGES
from services.index.restricted import CellRestrictedIndex
from services.index.store import FaissStore


def store_from_artifact(artifact: MapArtifact) -> FaissStore:
    spec = artifact.manifest.index
    return FaissStore.load(
        artifact.path(spec.INDEX_FILE),
        spec.factory,
        artifact.descriptors(),
        spec.rescore,
        spec.nprobe,
        device=Settings().device,
    )


@dataclass
class LoadedIndex:
    store: FaissStore
    dnc: DnCModel | None
    restricted: CellRestrictedIndex | None

    @classmethod
    def from_artifact(cls, artifact: MapArtifact) -> LoadedIndex:
        dnc = artifact.manifest.dnc
        if dnc is None or not artifact.manifest.stages[Stage.CLASSIFY].available:
            return cls(store_from_artifact(artifact), None, None)
        with np.load(artifact.path(dnc.CELLS_FILE)) as arrays:
            restricted = CellRestrictedIndex.from_arrays(arrays, descriptors=artifact.descriptors())
        return cls(store_from_artifact(artifact), DnCModel.load(artifact.path(dnc.MODEL_FILE)), restricted)

    def classify(self, descriptor: np.ndarray, n: int) -> CellPrediction:
        if self.dnc is None:
            raise InvalidOption("this map has no Divide&Classify heads; rebuild it with `vloc build --dnc`")
        p = self.dnc.predict(descriptor[None, :], top_n=n)
        found = p.cells[0] >= 0  # the prototype index may return fewer than n cells
        cells = p.cells[0][found]
        lat, lon = self.dnc.cells.centre_latlon
        return CellPrediction(
            cell_ids=cells.tolist(),
            probabilities=p.probabilities[0][found].tolist(),
            centres_latlon=list(zip(lat[cells].tolist(), lon[cells].tolist())),
            # a map without a fitted confidence (NaN) claims none, rather than a NaN in the answer
            confidence=float(np.nan_to_num(p.confidence[0], nan=0.0)),
            detail={"agreement": int(p.agreement[0]), "groups": self.dnc.cells.n_groups, "margin": float(p.margin[0])},
        )

    def search(
        self,
        descriptor: np.ndarray,
        k: int,
        cells: list[int] | None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> SearchHits:
        """Top ``k`` of one ``(D,)`` descriptor, or of ``(crops, D)`` merged as ``processing`` says."""
        views = np.atleast_2d(descriptor)
        if len(views) != processing.searched_rows:
            raise InvalidOption(
                f"query_processing '{processing}' searches {processing.searched_rows} descriptor(s) per query, "
                f"got {len(views)}"
            )
        # voting needs each crop's top VOTING_TOP whatever k; nearest is exact with each crop's top k
        per_view = max(k, VOTING_TOP) if processing.merge == "voting" else k
        if cells is None:
            # one FAISS call per crop: a batched call fans out over OpenMP threads, which on a
            # loaded CPU took 83 ms for five crops against 13 ms one by one (docs/query_processing.md)
            results = [self.store.search(view[None], per_view) for view in views]
            ids = np.concatenate([r.ids for r in results])
            sims = np.concatenate([r.similarities for r in results])
            detail = {"scope": "exhaustive", "searched": self.store.ntotal}
        else:
            if self.restricted is None:
                raise InvalidOption(
                    "this map has no cells to restrict the search to; rebuild it with `vloc build --dnc`"
                )
            rows = np.repeat(np.asarray([cells]), len(views), axis=0)
            sims, ids = self.restricted.search(views, rows, per_view)
            lists = self.restricted.lists_for(rows[:1])[0]
            searched = int(sum(self.restricted.index.get_list_size(int(c)) for c in lists if c >= 0))
            detail = {"scope": "cells", "cells": len(cells), "searched": searched}
        if len(views) == 1:
            return SearchHits(ids[0][:k], sims[0][:k], detail)
        merged_ids, merged_sims = MERGES[processing.merge](ids, sims, k)
        return SearchHits(merged_ids, merged_sims, {**detail, "merged": processing.merge, "views": len(views)})


class IndexService:
    """The index stage in-process (:class:`services.contracts.stages.IndexStage`); ``timeout_s``
    is the remote client's: an in-process search is not abandoned half-way."""

    def __init__(self, registry: MapRegistry):
        self.registry = registry
        self._loaded = VersionCache(lambda name, version: LoadedIndex.from_artifact(registry.get(name, version)))

    def search(
        self,
        map_ref: MapRef,
        descriptor: np.ndarray,
        k: int,
        cells: list[int] | None = None,
        timeout_s: float | None = None,
        processing: QueryProcessing = QueryProcessing.SINGLE,
    ) -> SearchHits:
        return self._loaded.get(map_ref.name, map_ref.version).search(descriptor, k, cells, processing)

    def classify(
        self, map_ref: MapRef, descriptor: np.ndarray, n: int, timeout_s: float | None = None
    ) -> CellPrediction:
        return self._loaded.get(map_ref.name, map_ref.version).classify(descriptor, n)
