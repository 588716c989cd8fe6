"""Decoding untrusted uploads into RGB arrays, with limits checked before any pixel is decoded,
and the camera's focal length from their EXIF tags."""

from __future__ import annotations

import io
import math
import threading
import warnings
from dataclasses import dataclass

import numpy as np
from PIL import ExifTags, Image, ImageOps, UnidentifiedImageError

from services.common.errors import ImageTooLarge, InvalidImage
from services.common.geometry import Camera

ACCEPTED_FORMATS = {"JPEG", "PNG", "WEBP"}
# wider than any camera frame or stitched panorama strip: such an image is a strip of pixels,
# and resizing it for a model multiplies its size (a 16 x 100,000 PNG is 1.6 MP, at shorter
# side 512 it would be 1.6 G)
MAX_ASPECT_RATIO = 20

# the diagonal of the 36 x 24 mm film frame: a 35 mm-equivalent focal length is the focal length
# that gives the photo's diagonal field of view on that frame (the crop-factor convention)
FILM_35MM_DIAGONAL_MM = math.hypot(36.0, 24.0)
# FocalPlaneResolutionUnit: 2 inch, 3 centimetre (EXIF 2.3; 4 and 5 are the later mm and um)
MM_PER_RESOLUTION_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
# an EXIF focal length outside these long sides is no lens that PnP could use (pose/pnp.py
# refuses estimated focal lengths outside 0.25-10 long sides for the same reason)
EXIF_FOCAL_LONG_SIDES = (0.25, 10.0)


@dataclass(frozen=True)
class ExifFocal:
    """The focal length in pixels of the decoded image, from its EXIF tags; ``basis`` names the
    tags and values it came from."""

    focal_px: float
    basis: str

    def camera(self, width: int, height: int) -> Camera:
        """A SIMPLE_PINHOLE camera for the ``width`` x ``height`` image, principal point at the
        centre (EXIF has none) and no distortion."""
        return Camera("SIMPLE_PINHOLE", width, height, (self.focal_px, width / 2, height / 2))


@dataclass(frozen=True)
class DecodedImage:
    rgb: np.ndarray  # HxWx3 uint8, EXIF orientation applied
    exif_focal: ExifFocal | None  # None when the EXIF does not give a usable focal length


def _positive(value) -> float | None:
    try:
        number = float(value)  # Pillow's IFDRational with a zero denominator is nan
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def exif_focal_length(img: Image.Image) -> ExifFocal | None:
    """The focal length in pixels from the EXIF of ``img`` (as stored, before orientation: a
    focal length in pixels does not change when the image is turned). Preferred: FocalLength
    (mm) times FocalPlaneXResolution (pixels per unit of the sensor, for the image of
    PixelXDimension pixels, rescaled to this one); else FocalLengthIn35mmFilm over the 35 mm
    frame's diagonal times this image's. None when neither is there, or the value is no lens."""
    try:
        ifd = img.getexif().get_ifd(ExifTags.IFD.Exif)
    except Exception:  # noqa: BLE001 - corrupt EXIF is no reason to refuse the photo: it has no focal
        return None
    width, height = img.size
    tags = ExifTags.Base
    focal_mm = _positive(ifd.get(tags.FocalLength))
    resolution = _positive(ifd.get(tags.FocalPlaneXResolution))
    unit_mm = MM_PER_RESOLUTION_UNIT.get(ifd.get(tags.FocalPlaneResolutionUnit, 2))
    found = None
    if focal_mm and resolution and unit_mm:
        reference_width = _positive(ifd.get(tags.ExifImageWidth)) or width  # PixelXDimension
        focal_px = focal_mm * resolution / unit_mm * width / reference_width
        found = ExifFocal(
            focal_px, f"FocalLength {focal_mm:g} mm, FocalPlaneXResolution {resolution / unit_mm:g} px/mm"
        )
    equivalent_mm = _positive(ifd.get(tags.FocalLengthIn35mmFilm))
    if found is None and equivalent_mm:
        focal_px = equivalent_mm / FILM_35MM_DIAGONAL_MM * math.hypot(width, height)
        found = ExifFocal(focal_px, f"FocalLengthIn35mmFilm {equivalent_mm:g} mm")
    low, high = EXIF_FOCAL_LONG_SIDES
    if found is None or not low <= found.focal_px / max(width, height) <= high:
        return None
    return found


