"""Which map versions a process has loaded. ``CURRENT`` is re-read on every lookup (one small
file read), so a newly published version is served from the next request on, while requests
already running keep the version they started with.

A published version that does not open (a file fails its checksum, one is missing) is refused
once, logged and counted, and the version served before it keeps serving (after a restart: the
newest earlier version that opens), so a corrupt publish never takes a working map down. So is
a version being served whose folder is deleted (a clean-up, a roll-back by hand): its copy in
memory is dropped, not served on from a folder that is gone, and the lookup falls back the same
way (one stat of its manifest per lookup notices it); readiness refuses one whose files it finds
changed (:func:`services.common.readiness.unreadable`). With no such version, the error reaches
the caller: a version whose files are gone is ``MapNotFound`` (404), a corrupt one
``MapFormatError``. A refusal holds while the version's files stay as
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
from services.common.errors import MapFormatError, MapNotFound, VlocError
from services.common.manifest import MANIFEST_FILE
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

    def loaded(self, name: str, version: str) -> bool:
        with self._lock:
            return (name, version) in self._items

    def drop(self, name: str, version: str) -> None:
        """Forget the version's object: the next ``get`` builds it again."""
        with self._lock:
            self._items.pop((name, version), None)


class MapRegistry:
    def __init__(self, maps_dir: Path, verify_checksums: bool = True):
        self.maps_dir = Path(maps_dir)
        self.verify = verify_checksums
        self._maps: VersionCache[MapArtifact] = VersionCache(self._load)
        self._serving: dict[str, str] = {}  # map -> the last version that opened
        # versions that did not open (or whose files went): why, and their files' signature then
        # (_files_signature)
        self._refused: dict[tuple[str, str], tuple[VlocError, tuple]] = {}
        self._lock = threading.Lock()

    def _load(self, name: str, version: str) -> MapArtifact:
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

    def _refusal(self, name: str, version: str) -> VlocError | None:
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

    def refuse(self, name: str, version: str, exc: VlocError) -> None:
        """Serve the version no more while its files stay as they are now (readiness found them
        changed: missing, of the wrong size); its copy in memory is dropped."""
        with self._lock:
            self._refused[(name, version)] = (exc, self._files_signature(name, version))
        self._maps.drop(name, version)
        metrics.MAPS_REFUSED.labels(name).inc()
        log.error(
            "map %s/%s refused: %s; %s",
            name,
            version,
            exc.operator_message,
            f"still serving {self._serving[name]}"
            if self._serving.get(name, version) != version
            else "serving the newest earlier version that opens, if any",
        )

    def _open(self, name: str, version: str) -> MapArtifact:
        """The version (loaded once), refused while its files stay as they were when it did not
        open; a loaded version whose folder is gone is refused then."""
        refused = self._refusal(name, version)
        if refused is not None:
            raise refused
        if self._maps.loaded(name, version) and not (self.maps_dir / name / version / MANIFEST_FILE).is_file():
            gone = MapNotFound(
                f"the files of map {name} version {version} are gone",
                server_detail=f"{self.maps_dir / name / version} was removed",
                map=name,
                version=version,
            )
            self.refuse(name, version, gone)
            raise gone
        try:
            return self._maps.get(name, version)
        except MapFormatError as exc:
            self.refuse(name, version, exc)
            raise

    def get(self, name: str, version: str | None = None) -> MapArtifact:
        """The map at ``version``, or at its published version when none is given (then a
        published version that does not open, or whose files are gone, falls back to the one
        served before it, else to the newest earlier version that opens)."""
        wanted = self.resolve(name, version)
        try:
            artifact = self._open(name, wanted)
        except (MapFormatError, MapNotFound) as exc:
            if version is not None:  # asked for by name, a bad version is not silently replaced
                raise
            # _open raised a refusal it keeps, or its folder was gone before it was ever loaded
            # (the files' signature is not walked again: every lookup would pay it twice)
            if (name, wanted) not in self._refused:
                self.refuse(name, wanted, exc)
            refused = exc
        else:
            with self._lock:
                self._serving[name] = artifact.version
            return artifact
        served = self._serving.get(name)
        if served is not None and served != wanted:
            try:
                return self._open(name, served)
            except (MapFormatError, MapNotFound):
                pass
        fallback = self._newest_that_opens(name, before=wanted)
        if fallback is None:
            raise refused
        return fallback

    def _newest_that_opens(self, name: str, before: str) -> MapArtifact | None:
        """The newest version before ``before`` that opens (after a restart, or once the one
        served went), made the one served."""
        for candidate in sorted((v for v in list_versions(self.maps_dir, name) if v < before), reverse=True):
            try:
                artifact = self._open(name, candidate)
            except (MapFormatError, MapNotFound):
                continue
            log.error("map %s: serving %s, the newest version before the refused %s", name, candidate, before)
            with self._lock:
                self._serving[name] = artifact.version
            return artifact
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
