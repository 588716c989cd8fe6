"""Readers for geotagged image collections.

Supported inputs (see DESIGN.md, "Inputs the builder reads"):

* the VPR file-name convention ``@east@north@zone@letter@lat@lon@pano@tile@heading@...@.jpg``,
  parsed from the basename, optionally listed in ``<folder>_images_paths.txt``;
* a CSV ``path,lat,lon[,heading]`` (extra columns are kept as pose/intrinsics);
* EXIF GPS tags inside the images.

A malformed name or row never stops a load: it is reported with the file and the reason in
``Dataset.problems`` and the rest loads.
"""

from __future__ import annotations

import csv
import io
import math
import os
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path

from services.common.errors import DatasetError
from services.common.geo import latlon_to_utm, utm_to_latlon

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".webp"}
# photo formats a collection may hold that vloc does not decode: each reported, not passed over
UNREAD_PHOTO_SUFFIXES = {
    ".heic": "HEIC",
    ".heif": "HEIF",
    ".avif": "AVIF",
    ".tif": "TIFF",
    ".tiff": "TIFF",
    ".bmp": "BMP",
    ".gif": "GIF",
    ".dng": "raw (DNG)",
    ".cr2": "raw (CR2)",
    ".cr3": "raw (CR3)",
    ".nef": "raw (NEF)",
    ".arw": "raw (ARW)",
    ".raf": "raw (RAF)",
    ".orf": "raw (ORF)",
    ".rw2": "raw (RW2)",
}
UNREAD_FORMAT = "is not a format vloc reads"
HIDDEN_NOT_READ = "hidden or system folders and files not read"
# what file managers and NAS boxes keep beside the photos: thumbnails, deleted files, AppleDouble
SYSTEM_FOLDERS = {"@eaDir", "#recycle", "$RECYCLE.BIN", "System Volume Information"}


@dataclass
class ImageRecord:
    """One geotagged image. ``path`` is relative to the dataset root."""

    path: str
    lat: float
    lon: float
    east: float
    north: float
    zone: int
    letter: str
    heading: float | None = None
    note: str = ""
    timestamp: float | None = None  # seconds; orders a traversal (services.common.sequences)
    sequence: str = ""  # which traversal the image belongs to, when a dataset has several
    # optional 6-DoF pose, COLMAP convention (world-to-camera quaternion wxyz + translation)
    qvec: tuple[float, float, float, float] | None = None
    tvec: tuple[float, float, float] | None = None
    camera: dict | None = None  # {"model": "PINHOLE", "width": W, "height": H, "params": [...]}

    @classmethod
    def from_latlon(cls, path: str, lat: float, lon: float, **extra) -> ImageRecord:
        coord = latlon_to_utm(lat, lon)
        return cls(path, lat, lon, coord.east, coord.north, coord.zone, coord.letter, **extra)


@dataclass
class Problem:
    file: str
    reason: str

    def __str__(self) -> str:
        return f"{self.file}: {self.reason}"


@dataclass
class Dataset:
    root: Path
    records: list[ImageRecord] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    source: str = ""

    def __len__(self) -> int:
        return len(self.records)

    def subset(self, rows) -> Dataset:
        """The records at ``rows`` (a caller's split of a query set), same root; the problems
        stay with the whole set they were found in."""
        return Dataset(root=self.root, records=[self.records[i] for i in rows], source=self.source)


def _opt_float(text: str) -> float | None:
    text = text.strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        hint = ": write decimals with '.', not ','" if "," in text else ""
        raise ValueError(f"'{text}' is not a number{hint}") from None
    if not math.isfinite(value):
        raise ValueError(f"'{text}' is not a finite number")
    return value


VPR_NAME_PROBLEM = "expected '@'-separated fields"  # a name not in the convention at all (EXIF may geotag it)


