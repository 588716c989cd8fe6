"""Which map versions a process has loaded. ``CURRENT`` is re-read on every lookup (one small
file read), so a newly published version is served from the next request on, while requests
already running keep the version they started with."""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Generic, TypeVar

from services.common.mapstore import MapArtifact, current_version, list_map_names

log = logging.getLogger("vloc.maps")
T = TypeVar("T")


class VersionCache(Generic[T]):
    """Objects built per (map, version) — a loaded map, a FAISS index, a model — kept for
    the ``keep`` most recently used versions."""

    def __init__(self, build: Callable[[str, str], T], keep: int = 4):
        self._build = build
        self._keep = keep
        self._items: OrderedDict[tuple[str, str], T] = OrderedDict()
        self._lock = threading.Lock()
        self._building: dict[tuple[str, str], threading.Lock] = {}

    def get(self, name: str, version: str) -> T:
        key = (name, version)
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            building = self._building.setdefault(key, threading.Lock())
        with building:  # one build per key even when requests race
            with self._lock:
                if key in self._items:
                    return self._items[key]
            item = self._build(name, version)
            with self._lock:
                self._items[key] = item
                self._building.pop(key, None)
                while len(self._items) > self._keep:
                    self._items.popitem(last=False)
            return item


class MapRegistry:
    def __init__(self, maps_dir: Path, verify_checksums: bool = True):
        self.maps_dir = Path(maps_dir)
        self.verify = verify_checksums
        self._maps: VersionCache[MapArtifact] = VersionCache(self._open)

    def _open(self, name: str, version: str) -> MapArtifact:
        artifact = MapArtifact.open(self.maps_dir, name, version, verify=self.verify)
        log.info("loaded map %s/%s (%d images)", name, version, len(artifact.images))
        return artifact

    def resolve(self, name: str, version: str | None = None) -> str:
        return version or current_version(self.maps_dir, name)

    def get(self, name: str, version: str | None = None) -> MapArtifact:
        return self._maps.get(name, self.resolve(name, version))

    def names(self) -> list[str]:
        return list_map_names(self.maps_dir)
