"""Which map versions a process has loaded. ``CURRENT`` is re-read on every lookup (one small
file read), so a newly published version is served from the next request on, while requests
already running keep the version they started with.

A published version that does not open (a file fails its checksum, one is missing) is refused
once, logged and counted, and the version served before it keeps serving (after a restart: the
newest earlier version that opens), so a corrupt publish never takes a working map down. With
no such version, the error reaches the caller. A refusal holds while the version's files stay as
they were (names, sizes, mtimes): once they change (a file copied back) the version is opened
again, so a repaired version is served without a restart.
"""

from __future__ import annotations

import logging
import stat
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
        # versions that did not open: why, and their files' signature then (_files_signature)
        self._refused: dict[tuple[str, str], tuple[MapFormatError, tuple]] = {}
        self._lock = threading.Lock()

    def _open(self, name: str, version: str) -> MapArtifact:
        artifact = MapArtifact.open(self.maps_dir, name, version, verify=self.verify)
        log.info("loaded map %s/%s (%d images)", name, version, len(artifact.images))
        return artifact

    def resolve(self, name: str, version: str | None = None) -> str:
        return version or current_version(self.maps_dir, name)

    def _files_signature(self, name: str, version: str) -> tuple:
        """(path, size, mtime) of every file of the version: a handful of stats, so a refused
        version costs each lookup that, not a checksum of its files."""
        directory = self.maps_dir / name / version
        files = []
        try:
            for path in directory.rglob("*"):
                st = path.stat()
                if stat.S_ISREG(st.st_mode):
                    files.append((str(path.relative_to(directory)), st.st_size, st.st_mtime_ns))
        except OSError:  # a file removed while listed: a signature no other state has
            return (None,)
        return tuple(sorted(files))

    def _refusal(self, name: str, version: str) -> MapFormatError | None:
        """Why the version was refused, while its files are as they were then."""
        entry = self._refused.get((name, version))
        if entry is None:
            return None
        if entry[1] == self._files_signature(name, version):
            return entry[0]
        with self._lock:
            self._refused.pop((name, version), None)
        log.info("map %s/%s changed on disk since it was refused: opening it again", name, version)
        return None

    def _refuse(self, name: str, version: str, exc: MapFormatError) -> None:
        with self._lock:
            self._refused[(name, version)] = (exc, self._files_signature(name, version))

    def get(self, name: str, version: str | None = None) -> MapArtifact:
        """The map at ``version``, or at its published version when none is given (then a
        published version that does not open falls back to the one served before it)."""
        wanted = self.resolve(name, version)
        refused = self._refusal(name, wanted)
        if refused is None:
            try:
                artifact = self._maps.get(name, wanted)
            except MapFormatError as exc:
                self._refuse(name, wanted, exc)
                refused = exc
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
                self._refuse(name, candidate, exc)
                continue
            log.error("map %s: serving %s, the newest version before the refused %s", name, candidate, before)
            with self._lock:
                self._serving[name] = artifact.version
            return candidate
        return None

    def refused(self) -> dict[str, str]:
        """``name/version`` -> why, for the versions this process refused to serve."""
        return {f"{name}/{version}": exc.message for (name, version), (exc, _) in self._refused.items()}

    def refusal(self, name: str, version: str) -> str | None:
        """Why this version is refused (None: it is not, or its files changed since)."""
        refused = self._refusal(name, version)
        return refused.message if refused else None

    def names(self) -> list[str]:
        return list_map_names(self.maps_dir)

    def available(self) -> str:
        """The maps a request can name, said for a person (:func:`maps_available`)."""
        return maps_available(self.maps_dir)
