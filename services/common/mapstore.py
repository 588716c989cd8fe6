"""The map artifact: a versioned, self-describing directory, published atomically.

::

    <maps>/<map>/<version>/manifest.json   what the map is (see :class:`Manifest`)
    <maps>/<map>/<version>/images.csv      one row per database image
    <maps>/<map>/<version>/...             descriptors, FAISS index, stage-specific files
    <maps>/<map>/CURRENT                   name of the published version

A build writes into a hidden staging directory next to the versions and only renames it into
place once every file is written and checksummed; ``CURRENT`` is then replaced with
``os.replace`` (atomic on POSIX). A server therefore never sees a half-written map, and a
build that fails or is interrupted leaves the published map untouched.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as dt
import hashlib
import json
import logging
import os
import re
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.common.datasets import (
    CSV_CAMERA_COLUMNS,
    CSV_POSE_COLUMNS,
    ImageRecord,
    camera_from_csv,
    pose_and_camera_to_csv,
    pose_from_csv,
)
from services.common.errors import InvalidOption, MapFormatError, MapNotFound, NotFound, quoted
from services.common.manifest import (
    FORMAT,
    FORMAT_VERSION,
    IMAGES_FILE,
    MANIFEST_FILE,
    THUMBNAIL_OFFSETS_FILE,
    THUMBNAILS_FILE,
    DescriptorSection,
    Manifest,
)

log = logging.getLogger("vloc.maps")

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
VERSION_NAME = NAME_RE  # a version is one folder name inside its map's: the same rule
CURRENT_FILE = "CURRENT"  # in a map's folder: the name of its published version


def check_map_name(name: str) -> str:
    if not NAME_RE.fullmatch(name or ""):  # match() with $ would let a trailing newline through
        raise ValueError(f"map name {quoted(name)} must be 1-64 characters of letters, digits, '.', '_' or '-'")
    return name


def check_version_name(version: str) -> str:
    """A version names one folder inside its map's: the name rule, so no ``..`` or ``/`` can
    reach outside it (a thumbnail's ``?version=../other/v1`` read another map's images, and a
    build's ``--version ../../x`` wrote outside the maps directory). ``InvalidOption``: a request
    (422) or a command (exit 2) that gave it is malformed."""
    if not VERSION_NAME.fullmatch(version or ""):
        raise InvalidOption(
            f"map version {quoted(version)} must be 1-64 characters of letters, digits, '.', '_' or '-', "
            "starting with a letter or digit"
        )
    return version


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def new_version() -> str:
    return dt.datetime.now(dt.UTC).strftime("v%Y%m%d-%H%M%S-%f")


# --------------------------------------------------------------------------- image table

IMAGE_COLUMNS = [
    *("id", "path", "lat", "lon", "east", "north", "zone", "letter", "heading"),
    *CSV_POSE_COLUMNS,
    *CSV_CAMERA_COLUMNS,
]


@dataclass
class ImageTable:
    """Database images as columns; row ``i`` is the image whose FAISS id is ``i``."""

    path: list[str]
    lat: np.ndarray
    lon: np.ndarray
    east: np.ndarray
    north: np.ndarray
    zone: np.ndarray
    letter: list[str]
    heading: np.ndarray  # NaN where unknown
    qvec: np.ndarray  # (N, 4), NaN where no pose
    tvec: np.ndarray  # (N, 3)
    cameras: list[dict | None]

    def __len__(self) -> int:
        return len(self.path)

    def has_pose(self, i: int) -> bool:
        return bool(np.isfinite(self.qvec[i]).all())

    def distances_m(self, i: int, ids=None) -> np.ndarray:
        """Metres from image ``i`` to the images ``ids`` (default: every image), as every 25 m
        judgement between database images measures them (:func:`services.common.geo.distances_m`)."""
        from services.common.geo import distances_m

        ids = slice(None) if ids is None else np.asarray(ids, dtype=np.int64)
        return distances_m(
            self.lat[i],
            self.lon[i],
            self.east[i],
            self.north[i],
            self.zone[i],
            self.lat[ids],
            self.lon[ids],
            self.east[ids],
            self.north[ids],
            self.zone[ids],
        )

    @classmethod
    def from_records(cls, records: list[ImageRecord]) -> ImageTable:
        nan4, nan3 = (np.nan,) * 4, (np.nan,) * 3
        return cls(
            path=[r.path for r in records],
            lat=np.array([r.lat for r in records], dtype=np.float64),
            lon=np.array([r.lon for r in records], dtype=np.float64),
            east=np.array([r.east for r in records], dtype=np.float64),
            north=np.array([r.north for r in records], dtype=np.float64),
            zone=np.array([r.zone for r in records], dtype=np.int32),
            letter=[r.letter for r in records],
            heading=np.array([np.nan if r.heading is None else r.heading for r in records], dtype=np.float64),
            qvec=np.array([r.qvec or nan4 for r in records], dtype=np.float64).reshape(-1, 4),
            tvec=np.array([r.tvec or nan3 for r in records], dtype=np.float64).reshape(-1, 3),
            cameras=[r.camera for r in records],
        )

    def write_csv(self, path: Path) -> None:
        with open(path, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(IMAGE_COLUMNS)
            for i in range(len(self)):
                writer.writerow(
                    [
                        i,
                        self.path[i],
                        repr(float(self.lat[i])),
                        repr(float(self.lon[i])),
                        repr(float(self.east[i])),
                        repr(float(self.north[i])),
                        int(self.zone[i]),
                        self.letter[i],
                        "" if np.isnan(self.heading[i]) else repr(float(self.heading[i])),
                        *pose_and_camera_to_csv(self.qvec[i], self.tvec[i], self.cameras[i]),
                    ]
                )

    @classmethod
    def read_csv(cls, path: Path) -> ImageTable:
        records = []
        with open(path, newline="") as handle:
            for expected_id, row in enumerate(csv.DictReader(handle)):
                if int(row["id"]) != expected_id:
                    raise MapFormatError(
                        f"{path.name}: row ids must be 0..N-1 in order (row {expected_id} has id {row['id']})",
                        server_detail=str(path),
                    )
                pose = pose_from_csv(row)
                records.append(
                    ImageRecord(
                        path=row["path"],
                        lat=float(row["lat"]),
                        lon=float(row["lon"]),
                        east=float(row["east"]),
                        north=float(row["north"]),
                        zone=int(row["zone"]),
                        letter=row["letter"],
                        heading=float(row["heading"]) if row["heading"] else None,
                        qvec=pose[0] if pose else None,
                        tvec=pose[1] if pose else None,
                        camera=camera_from_csv(row),
                    )
                )
        return cls.from_records(records)


# --------------------------------------------------------------------------- writing


class MapWriter:
    """Stage a new map version and publish it atomically.

    >>> with MapWriter(maps_dir, "city") as writer:
    ...     writer.save_images(table); np.save(writer.dir / DescriptorSection.DESCRIPTORS_FILE, x)
    ...     writer.publish(manifest_fields)

    Leaving the block without :meth:`publish` (an exception, Ctrl-C) deletes the staging
    directory and leaves ``CURRENT`` as it was.
    """

    STAGING_PREFIX = ".staging-"

    def __init__(self, maps_dir: Path, name: str, version: str | None = None):
        self.map_dir = Path(maps_dir) / check_map_name(name)
        self.name = name
        self.version = new_version() if version is None else check_version_name(version)
        self.dir = self.map_dir / f"{self.STAGING_PREFIX}{self.version}-{os.getpid()}"
        self.published: Path | None = None

    def __enter__(self) -> MapWriter:
        if (self.map_dir / self.version).exists():
            raise FileExistsError(f"map {self.name} already has a version {self.version}")
        self._remove_abandoned_staging()
        self._made_map_dir = not self.map_dir.exists()
        self.dir.mkdir(parents=True)
        return self

    def _remove_abandoned_staging(self) -> None:
        """A build killed outright (SIGKILL, the OOM killer, a power cut) never reaches
        ``__exit__``: its staging directory, often gigabytes, would stay forever. The directory
        name ends with the builder's pid; one whose process is gone on this host is removed. A
        live pid (another build running now, or a reused pid) keeps its directory."""
        if not self.map_dir.is_dir():
            return
        for staging in self.map_dir.glob(f"{self.STAGING_PREFIX}*"):
            pid = staging.name.rpartition("-")[2]
            if not pid.isdigit() or _process_alive(int(pid)):
                continue
            log.warning("removing %s, left by a build (pid %s) that ended without cleaning up", staging, pid)
            shutil.rmtree(staging, ignore_errors=True)

    def __exit__(self, *exc) -> None:
        if self.published is None:
            shutil.rmtree(self.dir, ignore_errors=True)
            if self._made_map_dir:  # a first build that failed leaves no empty map folder behind
                with contextlib.suppress(OSError):  # not empty: a resumable build's chunks stay
                    self.map_dir.rmdir()

    def save_images(self, table: ImageTable) -> None:
        table.write_csv(self.dir / IMAGES_FILE)

    def publish(self, fields: dict[str, Any], make_current: bool = True) -> Manifest:
        files = {}
        for path in sorted(p for p in self.dir.rglob("*") if p.is_file()):
            files[str(path.relative_to(self.dir))] = {"sha256": sha256_file(path), "bytes": path.stat().st_size}
        if IMAGES_FILE not in files:
            raise MapFormatError("a map needs images.csv; call save_images() before publish()")
        manifest = Manifest(
            name=self.name,
            version=self.version,
            created_at=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            files=files,
            **fields,
        )
        _write_atomic(self.dir / MANIFEST_FILE, manifest.model_dump_json(indent=2).encode())
        _fsync_dir(self.dir)
        final = self.map_dir / self.version
        os.rename(self.dir, final)
        _fsync_dir(self.map_dir)
        self.published = final
        if make_current:
            set_current(self.map_dir.parent, self.name, self.version)
        return manifest


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def set_current(maps_dir: Path, name: str, version: str) -> None:
    """Point ``CURRENT`` at ``version`` atomically (also used to roll back)."""
    map_dir = Path(maps_dir) / check_map_name(name)
    if not (map_dir / check_version_name(version) / MANIFEST_FILE).is_file():
        raise MapNotFound(f"map {name} has no published version {version}")
    _write_atomic(map_dir / CURRENT_FILE, (version + "\n").encode())
    _fsync_dir(map_dir)


# --------------------------------------------------------------------------- reading


def maps_available(maps_dir: Path) -> str:
    """What a request that named no map, or an unknown one, is told about the maps it could name
    (by name: where they are is :func:`maps_dir_hint`'s, for the operator)."""
    names = list_map_names(maps_dir)
    if names:
        return f"maps available: {', '.join(names)}"
    return "no map is published yet"


def maps_dir_hint(maps_dir: Path) -> str:
    """Where the maps are and how one is published, for the server's operator only (an error's
    ``server_detail``, the log of ``vloc serve``): a client is never told the server's paths."""
    return f"maps directory {maps_dir}; publish one with `vloc build FOLDER --name NAME --maps-dir {maps_dir}`"


def _existing_map_name(name: str) -> str:
    """``name``, or not found: a map is looked up by it (a name no map can have is no map)."""
    try:
        return check_map_name(name)
    except ValueError as exc:
        raise MapNotFound(str(exc)) from None


def current_version(maps_dir: Path, name: str) -> str:
    _existing_map_name(name)
    pointer = Path(maps_dir) / name / CURRENT_FILE
    if not pointer.is_file():
        unpublished = list_versions(maps_dir, name)
        if unpublished:  # built with --no-publish: there, but no version is the map's
            raise MapNotFound(
                f"map '{name}' has no published version; its versions: {', '.join(unpublished)} "
                f"(name one with --version, or publish it: vloc publish {name} {unpublished[-1]})",
                map=name,
            )
        raise MapNotFound(
            f"unknown map '{name}'; {maps_available(maps_dir)}", server_detail=maps_dir_hint(maps_dir), map=name
        )
    version = pointer.read_text().strip()
    try:
        return check_version_name(version)
    except InvalidOption:  # written by hand or by something else than vloc: never followed outside the map
        raise MapFormatError(
            f"map {name}: its CURRENT names {quoted(version)}, which is not a version name", server_detail=str(pointer)
        ) from None


def list_map_names(maps_dir: Path) -> list[str]:
    root = Path(maps_dir)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / CURRENT_FILE).is_file())