def decode_image(data: bytes, max_bytes: int, max_pixels: int) -> np.ndarray:
    """:func:`decode_photo`'s pixels."""
    return decode_photo(data, max_bytes, max_pixels).rgb


# the ISO base media file's 'ftyp' brands of HEIF stills (HEIC, its image sequences) and AVIF
HEIF_BRANDS = {b"heic", b"heix", b"hevc", b"hevx", b"heim", b"heis", b"mif1", b"msf1", b"avif", b"avis"}


def is_heif(source) -> bool:
    """Whether a file-like object (rewound) or a path holds a HEIF/AVIF image by its header."""
    try:
        if hasattr(source, "read"):
            source.seek(0)
            head = source.read(12)
        else:
            with open(source, "rb") as handle:
                head = handle.read(12)
    except OSError:
        return False
    return head[4:8] == b"ftyp" and head[8:12] in HEIF_BRANDS


def open_checked(source, max_pixels: int) -> Image.Image:
    """The image opened from its header alone (a file-like object or a path; no pixel decoded),
    checked as :func:`decode_photo` checks it: a format vloc accepts, at most ``max_pixels``, at
    least 16x16, a bounded aspect ratio. :class:`InvalidImage` or :class:`ImageTooLarge`."""
    try:
        with warnings.catch_warnings():
            # Pillow warns (and above 2x its own limit raises) on huge images; we apply our limit
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(source)
    except UnidentifiedImageError:
        if is_heif(source):
            raise InvalidImage(
                "a HEIC/HEIF (or AVIF) photo, which vloc does not read: convert it to JPEG (phones can save "
                "JPEG: on an iPhone, Settings > Camera > Formats > Most Compatible)"
            ) from None
        raise InvalidImage("not an image Pillow recognises; send a JPEG, PNG or WebP photo") from None
    except Image.DecompressionBombError as exc:  # Pillow's own guard, at twice its default limit
        raise ImageTooLarge(
            f"the image header announces a decompression bomb ({exc}); the limit is {max_pixels} "
            "pixels. Downscale it before sending."
        ) from None
    except Exception as exc:  # noqa: BLE001 - a parser of untrusted bytes: whatever it raises, the bytes are bad
        raise InvalidImage(f"the image header is corrupt ({type(exc).__name__}: {exc}); re-export the photo") from None
    if img.format not in ACCEPTED_FORMATS:
        raise InvalidImage(f"image format {img.format} is not accepted; send JPEG, PNG or WebP")
    width, height = img.size
    if width * height > max_pixels:
        raise ImageTooLarge(
            f"the image is {width}x{height} = {width * height} pixels; the limit is {max_pixels}. "
            "Downscale it before sending.",
            width=width,
            height=height,
            limit_pixels=max_pixels,
        )
    if width < 16 or height < 16:
        raise InvalidImage(f"the image is {width}x{height}; at least 16x16 pixels are needed")
    if max(width, height) > MAX_ASPECT_RATIO * min(width, height):
        raise InvalidImage(
            f"the image is {width}x{height}, an aspect ratio of {max(width, height) / min(width, height):.0f}:1; "
            f"at most {MAX_ASPECT_RATIO}:1 is accepted. Crop it to the part that shows the place.",
            width=width,
            height=height,
            max_aspect_ratio=MAX_ASPECT_RATIO,
        )
    return img


