import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from services.common.errors import ImageTooLarge, InvalidImage
from services.common.images import decode_image

LIMITS = dict(max_bytes=20 * 1024 * 1024, max_pixels=40_000_000)


def png_bomb(width: int, height: int) -> bytes:
    """A valid 8-bit greyscale PNG of ``width x height`` zeros, a few hundred KB on disk."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp = zlib.compressobj(9)
    row = b"\x00" * (width + 1)
    body = b"".join(comp.compress(row * 1000) for _ in range(height // 1000)) + comp.flush()
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
        + chunk(b"IDAT", body)
        + chunk(b"IEND", b"")
    )


def jpeg(rgb: np.ndarray, **save) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", **save)
    return buffer.getvalue()


def test_decodes_a_real_photo(shared_data):
    data = (shared_data / "pairs" / "sacre_coeur1.jpg").read_bytes()
    rgb = decode_image(data, **LIMITS)
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3 and min(rgb.shape[:2]) > 100


def test_exif_orientation_is_applied():
    rgb = np.zeros((40, 80, 3), np.uint8)
    rgb[:, :40] = 255  # left half white
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 CW on display
    out = decode_image(jpeg(rgb, exif=exif), **LIMITS)
    assert out.shape[:2] == (80, 40)
    assert out[:40].mean() > 200 and out[40:].mean() < 50  # white half now on top


def test_webp_and_png_decode():
    rgb = (np.random.default_rng(0).random((32, 48, 3)) * 255).astype(np.uint8)
    for fmt in ("PNG", "WEBP"):
        buffer = io.BytesIO()
        Image.fromarray(rgb).save(buffer, format=fmt, lossless=True)
        assert np.array_equal(decode_image(buffer.getvalue(), **LIMITS), rgb)


def test_empty_upload():
    with pytest.raises(InvalidImage, match="empty"):
        decode_image(b"", **LIMITS)


def test_text_file():
    with pytest.raises(InvalidImage, match="not an image"):
        decode_image(b"lat,lon\n1,2\n" * 20, **LIMITS)


def test_truncated_jpeg(shared_data):
    data = (shared_data / "pairs" / "sacre_coeur1.jpg").read_bytes()
    with pytest.raises(InvalidImage, match="truncated or corrupt"):
        decode_image(data[: len(data) // 2], **LIMITS)


def test_decompression_bomb_is_refused_from_the_header():
    bomb = png_bomb(20000, 20000)
    assert len(bomb) < 2_000_000
    with pytest.raises(ImageTooLarge, match="400000000 pixels"):
        decode_image(bomb, **LIMITS)
    # below Pillow's own guard, ours still refuses it before decoding
    with pytest.raises(ImageTooLarge, match="8000x8000"):
        decode_image(png_bomb(8000, 8000), **LIMITS)


def test_too_many_bytes():
    with pytest.raises(ImageTooLarge, match="limit is 100 bytes"):
        decode_image(b"\xff" * 101, max_bytes=100, max_pixels=10)


def test_unsupported_format():
    buffer = io.BytesIO()
    Image.new("RGB", (32, 32)).save(buffer, format="GIF")
    with pytest.raises(InvalidImage, match="GIF is not accepted"):
        decode_image(buffer.getvalue(), **LIMITS)


def png_strip(width: int, height: int) -> bytes:
    """A real PNG of random grey pixels, ``width x height``: small to send, extreme in shape."""
    buffer = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (height, width), dtype=np.uint8)).save(
        buffer, format="PNG"
    )
    return buffer.getvalue()


def test_extreme_aspect_ratio_is_refused_from_the_header():
    # 1.6 MP, well inside the pixel limit: the shape, not the size, is what a resize would blow up
    with pytest.raises(InvalidImage, match="aspect ratio of 6250:1; at most 20:1"):
        decode_image(png_strip(100_000, 16), **LIMITS)
    assert decode_image(png_strip(2000, 100), **LIMITS).shape == (100, 2000, 3)  # 20:1 still decodes


@pytest.mark.parametrize(
    "data,error",
    [
        (b"RIFF\x00\x00\x00\x00WEBPVP8 " + b"\x00" * 200, InvalidImage),  # WebP over garbage: OSError in open
        (b"RIFF\xff\xff\xff\x7fWEBPVP8X" + b"\xff" * 64, ImageTooLarge),  # its canvas header says 2^24 x 2^24
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 64, InvalidImage),  # a PNG signature without chunks
    ],
)
def test_garbage_behind_a_real_signature_is_refused(data, error):
    with pytest.raises(error):
        decode_image(data, **LIMITS)
