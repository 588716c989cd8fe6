import io
import math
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


# --------------------------------------------------------------------------- EXIF focal length


def with_exif(path, orientation: int | None = None, **tags) -> bytes:
    """A real fixture photo re-saved with the given Exif-IFD tags (``ExifTags.Base`` names)."""
    from PIL import ExifTags

    exif = Image.Exif()
    if orientation is not None:
        exif[ExifTags.Base.Orientation] = orientation
    ifd = exif.get_ifd(ExifTags.IFD.Exif)
    for name, value in tags.items():
        ifd[ExifTags.Base[name]] = value
    buffer = io.BytesIO()
    Image.open(path).save(buffer, format="JPEG", quality=95, exif=exif)
    return buffer.getvalue()


def test_no_fixture_photo_has_an_exif_focal_length(shared_data):
    """Why the tests below write their own tags: the fixtures' Flickr and LightGlue JPEGs carry none."""
    from services.common.images import decode_photo

    photos = sorted((shared_data / "pairs").glob("*")) + sorted((shared_data / "landmarks").glob("*/*.jpg"))
    assert len(photos) == 27
    assert all(decode_photo(p.read_bytes(), **LIMITS).exif_focal is None for p in photos)


def test_a_35mm_equivalent_focal_length_gives_the_same_diagonal_field_of_view(shared_data):
    """28 mm on the 36 x 24 mm frame sees 75.4 deg across the diagonal; the decoded focal length in
    pixels must see the same across the 1024 x 682 photo's diagonal."""
    from services.common.images import decode_photo

    photo = decode_photo(with_exif(shared_data / "pairs" / "DSC_0410.JPG", FocalLengthIn35mmFilm=28), **LIMITS)
    assert photo.exif_focal is not None and "FocalLengthIn35mmFilm 28" in photo.exif_focal.basis
    film_fov = 2 * math.degrees(math.atan(math.hypot(36, 24) / 2 / 28))
    photo_fov = 2 * math.degrees(math.atan(math.hypot(1024, 682) / 2 / photo.exif_focal.focal_px))
    assert film_fov == pytest.approx(75.38, abs=0.01) and photo_fov == pytest.approx(film_fov, abs=1e-9)


def test_focal_length_and_sensor_resolution_give_pixels_of_a_downscaled_rotated_photo(shared_data):
    """A 4.3 mm lens on a 6.17 mm wide sensor read out at 4000 px (6483 px/cm), the photo since
    downscaled to 1024 px and stored turned (Orientation 6): the lens spans 4.3 / 6.17 of the
    sensor's width, so 4.3 / 6.17 x 1024 = 713.6 px, whichever way up the decoded image is."""
    from PIL.TiffImagePlugin import IFDRational

    from services.common.images import decode_photo

    data = with_exif(
        shared_data / "pairs" / "DSC_0410.JPG",
        orientation=6,
        FocalLength=IFDRational(43, 10),
        FocalPlaneXResolution=IFDRational(4000 * 1000, 617),  # px per cm
        FocalPlaneResolutionUnit=3,
        ExifImageWidth=4000,
        FocalLengthIn35mmFilm=24,  # the physical tags take precedence over the rounded equivalent
    )
    photo = decode_photo(data, **LIMITS)
    assert photo.rgb.shape == (1024, 682, 3)
    assert photo.exif_focal.focal_px == pytest.approx(4.3 / 6.17 * 1024, rel=1e-9)
    camera = photo.exif_focal.camera(682, 1024)
    assert camera.model == "SIMPLE_PINHOLE" and camera.params == pytest.approx((713.6467, 341.0, 512.0), rel=1e-6)


@pytest.mark.parametrize(
    "tags",
    [
        {"FocalLength": (0, 0), "FocalPlaneXResolution": (6483, 1)},  # 0/0: no value
        {"FocalLengthIn35mmFilm": 0},
        {"FocalLengthIn35mmFilm": 2},  # 57 px on a 1024 px photo: 169 deg across the diagonal, no lens PnP can use
        {"FocalLength": (43, 10), "FocalPlaneXResolution": (6483, 1), "FocalPlaneResolutionUnit": 9},  # no unit
    ],
)
def test_unusable_exif_focal_tags_give_no_focal_and_the_photo_still_decodes(shared_data, tags):
    from PIL.TiffImagePlugin import IFDRational

    from services.common.images import decode_photo

    values = {k: IFDRational(*v) if isinstance(v, tuple) else v for k, v in tags.items()}
    photo = decode_photo(with_exif(shared_data / "pairs" / "DSC_0410.JPG", **values), **LIMITS)
    assert photo.exif_focal is None and photo.rgb.shape == (682, 1024, 3)


def test_a_heic_photo_is_named_as_one():
    """An iPhone's default format read "not an image Pillow recognises"."""
    heic = b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00mif1heic" + b"\x00" * 200
    with pytest.raises(InvalidImage, match=r"a HEIC/HEIF \(or AVIF\) photo, which vloc does not read: convert it"):
        decode_image(heic, **LIMITS)
    with pytest.raises(InvalidImage, match="not an image Pillow recognises"):
        decode_image(b"\x00" * 200, **LIMITS)
