"""Which map versions a process has loaded. ``CURRENT`` is re-read on every lookup (one small
file read), so a newly published version is served from the next request on, while requests
already running keep the version they started with.

A published version that does not open (a file fails its checksum, one is missing) is refused
once, logged and counted, and the version served before it keeps serving (after a restart: the
newest earlier version that opens), so a corrupt publish never takes a working map down. With
no such version, the error reaches the caller.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Generic, TypeVar

from services.common import metrics
from services.common.errors import MapFormatError
from services.common.mapstore import MapArtifact, current_version, list_map_names, list_versions, maps_available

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
        self._serving: dict[str, str] = {}  # map -> the last version that opened
        self._refused: dict[tuple[str, str], MapFormatError] = {}  # versions that did not, and why
        self._lock = threading.Lock()

    def _open(self, name: str, version: str) -> MapArtifact:
        artifact = MapArtifact.open(self.maps_dir, name, version, verify=self.verify)
        log.info("loaded map %s/%s (%d images)", name, version, len(artifact.images))
        return artifact

    def resolve(self, name: str, version: str | None = None) -> str:
        return version or current_version(self.maps_dir, name)

    def get(self, name: str, version: str | None = None) -> MapArtifact:
        """The map at ``version``, or at its published version when none is given (then a
        published version that does not open falls back to the one served before it)."""
        wanted = self.resolve(name, version)
        refused = self._refused.get((name, wanted))
        if refused is None:
            try:
                artifact = self._maps.get(name, wanted)
            except MapFormatError as exc:
                with self._lock:
                    self._refused[(name, wanted)] = refused = exc
                metrics.MAPS_REFUSED.labels(name).inc()
                log.error(
                    "map %s/%s refused: %s; %s",
                    name,
                    wanted,
                    exc.message,
                    f"still serving {self._serving[name]}" if name in self._serving else "no earlier version to serve",
                )
            else:
                with self._lock:
                    self._serving[name] = artifact.version
                return artifact
        if version is not None:
            raise refused
        fallback = self._serving.get(name) or self._newest_that_opens(name, before=wanted)
        if fallback is None:
            raise refused
        return self._maps.get(name, fallback)

    def _newest_that_opens(self, name: str, before: str) -> str | None:
        """After a restart nothing was served before: the newest earlier version that opens."""
        for candidate in sorted((v for v in list_versions(self.maps_dir, name) if v < before), reverse=True):
            try:
                artifact = self._maps.get(name, candidate)
            except MapFormatError as exc:
                self._refused[(name, candidate)] = exc
                continue
            log.error("map %s: serving %s, the newest version before the refused %s", name, candidate, before)
            with self._lock:
                self._serving[name] = artifact.version
            return candidate
        return None

    def refused(self) -> dict[str, str]:
        """``name/version`` -> why, for the versions this process refused to serve."""
        return {f"{name}/{version}": exc.message for (name, version), exc in self._refused.items()}

    def names(self) -> list[str]:
        return list_map_names(self.maps_dir)

    def available(self) -> str:
        """The maps a request can name, said for a person (:func:`maps_available`)."""
        return maps_available(self.maps_dir)
