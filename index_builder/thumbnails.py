"""Writing a map's thumbnails (build time; moved here from services/common/mapstore.py, which
the servers import, so the resize's cv2 stays with the builder).

Small JPEGs of the database images, packed into one blob (``thumbnails.bin``) with an offsets
array (``thumbnails.idx.npy``), so a map can show its matches (web page, eval pictures) without
the original image folder and without one file per image. Read by
:func:`services.common.mapstore.read_thumbnail`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from services.common.images import encode_jpeg
from services.common.manifest import THUMBNAIL_OFFSETS_FILE, THUMBNAILS_FILE

THUMBNAIL_SIDE = 320


def encode_thumbnail(rgb: np.ndarray) -> bytes:
    scale = THUMBNAIL_SIDE / max(rgb.shape[:2])
    if scale < 1:
        rgb = cv2.resize(rgb, (round(rgb.shape[1] * scale), round(rgb.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    return encode_jpeg(rgb, quality=80)


class ThumbnailWriter:
    def __init__(self, directory: Path, count: int):
        self.directory = Path(directory)
        self.offsets = np.zeros(count + 1, dtype=np.int64)
        self._blob = open(self.directory / THUMBNAILS_FILE, "wb")
        self._written = 0

    def add(self, index: int, rgb: np.ndarray) -> None:
        self.add_encoded(index, encode_thumbnail(rgb))

    def add_encoded(self, index: int, data: bytes) -> None:
        """A thumbnail already encoded by :func:`encode_thumbnail` (a resumed build's saved chunk)."""
        if index != self._written:
            raise ValueError("thumbnails must be added in image order")
        self._blob.write(data)
        self.offsets[index + 1] = self.offsets[index] + len(data)
        self._written += 1

    def close(self) -> None:
        self._blob.close()
        np.save(self.directory / THUMBNAIL_OFFSETS_FILE, self.offsets)