def parse_vpr_name(relpath: str) -> ImageRecord:
    """Parse a VPR-convention file name (basename only). Raises ValueError with the reason."""
    name = Path(relpath).name
    fields = name.split("@")
    if len(fields) < 7:
        raise ValueError(f"{VPR_NAME_PROBLEM} (east@north@zone@letter@lat@lon...), got {len(fields) - 1}")
    east, north = _opt_float(fields[1]), _opt_float(fields[2])
    zone_text, letter = fields[3].strip(), fields[4].strip()
    lat, lon = _opt_float(fields[5]), _opt_float(fields[6])
    heading = _opt_float(fields[9]) if len(fields) > 9 else None
    note = fields[14] if len(fields) > 14 else ""
    timestamp = _opt_float(fields[13]) if len(fields) > 13 else None
    if lat is not None and lon is not None:
        record = ImageRecord.from_latlon(relpath, lat, lon, heading=heading, note=note, timestamp=timestamp)
        if east is not None and north is not None and zone_text:
            # keep the file's own UTM values: they are what the published ground truth uses
            record.east, record.north, record.zone = east, north, int(zone_text)
            record.letter = letter or record.letter
        return record
    if east is not None and north is not None and zone_text and letter:
        lat, lon = utm_to_latlon(east, north, int(zone_text), letter)
        return ImageRecord(
            relpath, lat, lon, east, north, int(zone_text), letter, heading=heading, note=note, timestamp=timestamp
        )
    raise ValueError("neither lat/lon (fields 5, 6) nor UTM east/north/zone/letter (fields 1-4) are given")


def _listing(folder: Path) -> Path:
    return folder.parent / f"{folder.name}_images_paths.txt"