def list_versions(maps_dir: Path, name: str) -> list[str]:
    """The map's built versions, published or not; none for a map that has no folder."""
    map_dir = Path(maps_dir) / check_map_name(name)
    if not map_dir.is_dir():
        return []
    return sorted(p.name for p in map_dir.iterdir() if not p.name.startswith(".") and (p / MANIFEST_FILE).is_file())


class MapArtifact:
    """A published map version opened for reading and validated."""

    def __init__(self, directory: Path, manifest: Manifest):
        self.dir = Path(directory)
        self.manifest = manifest
        self.images = ImageTable.read_csv(self.dir / IMAGES_FILE)
        if len(self.images) != manifest.counts.get("images"):
            raise MapFormatError(
                f"map {manifest.name}/{manifest.version}: images.csv has {len(self.images)} rows, "
                f"the manifest says {manifest.counts.get('images')}",
                server_detail=str(self.dir),
            )

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def version(self) -> str:
        return self.manifest.version

    def path(self, relpath: str) -> Path:
        if relpath not in self.manifest.files:
            raise MapFormatError(f"map {self.name}/{self.version} has no file {relpath}")
        return self.dir / relpath

    def descriptors(self) -> np.ndarray:
        """Database descriptors (N, D) float32, memory-mapped: they are paged in on demand."""
        return np.load(self.path(DescriptorSection.DESCRIPTORS_FILE), mmap_mode="r")

    @classmethod
    def open(cls, maps_dir: Path, name: str, version: str | None = None, verify: bool = True) -> MapArtifact:
        version = current_version(maps_dir, name) if version is None else check_version_name(version)
        directory = Path(maps_dir) / _existing_map_name(name) / version
        manifest_path = directory / MANIFEST_FILE
        if not manifest_path.is_file():
            raise MapNotFound(f"map {name} has no version {version}", map=name, version=version)
        try:
            manifest = Manifest.model_validate(json.loads(manifest_path.read_text()))
        except (ValueError, TypeError) as exc:
            raise MapFormatError(
                f"map {name}/{version}: {MANIFEST_FILE} is not a valid manifest: {exc}",
                server_detail=str(manifest_path),
            ) from None
        if manifest.format != FORMAT or manifest.format_version != FORMAT_VERSION:
            raise MapFormatError(
                f"map {name}/{version}: format {manifest.format} v{manifest.format_version} is not supported "
                f"(this vloc reads {FORMAT} v{FORMAT_VERSION}); rebuild the map with `vloc build`",
                server_detail=str(manifest_path),
            )
        for relpath, info in manifest.files.items():
            file = directory / relpath
            if not file.is_file():
                raise MapFormatError(f"map {name}/{version} is incomplete: {relpath} is missing")
            if file.stat().st_size != info["bytes"] or (verify and sha256_file(file) != info["sha256"]):
                raise MapFormatError(f"map {name}/{version} is corrupt: {relpath} does not match its checksum")
        return cls(directory, manifest)


# --------------------------------------------------------------------------- thumbnails


def read_thumbnail(artifact: MapArtifact, index: int) -> bytes:
    """The JPEG of database image ``index``, from the blob and offsets that
    :class:`index_builder.thumbnails.ThumbnailWriter` wrote. A loaded version whose folder was
    moved or deleted since (a roll-back by hand, a clean-up) is ``MapNotFound``, not a 500."""
    try:
        offsets = np.load(artifact.path(THUMBNAIL_OFFSETS_FILE), mmap_mode="r")
        if not 0 <= index < len(offsets) - 1:
            raise NotFound(f"map {artifact.name} has no image {index} (its ids are 0 to {len(offsets) - 2})")
        with open(artifact.path(THUMBNAILS_FILE), "rb") as handle:
            handle.seek(int(offsets[index]))
            return handle.read(int(offsets[index + 1] - offsets[index]))
    except FileNotFoundError as exc:
        raise MapNotFound(
            f"the files of map {artifact.name} version {artifact.version} are gone ({Path(exc.filename).name} "
            f"is missing): publish a version that is there (`vloc publish {artifact.name}` lists them)",
            map=artifact.name,
            version=artifact.version,
        ) from None
