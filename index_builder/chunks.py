"""Saved extraction chunks of a resumable build (queued builds, ``vloc worker``).

Descriptor extraction is the expensive step of a build. A resumable build extracts its images
in chunks of ``size`` and saves each chunk as it finishes (``chunk-00003.npz``: the
descriptors and thumbnails of images ``3*size`` to ``4*size``) in a work directory named after
the build's :func:`index_builder.build.work_key`; a re-run of the same build (after the worker
was killed) loads the saved chunks and extracts only the others. The work directory lives in
the map's directory (``<maps>/<map>/.work-<key>``, hidden like the staging directories: neither
a version nor a map) and is removed once the map is published.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np

log = logging.getLogger("vloc.build")

DEFAULT_CHUNK_SIZE = 256


class ExtractionChunks:
    def __init__(self, directory: Path, count: int, size: int = DEFAULT_CHUNK_SIZE):
        if size < 1:
            raise ValueError(f"chunk_size must be at least 1, got {size}")
        self.directory, self.images, self.size = Path(directory), count, size
        self.count = -(-count // size)
        self.reused = 0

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
        shutil.rmtree(self.directory, ignore_errors=True)
