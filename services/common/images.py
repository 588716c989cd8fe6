"""Decoding untrusted uploads into RGB arrays, with limits checked before any pixel is decoded."""

from __future__ import annotations

import io
import warnings

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from services.common.errors import ImageTooLarge, InvalidImage

ACCEPTED_FORMATS = {"JPEG", "PNG", "WEBP"}
# wider than any camera frame or stitched panorama strip: such an image is a strip of pixels,
# and resizing it for a model multiplies its size (a 16 x 100,000 PNG is 1.6 MP, at shorter
# side 512 it would be 1.6 G)
MAX_ASPECT_RATIO = 20


def decode_image(data: bytes, max_bytes: int, max_pixels: int) -> np.ndarray:
    """Decode JPEG/PNG/WebP bytes to an ``HxWx3`` uint8 RGB array, EXIF orientation applied.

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
    try:
        with warnings.catch_warnings():
            # Pillow warns (and above 2x its own limit raises) on huge images; we apply our limit
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
    except UnidentifiedImageError:
        raise InvalidImage("the upload is not an image Pillow recognises; send a JPEG, PNG or WebP photo") from None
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
        previous = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None  # our own limit was checked above
        try:
            img.load()
        finally:
            Image.MAX_IMAGE_PIXELS = previous
        img = ImageOps.exif_transpose(img)
        rgb = img.convert("RGB")
    except Exception as exc:  # noqa: BLE001 - decoders raise OSError, SyntaxError, ValueError, struct.error, ...
        raise InvalidImage(f"the {img.format} data is truncated or corrupt ({exc}); re-export the photo") from None
    return np.asarray(rgb, dtype=np.uint8)


def read_image_file(path, max_pixels: int = 200_000_000) -> np.ndarray:
    """Decode an image file from disk (a dataset image) with the same rules as uploads."""
    with open(path, "rb") as handle:
        data = handle.read()
    return decode_image(data, max_bytes=len(data) + 1, max_pixels=max_pixels)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def encode_png(rgb: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    return buffer.getvalue()