def _list_images(folder: Path) -> tuple[list[str], list[Problem]]:
    """The listing file's entries, or every image name under ``folder``: symlinked folders
    followed (each real folder once, so a link loop ends), broken links kept so that the
    reader reports them (``rglob`` followed no folder link and dropped broken ones unsaid).
    Beside them, the problems of what is not read: photos of a format vloc does not decode
    (HEIC, raw, ...), each named, and hidden or system folders and files (``.thumbnails``,
    ``.Trash-1000``, ``@eaDir``, macOS's ``._`` twins), one line for all of them."""
    listing = _listing(folder)
    if listing.is_file():
        lines = [line.strip() for line in listing.read_text().splitlines()]
        return [line for line in lines if line and not line.startswith("#")], []
    found, unread, hidden, seen = [], [], [], set()
    for root, dirs, files in os.walk(folder, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        here = Path(root)
        for d in [d for d in dirs if d.startswith(".") or d in SYSTEM_FOLDERS]:
            hidden.append(str((here / d).relative_to(folder)) + "/")
        dirs[:] = sorted(d for d in dirs if not (d.startswith(".") or d in SYSTEM_FOLDERS))
        for name in files:
            relpath, suffix = str((here / name).relative_to(folder)), Path(name).suffix.lower()
            if name.startswith("."):
                if suffix in IMAGE_SUFFIXES or suffix in UNREAD_PHOTO_SUFFIXES:
                    hidden.append(relpath)
            elif suffix in IMAGE_SUFFIXES:
                found.append(relpath)
            elif suffix in UNREAD_PHOTO_SUFFIXES:
                unread.append(
                    Problem(
                        relpath,
                        f"{UNREAD_PHOTO_SUFFIXES[suffix]} {UNREAD_FORMAT}: convert it to JPEG (or PNG, WebP)",
                    )
                )
    problems = sorted(unread, key=lambda p: p.file)
    if hidden:
        shown = ", ".join(sorted(hidden)[:3]) + (f" and {len(hidden) - 3} more" if len(hidden) > 3 else "")
        problems.append(Problem(shown, f"{len(hidden)} {HIDDEN_NOT_READ} (thumbnails, trash, metadata)"))
    return sorted(found), problems


def read_vpr_folder(folder: Path) -> Dataset:
    folder = Path(folder)
    dataset = Dataset(root=folder, source="vpr-names")
    listed = _listing(folder).is_file()
    images, dataset.problems = _list_images(folder)
    for relpath in images:
        try:
            if not (folder / relpath).is_file():  # a listing file's entry, or a broken link
                raise ValueError(
                    f"listed in {folder.name}_images_paths.txt, but there is no such file in {folder}"
                    if listed
                    else "a broken link: it points to no file"
                )
            dataset.records.append(parse_vpr_name(relpath))
        except ValueError as exc:
            dataset.problems.append(Problem(relpath, str(exc)))
    return dataset


CSV_POSE_COLUMNS = ("qw", "qx", "qy", "qz", "tx", "ty", "tz")
CSV_CAMERA_COLUMNS = ("camera_model", "width", "height", "params")  # params space-separated
# what a database CSV holds (read_csv also reads timestamp and sequence; write_csv writes these)
CSV_COLUMNS = ("path", "lat", "lon", "heading", *CSV_POSE_COLUMNS, *CSV_CAMERA_COLUMNS)


def pose_from_csv(row: dict) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """A CSV row's (qvec, tvec), None unless every pose column is filled."""
    if not all(row.get(c) for c in CSV_POSE_COLUMNS):
        return None
    values = [float(row[c]) for c in CSV_POSE_COLUMNS]
    return tuple(values[:4]), tuple(values[4:])


def camera_from_csv(row: dict) -> dict | None:
    """A CSV row's camera (``ImageRecord.camera``'s form), None when it names no model."""
    if not row.get("camera_model"):
        return None
    return {
        "model": row["camera_model"],
        "width": int(row["width"]),
        "height": int(row["height"]),
        "params": [float(v) for v in row["params"].split()],
    }


def pose_and_camera_to_csv(qvec, tvec, camera: dict | None) -> list[str]:
    """The pose and camera columns of one image, blank where it has none (a pose with a missing
    or non-finite value is none); :func:`pose_from_csv` and :func:`camera_from_csv` read them
    back exactly (floats by ``repr``)."""
    values = [float(v) for v in (*(qvec if qvec is not None else ()), *(tvec if tvec is not None else ()))]
    has_pose = len(values) == len(CSV_POSE_COLUMNS) and all(math.isfinite(v) for v in values)
    pose = [repr(v) for v in values] if has_pose else [""] * len(CSV_POSE_COLUMNS)
    cam = camera or {}
    size = [str(cam[k]) if k in cam else "" for k in ("width", "height")]
    return [*pose, cam.get("model", ""), *size, " ".join(repr(float(v)) for v in cam.get("params", []))]


def write_csv(csv_path: Path, records: list[ImageRecord]) -> None:
    """A database CSV of ``records`` (:data:`CSV_COLUMNS`) that :func:`read_csv` reads back."""
    with open(csv_path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(CSV_COLUMNS)
        for r in records:
            heading = "" if r.heading is None else repr(float(r.heading))
            columns = pose_and_camera_to_csv(r.qvec, r.tvec, r.camera)
            writer.writerow([r.path, repr(float(r.lat)), repr(float(r.lon)), heading, *columns])


CSV_ALIASES = {
    "filename": "path",
    "file": "path",
    "image": "path",
    "latitude": "lat",
    "longitude": "lon",
    "lng": "lon",
    "long": "lon",
}


def _existing_spelling(root: Path, path: str) -> str:
    """``path`` as the file is named under ``root``: as written, or in the other Unicode
    normal form (macOS writes 'é' as 'e' and a combining accent, a CSV typed elsewhere as one
    character; the two look alike and differ byte for byte). ValueError when neither exists."""
    for form in (path, unicodedata.normalize("NFC", path), unicodedata.normalize("NFD", path)):
        if (root / form).is_file():
            return form
    raise ValueError(f"image {path} not found under {root}")


def read_csv(csv_path: Path, image_root: Path | None = None) -> Dataset:
    """CSV with a header containing ``path,lat,lon`` and optionally ``heading``, ``timestamp``
    (seconds) and ``sequence`` (a traversal's name, see :mod:`services.common.sequences`), the pose
    columns ``qw,qx,qy,qz,tx,ty,tz`` and ``camera_model,width,height,params`` (params
    space-separated)."""
    csv_path = Path(csv_path)
    dataset = Dataset(root=Path(image_root) if image_root else csv_path.parent, source="csv")
    try:
        # utf-8-sig: a spreadsheet's "CSV UTF-8" starts with a byte-order mark, which made the
        # first column's name "\ufeffpath"
        text = csv_path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        line = csv_path.read_bytes()[: exc.start].count(b"\n") + 1
        raise DatasetError(
            f"{csv_path}:{line}: not UTF-8 (byte 0x{exc.object[exc.start]:02x}): save it as UTF-8 "
            '(a spreadsheet\'s "CSV UTF-8")'
        ) from None
    first_line = text.split("\n", 1)[0]
    # the delimiter of the header: a European spreadsheet writes ';' (its decimals take ',')
    delimiter = max(",;\t", key=first_line.count)
    reader = csv.DictReader(io.StringIO(text, newline=""), delimiter=delimiter)
    header = reader.fieldnames or []
    # column names as people write them: spaces, capitals, and the common longer names
    reader.fieldnames = [CSV_ALIASES.get(name.strip().lower(), name.strip().lower()) for name in header]
    missing = {"path", "lat", "lon"} - set(reader.fieldnames)
    if missing:
        raise DatasetError(
            f"{csv_path}: the header {first_line.strip()!r} lacks column(s) {sorted(missing)}; expected "
            "path,lat,lon[,heading] (or filename, latitude, longitude), separated by ',' or ';'"
        )
    for line_no, row in enumerate(reader, start=2):
        where = f"{csv_path.name}:{line_no}"
        try:
            lat, lon = _opt_float(row["lat"] or ""), _opt_float(row["lon"] or "")
            if lat is None or lon is None or not row["path"]:
                raise ValueError("path, lat and lon are required")
            row["path"] = _existing_spelling(dataset.root, row["path"])
            extra: dict = {
                "heading": _opt_float(row.get("heading") or ""),
                "timestamp": _opt_float(row.get("timestamp") or ""),
                "sequence": row.get("sequence") or "",
            }
            if pose := pose_from_csv(row):
                extra["qvec"], extra["tvec"] = pose
            extra["camera"] = camera_from_csv(row)
            dataset.records.append(ImageRecord.from_latlon(row["path"], lat, lon, **extra))
        except (ValueError, KeyError, TypeError) as exc:
            dataset.problems.append(Problem(where, str(exc)))
    return dataset


def _exif_ascii(value) -> str:
    """An EXIF ASCII tag as text: Pillow gives str or bytes, writers pad with NULs or spaces."""
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    return str(value or "").strip("\x00 ")


def _gps_degrees(values, ref, axis: str, hemispheres: str) -> float:
    """A GPS coordinate tag (degrees, minutes, seconds as rationals; writers also give degrees
    alone or degrees and decimal minutes) and its reference letter, as signed degrees; a
    ValueError names what is wrong with a tag a camera or tool wrote badly."""
    parts = [float(v) for v in (values if isinstance(values, tuple | list) else (values,))]
    if not 1 <= len(parts) <= 3 or not all(math.isfinite(v) for v in parts):
        raise ValueError(f"EXIF GPS {axis} {values!r} is empty or not degrees[, minutes[, seconds]] (0/0: no fix)")
    if any(not 0 <= v < 60 for v in parts[1:]):
        raise ValueError(f"EXIF GPS {axis} {values!r} has minutes or seconds outside [0, 60)")
    letter = _exif_ascii(ref).upper()
    if letter not in tuple(hemispheres):  # (a str: '' is in every one)
        raise ValueError(
            f"EXIF GPS {axis} has no {'/'.join(hemispheres)} reference ({ref!r}): its hemisphere is unknown"
        )
    degrees = sum(v / 60**i for i, v in enumerate(parts))
    return -degrees if letter in ("S", "W") else degrees


def _exif_gps(path: Path) -> tuple[float, float] | None:
    from PIL import Image

    with Image.open(path) as img:
        gps = img.getexif().get_ifd(0x8825)  # GPSInfo IFD
    if not gps or 2 not in gps or 4 not in gps:
        return None
    status = gps.get(9)  # GPSStatus: A measurement in progress, V measurement void
    if _exif_ascii(status) == "V":
        raise ValueError("EXIF GPS status is V (void): the camera had no fix")
    lat = _gps_degrees(gps[2], gps.get(1), "latitude", "NS")
    lon = _gps_degrees(gps[4], gps.get(3), "longitude", "EW")
    if lat == 0.0 and lon == 0.0:
        raise ValueError("EXIF GPS 0, 0: what a camera without a fix writes, not a place")
    return lat, lon


def read_exif_folder(folder: Path, relpaths: list[str] | None = None) -> Dataset:
    """The images under ``folder`` (or only ``relpaths``) by their EXIF GPS tags."""
    folder = Path(folder)
    dataset = Dataset(root=folder, source="exif")
    if relpaths is None:
        relpaths, dataset.problems = _list_images(folder)
    for relpath in relpaths:
        try:
            latlon = _exif_gps(folder / relpath)
            if latlon is None:
                raise ValueError("no EXIF GPS latitude/longitude")
            dataset.records.append(ImageRecord.from_latlon(relpath, *latlon))
        except (OSError, ValueError, ZeroDivisionError, TypeError, IndexError) as exc:
            dataset.problems.append(Problem(relpath, str(exc)))
    return dataset


def _with_exif_reason(problem: Problem, exif: Dataset) -> Problem:
    """A file neither its name nor its EXIF geotags: both reasons."""
    if not problem.reason.startswith(VPR_NAME_PROBLEM):
        return problem
    return Problem(problem.file, f"{problem.reason}; its EXIF: {_exif_reason(exif, problem.file)}")


def _exif_reason(exif: Dataset | None, file: str) -> str:
    """Why ``file``'s EXIF gave no coordinates (none, or GPS tags out of range or not finite)."""
    reasons = {p.file: p.reason for p in exif.problems} if exif is not None else {}
    return reasons.get(file, "no EXIF GPS")


def load_dataset(source: Path | Dataset, image_root: Path | None = None) -> Dataset:
    """Pick the reader from what ``source`` is: a CSV file, or a folder of images whose names
    follow the VPR convention, or (when none does) whose EXIF carries GPS; a :class:`Dataset`
    already read (a split of one, say) is itself."""
    if isinstance(source, Dataset):
        return source
    source = Path(source)
    if not source.exists():
        raise DatasetError(f"{source} does not exist")
    if source.is_file():
        if source.suffix.lower() != ".csv":
            raise DatasetError(f"{source}: expected a .csv file or a folder of images")
        dataset = read_csv(source, image_root)
        if not dataset.records:
            first = dataset.problems[0] if dataset.problems else None
            raise DatasetError(
                f"{source}: none of its {len(dataset.problems)} rows is usable"
                + (f"; the first, {first.file}: {first.reason}" if first else " (it has a header and no rows)")
            )
        return dataset
    if image_root is not None:  # a folder's images are the folder's: the root would be dropped without a word
        raise DatasetError(f"--image-root {image_root} is where a CSV's paths start; {source} is a folder, not a CSV")
    dataset = read_vpr_folder(source)
    exif = None
    if not dataset.records:
        exif = read_exif_folder(source)
        if exif.records:
            return exif
    elif misnamed := [p.file for p in dataset.problems if p.reason.startswith(VPR_NAME_PROBLEM)]:
        # a folder of both: the photos not named by the convention may carry EXIF GPS (one
        # VPR-named file among a phone's photos dropped every one of them)
        exif = read_exif_folder(source, misnamed)
        if exif.records:
            found = {r.path for r in exif.records}
            kept = [p for p in dataset.problems if p.file not in found]
            return Dataset(
                source,
                sorted(dataset.records + exif.records, key=lambda r: r.path),
                [_with_exif_reason(p, exif) for p in kept],
                "vpr-names+exif",
            )
    if not dataset.records:
        readable = [p for p in dataset.problems if UNREAD_FORMAT not in p.reason and HIDDEN_NOT_READ not in p.reason]
        if not readable:
            unread = f"; not read: {dataset.problems[0]}" if dataset.problems else ""
            raise DatasetError(
                f"{source}: no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in it or its subfolders{unread}"
            )
        first = readable[0]
        raise DatasetError(
            f"{source}: none of its {len(readable)} images is geotagged. vloc reads coordinates from the "
            "file names (@east@north@zone@letter@lat@lon@...@.jpg, the VPR datasets' convention), from EXIF GPS, "
            f"or from a CSV with columns {','.join(CSV_COLUMNS[:3])} given instead of the folder. "
            f"The first, {first.file}: {first.reason}; its EXIF: {_exif_reason(exif, first.file)}"
        )
    return dataset
