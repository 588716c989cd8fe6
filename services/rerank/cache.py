"""The on-disk store of a map's database local features, written once at build time and
memory-mapped by the re-ranking stage.

A store is a directory (the caller chooses where; the map builder puts it inside the map version)::

    header.json       format, version, feature config, counts, dtypes, total bytes
    ids.txt           one database image id per line, in the order written
    offsets.int64     (num_images + 1,) start of each image's rows in the arrays below
    sizes.int32       (num_images, 4) working width, height, original width, height
    keypoints.float16 (num_keypoints, 2) x, y in working-image pixels
    scores.float16    (num_keypoints,)
    descriptors.<t>   (num_keypoints, D) uint8 (SIFT values, ORB bits) or float16

Every array is one contiguous raw file, appended while writing (no total needed in advance) and
memory-mapped on reading, so opening a store costs nothing but reading its ids, and a query
touches only its candidates' rows. ``header.json`` is written last: a directory without it is an
interrupted write and is refused.

Bytes per keypoint: 4 (keypoint) + 2 (score) + D (uint8) or 2 D (float16): SIFT 134, RootSIFT 262,
ORB 38, XFeat 134; plus 24 bytes and the id per image.

float16 keypoints keep a pixel coordinate below 1024 within 0.25 px and below 2048 within 0.5 px
(the configuration refuses working images above 2048 px); float16 unit-norm descriptors are
within 5e-4 of float32 per component. The extractors already round to this precision (see
``features.py``), so what is read back equals what was extracted.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from services.common.errors import InvalidInput, MapFormatError, NotFound
from services.rerank.config import FeatureConfig
from services.rerank.features import LOCAL_FEATURES, LocalFeatures

FORMAT = "vloc-local-features"
FORMAT_VERSION = 1
HEADER = "header.json"
IDS = "ids.txt"
ARRAY_FILES = ("offsets.int64", "sizes.int32", "keypoints.float16", "scores.float16")


def _descriptor_file(storage: str) -> str:
    return f"descriptors.{storage}"


class FeatureCacheWriter:
    """Writes the features of every database image of a map into ``directory`` (created; it must
    not hold a store already). Use as a context manager, or call :meth:`close` to finish."""

    def __init__(self, directory, config: FeatureConfig, descriptor_dim: int):
        self.directory = Path(directory)
        self.config = config
        self.descriptor_dim = int(descriptor_dim)
        self.descriptor_dtype = np.dtype(config.descriptor_storage)
        self.directory.mkdir(parents=True, exist_ok=True)
        if any(self.directory.iterdir()):
            raise InvalidInput(f"{self.directory} is not empty; local features are written into a fresh directory")
        self._ids: list[str] = []
        self._seen: set[str] = set()
        self._offsets = [0]
        self._files = {
            name: open(self.directory / name, "wb")
            for name in (
                "sizes.int32",
                "keypoints.float16",
                "scores.float16",
                _descriptor_file(config.descriptor_storage),
            )
        }
        self._closed = False

    def add(self, image_id: str, features: LocalFeatures) -> None:
        if self._closed:
            raise RuntimeError("the feature store is closed")
        if "\n" in image_id or not image_id:
            raise InvalidInput(f"image id {image_id!r} must be a non-empty single line")
        if image_id in self._seen:
            raise InvalidInput(f"image id {image_id!r} was added twice")
        descriptors = np.asarray(features.descriptors)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.descriptor_dim:
            raise InvalidInput(
                f"descriptors of {image_id} are {descriptors.shape}, expected (N, {self.descriptor_dim})"
            )
        if (
            self.descriptor_dtype == np.uint8
            and descriptors.size
            and (
                descriptors.min() < 0
                or descriptors.max() > 255
                or not np.array_equal(descriptors, np.round(descriptors))
            )
        ):
            raise InvalidInput(f"descriptors of {image_id} are not integers in 0..255 and cannot be stored as uint8")
        count = len(features.keypoints)
        self._files["sizes.int32"].write(
            np.array([*features.image_size, *features.original_size], dtype=np.int32).tobytes()
        )
        self._files["keypoints.float16"].write(
            np.asarray(features.keypoints, dtype=np.float16).reshape(count, 2).tobytes()
        )
        self._files["scores.float16"].write(np.asarray(features.scores, dtype=np.float16).reshape(count).tobytes())
        self._files[_descriptor_file(self.config.descriptor_storage)].write(
            descriptors.astype(self.descriptor_dtype).tobytes()
        )
        self._ids.append(image_id)
        self._seen.add(image_id)
        self._offsets.append(self._offsets[-1] + count)

    def close(self) -> dict:
        """Finish the store and return its header."""
        if self._closed:
            raise RuntimeError("the feature store is already closed")
        for handle in self._files.values():
            handle.close()
        np.array(self._offsets, dtype=np.int64).tofile(self.directory / "offsets.int64")
        (self.directory / IDS).write_text("".join(f"{image_id}\n" for image_id in self._ids), encoding="utf-8")
        files = [*ARRAY_FILES, _descriptor_file(self.config.descriptor_storage), IDS]
        total_bytes = sum(os.path.getsize(self.directory / name) for name in files)
        header = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "feature": self.config.name,
            "config": self.config.to_dict(),
            "extraction": self.config.extraction_key(),
            "num_images": len(self._ids),
            "num_keypoints": self._offsets[-1],
            "descriptor_dim": self.descriptor_dim,
            "descriptor_dtype": self.descriptor_dtype.name,
            "total_bytes": total_bytes,
            "bytes_per_image": total_bytes / max(1, len(self._ids)),
        }
        temporary = self.directory / (HEADER + ".tmp")
        temporary.write_text(json.dumps(header, indent=2), encoding="utf-8")
        os.replace(temporary, self.directory / HEADER)
        self._closed = True
        return header

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:  # leave no header: the half-written store is refused when opened
            for handle in self._files.values():
                handle.close()
            self._closed = True


class FeatureCacheReader:
    """Memory-maps a store written by :class:`FeatureCacheWriter`. Reads are thread-safe."""

    def __init__(self, directory):
        self.directory = Path(directory)
        header_path = self.directory / HEADER
        if not header_path.is_file():
            raise MapFormatError(f"no local feature store at {self.directory} (missing {HEADER}: never finished?)")
        try:
            self.header = json.loads(header_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise MapFormatError(f"{header_path} is not valid JSON ({exc})") from None
        if self.header.get("format") != FORMAT or self.header.get("format_version") != FORMAT_VERSION:
            raise MapFormatError(
                f"{self.directory} holds format {self.header.get('format')} v{self.header.get('format_version')}; "
                f"this server reads {FORMAT} v{FORMAT_VERSION}: rebuild the map's local features"
            )
        self.config = FeatureConfig.from_dict(self.header["config"])
        num_images = self.header["num_images"]
        num_keypoints = self.header["num_keypoints"]
        dim = self.header["descriptor_dim"]
        # split on "\n" only (the writer's separator); splitlines() would also split ids at \r, \x1c...
        self.ids = (self.directory / IDS).read_text(encoding="utf-8").split("\n")[:-1]
        if len(self.ids) != num_images:
            raise MapFormatError(f"{self.directory}/{IDS} lists {len(self.ids)} images, the header {num_images}")
        self._row = {image_id: row for row, image_id in enumerate(self.ids)}
        self._offsets = self._map("offsets.int64", np.int64, (num_images + 1,))
        self._sizes = self._map("sizes.int32", np.int32, (num_images, 4))
        self._keypoints = self._map("keypoints.float16", np.float16, (num_keypoints, 2))
        self._scores = self._map("scores.float16", np.float16, (num_keypoints,))
        storage = self.header["descriptor_dtype"]
        self._descriptors = self._map(_descriptor_file(storage), np.dtype(storage), (num_keypoints, dim))
        if int(self._offsets[-1]) != num_keypoints:
            raise MapFormatError(
                f"{self.directory}: offsets end at {int(self._offsets[-1])}, header says {num_keypoints}"
            )
        self._float_descriptors = not LOCAL_FEATURES[self.config.extractor].binary

    def _map(self, name: str, dtype, shape) -> np.ndarray:
        path = self.directory / name
        expected = int(np.prod(shape)) * np.dtype(dtype).itemsize
        if not path.is_file() or os.path.getsize(path) != expected:
            actual = os.path.getsize(path) if path.is_file() else "missing"
            raise MapFormatError(f"{path} should hold {expected} bytes, found {actual}: rebuild the local features")
        if expected == 0:  # numpy cannot memory-map an empty file
            return np.zeros(shape, dtype=dtype)
        return np.memmap(path, dtype=dtype, mode="r", shape=shape)

    def __len__(self) -> int:
        return len(self.ids)

    def __contains__(self, image_id: str) -> bool:
        return image_id in self._row

    @property
    def bytes_per_image(self) -> float:
        return float(self.header["bytes_per_image"])

    def get(self, image_id: str) -> LocalFeatures:
        """The cached features of one database image, descriptors as the matcher uses them
        (float32, or uint8 bits for ORB)."""
        try:
            row = self._row[image_id]
        except KeyError:
            raise NotFound(
                f"database image {image_id!r} has no cached local features; the map's feature store and "
                "image table disagree: rebuild the map",
                image_id=image_id,
            ) from None
        start, end = int(self._offsets[row]), int(self._offsets[row + 1])
        width, height, original_width, original_height = (int(v) for v in self._sizes[row])
        descriptors = np.asarray(self._descriptors[start:end])
        return LocalFeatures(
            keypoints=np.asarray(self._keypoints[start:end], dtype=np.float32),
            descriptors=descriptors.astype(np.float32) if self._float_descriptors else descriptors.copy(),
            scores=np.asarray(self._scores[start:end], dtype=np.float32),
            image_size=(width, height),
            original_size=(original_width, original_height),
        )
