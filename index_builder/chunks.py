"""Saved extraction chunks of a resumable build (queued builds, ``vloc worker``).

Descriptor extraction is the expensive step of a build. A resumable build extracts its images
in chunks of ``size`` and saves each chunk as it finishes (``chunk-00003.npz``: the
descriptors and thumbnails of images ``3*size`` to ``4*size``) in a work directory named after
the build's :func:`index_builder.build.work_key`; a re-run of the same build (after the worker
was killed) loads the saved chunks and extracts only the others. The work directory lives in
the map's directory (``<maps>/<map>/.work-<key>``, hidden like the staging directories: neither
a version nor a map) and is removed once the map is published, with the map's other work
directories that no running build holds (:meth:`ExtractionChunks.remove_unowned_siblings`).

One build at a time owns a work directory: :meth:`ExtractionChunks.claim` takes an exclusive
``flock`` on ``.work-<key>.lock`` beside it, which the kernel releases when the process dies,
so a worker killed mid-build never leaves it held, while the same job queued twice fails its
second copy at once instead of extracting into, and deleting, the first one's chunks.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
from pathlib import Path

import numpy as np

from services.common.errors import BuildInProgress

log = logging.getLogger("vloc.build")

DEFAULT_CHUNK_SIZE = 256
WORK_PREFIX = ".work-"  # a build's work directory in its map's: .work-<key>


class ExtractionChunks:
    def __init__(self, directory: Path, count: int, size: int = DEFAULT_CHUNK_SIZE):
        if size < 1:
            raise ValueError(f"chunk_size must be at least 1, got {size}")
        self.directory, self.images, self.size = Path(directory), count, size
        self.count = -(-count // size)
        self.reused = 0
        self.lock_path = self.directory.with_name(self.directory.name + ".lock")
        self._lock_fd: int | None = None

    def claim(self) -> None:
        """Own the work directory until :meth:`remove` or :meth:`release`; BuildInProgress if
        another process owns it."""
        self.directory.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise BuildInProgress(
                    f"the same build (same dataset, options and images) is already running in another "
                    f"job or process, which holds {self.lock_path}: its map is published when it "
                    f"finishes; queue this one again afterwards if you want a second version"
                ) from None
            try:  # the owner that just finished unlinked the file we opened: lock the new one
                current = os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                current = None
            if current == os.fstat(fd).st_ino:
                self._lock_fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def bounds(self, c: int) -> tuple[int, int]:
        return c * self.size, min((c + 1) * self.size, self.images)

    def path(self, c: int) -> Path:
        return self.directory / f"chunk-{c:05d}.npz"

    def saved(self) -> list[Path]:
        return sorted(self.directory.glob("chunk-*.npz")) if self.directory.is_dir() else []

    def load(self, c: int) -> tuple[np.ndarray, list[bytes]] | None:
        """The saved chunk ``c`` (descriptors, thumbnails' JPEG bytes), or None: not saved, or
        unreadable or of the wrong length (extracted again)."""
        path = self.path(c)
        if not path.is_file():
            return None
        lo, hi = self.bounds(c)
        try:
            with np.load(path) as data:
                descriptors, blob, offsets = data["descriptors"], data["thumbnails"], data["offsets"]
        except (OSError, ValueError, KeyError) as exc:
            log.warning("saved chunk %s unreadable (%s): extracting it again", path, exc)
            return None
        if len(descriptors) != hi - lo or len(offsets) != hi - lo + 1:
            log.warning(
                "saved chunk %s has %d images, expected %d: extracting it again", path, len(descriptors), hi - lo
            )
            return None
        blob = blob.tobytes()
        self.reused += 1
        return descriptors, [blob[offsets[i] : offsets[i + 1]] for i in range(hi - lo)]

    def save(self, c: int, descriptors: np.ndarray, thumbnails: list[bytes]) -> None:
        """Write chunk ``c`` atomically (a temporary file renamed: a crash mid-write leaves no
        half chunk)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        offsets = np.cumsum([0, *map(len, thumbnails)]).astype(np.int64)
        blob = np.frombuffer(b"".join(thumbnails), dtype=np.uint8)
        tmp = self.path(c).with_name(f".{self.path(c).name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as handle:
            np.savez(handle, descriptors=descriptors.astype(np.float32), thumbnails=blob, offsets=offsets)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, self.path(c))

    def remove(self) -> None:
        """Delete the saved chunks and the lock file (while still holding it), then release it."""
        shutil.rmtree(self.directory, ignore_errors=True)
        if self._lock_fd is not None:
            self.lock_path.unlink(missing_ok=True)
        self.release()

    def remove_unowned_siblings(self) -> list[Path]:
        """Delete the map's other work directories (and lone lock files) that no running build
        holds, once this build has written its version. A key that changed between a crash and
        the retry (a photo added, an option changed), a job that failed for good, a retry run by
        a worker with another maps directory: each left a ``.work-<key>`` no build would ever
        resume or remove. One a running build holds is kept. The paths removed."""
        removed = []
        siblings = {p.name.removesuffix(".lock") for p in self.directory.parent.glob(f"{WORK_PREFIX}*")}
        for name in sorted(siblings - {self.directory.name}):
            other = ExtractionChunks(self.directory.parent / name, 0)
            try:
                other.claim()
            except BuildInProgress:
                log.info("kept %s: a running build holds it", other.directory)
                continue
            other.remove()
            log.info("removed %s: the saved chunks of an earlier build of this map that no build holds", name)
            removed.append(other.directory)
        return removed