def check_image_file(path, max_pixels: int = 200_000_000) -> None:
    """What a build checks of every image before it extracts one (the file's own OSError, say
    permission, raised as it is): :func:`open_checked` on its header, then every byte of its
    pixel data decoded as :func:`decode_photo` decodes it, a JPEG at an eighth of its size (its
    whole entropy-coded data is still read: 0.7x the time of a full decode), so that a file cut
    short past its header (an interrupted copy) is skipped with its reason, not the build
    stopped when the extraction reaches it."""
    with open(path, "rb") as handle:
        data = handle.read()
    img = open_checked(io.BytesIO(data), max_pixels)
    if img.format == "JPEG":
        img.draft("RGB", (max(1, img.width // 8), max(1, img.height // 8)))
    _load_pixels(img, data)


def _load_pixels(img: Image.Image, data: bytes) -> None:
    """Decode ``img`` (opened by :func:`open_checked` from ``data``); :class:`InvalidImage` if
    the data is damaged."""
    if img.format == "PNG":
        # load() checks no IDAT checksum: a PNG whose pixel data is damaged would decode, silently,
        # with rows of garbage or black; verify() checks every chunk's CRC (no decompression)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                Image.open(io.BytesIO(data)).verify()
        except Exception as exc:  # noqa: BLE001 - whatever the checker raises, the bytes are bad
            raise InvalidImage(f"the PNG data is corrupt ({exc}); re-export the photo") from None
    try:
        if img.format == "WEBP":  # the one decoder that applies Pillow's pixel limit again; ours was checked
            with _PILLOW_LIMIT_LIFTED:
                previous, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
                try:
                    img.load()
                finally:
                    Image.MAX_IMAGE_PIXELS = previous
        else:
            img.load()
    except Exception as exc:  # noqa: BLE001 - decoders raise OSError, SyntaxError, ValueError, struct.error, ...
        raise InvalidImage(f"the {img.format} data is truncated or corrupt ({exc}); re-export the photo") from None


# Pillow's limit is a module global: two threads lifting and restoring it at once could leave it
# lifted for every later image of the process
_PILLOW_LIMIT_LIFTED = threading.Lock()


def decode_photo(data: bytes, max_bytes: int, max_pixels: int) -> DecodedImage:
    """Decode JPEG/PNG/WebP bytes to an ``HxWx3`` uint8 RGB array, EXIF orientation applied,
    and the focal length its EXIF gives (:func:`exif_focal_length`).

    Raises :class:`InvalidImage` (empty, not an image, unsupported format, truncated) or
    :class:`ImageTooLarge` (too many bytes, or a header announcing more than ``max_pixels``:
    the decompression-bomb case, rejected from the header alone).
    """
    if not data:
        raise InvalidImage("the upload is empty: send the bytes of a JPEG, PNG or WebP photo")
    if len(data) > max_bytes:
        raise ImageTooLarge(
            f"the upload is {len(data)} bytes; the limit is {max_bytes} bytes. "
            "Resize or recompress the photo (1-2 megapixels is plenty for localization).",
            size_bytes=len(data),
            limit_bytes=max_bytes,
        )
    img = open_checked(io.BytesIO(data), max_pixels)
    _load_pixels(img, data)
    try:
        focal = exif_focal_length(img)
        img = ImageOps.exif_transpose(img)
        rgb = img.convert("RGB")
    except Exception as exc:  # noqa: BLE001 - decoders raise OSError, SyntaxError, ValueError, struct.error, ...
        raise InvalidImage(f"the {img.format} data is truncated or corrupt ({exc}); re-export the photo") from None
    return DecodedImage(np.asarray(rgb, dtype=np.uint8), focal)


# EXIF orientations that turn the picture a quarter: its decoded height is the stored width
QUARTER_TURNS = (5, 6, 7, 8)
EXIF_ORIENTATION = 0x0112


def image_file_size(path) -> tuple[int, int]:
    """(height, width) of an image file as :func:`read_image_file` decodes it (EXIF orientation
    applied), read from its header without decoding a pixel."""
    with Image.open(path) as img:
        width, height = img.size
        if img.getexif().get(EXIF_ORIENTATION) in QUARTER_TURNS:
            width, height = height, width
    return height, width


def read_image_file(path, max_pixels: int = 200_000_000) -> np.ndarray:
    """Decode an image file from disk (a dataset image) with the same rules as uploads."""
    return read_photo_file(path, max_pixels).rgb


def read_photo_file(path, max_pixels: int = 200_000_000) -> DecodedImage:
    """:func:`read_image_file` with the EXIF focal length (a query photo read by ``vloc eval``)."""
    with open(path, "rb") as handle:
        data = handle.read()
    return decode_photo(data, max_bytes=len(data) + 1, max_pixels=max_pixels)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def encode_png(rgb: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    return buffer.getvalue()
