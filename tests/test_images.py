"""Tests for fabplace.images: reading, validation and conversion of images."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from fabplace.exceptions import ImageError
from fabplace.images import ImageDtypeError, as_image, read_image, to_grey

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LIP6 = DATA / "lip6-outdoor" / "images"


def _rgb(h=12, w=17, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _png_read_back(tmp_path, pixels):
    """Write ``pixels`` (OpenCV's channel order) as a PNG; what :func:`read_image` returns."""
    path = tmp_path / "img.png"
    assert cv2.imwrite(str(path), pixels)
    return read_image(path)


# ----------------------------------------------------------------------------- read_image
def test_read_missing_file_names_it(tmp_path):
    path = tmp_path / "nope.png"
    with pytest.raises(ImageError, match="nope.png"):
        read_image(path)


def test_read_directory_is_error(tmp_path):
    with pytest.raises(ImageError, match="not a regular file"):
        read_image(tmp_path)


def test_read_text_file_renamed_png(tmp_path):
    path = tmp_path / "notes.png"
    path.write_text("this is not an image\n")
    with pytest.raises(ImageError, match="notes.png"):
        read_image(path)


def test_read_truncated_png(tmp_path):
    ok, buf = cv2.imencode(".png", _rgb(64, 64))
    assert ok
    data = buf.tobytes()
    path = tmp_path / "truncated.png"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match="truncated.png"):
        read_image(path)


def test_read_zero_size_file(tmp_path):
    path = tmp_path / "empty.png"
    path.write_bytes(b"")
    with pytest.raises(ImageError, match="empty"):
        read_image(path)


def test_read_png_header_with_zero_width(tmp_path):
    # A PNG signature + IHDR chunk declaring a 0x0 image: a decoder must refuse it.
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", 0, 0, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    png = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
    png += struct.pack(">I", zlib.crc32(chunk) & 0xFFFFFFFF)
    path = tmp_path / "zero.png"
    path.write_bytes(png)
    with pytest.raises(ImageError, match="zero.png"):
        read_image(path)


def test_read_colour_is_rgb(tmp_path):
    rgb = _rgb()
    out = _png_read_back(tmp_path, rgb[:, :, ::-1])  # OpenCV writes BGR
    assert out.dtype == np.uint8 and out.shape == rgb.shape
    np.testing.assert_array_equal(out, rgb)


def test_read_grey_stays_2d(tmp_path):
    grey = _rgb()[:, :, 0]
    out = _png_read_back(tmp_path, grey)
    assert out.shape == grey.shape
    np.testing.assert_array_equal(out, grey)


def test_read_rgba_drops_alpha(tmp_path):
    rgb = _rgb()
    alpha = np.full(rgb.shape[:2] + (1,), 7, np.uint8)
    bgra = np.concatenate([rgb[:, :, ::-1], alpha], axis=2)
    out = _png_read_back(tmp_path, bgra)
    assert out.shape == rgb.shape
    np.testing.assert_array_equal(out, rgb)


def test_read_16bit_scaled(tmp_path):
    grey16 = (np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 257)  # k*257 -> k
    out = _png_read_back(tmp_path, grey16)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, (grey16 // 257).astype(np.uint8))


def test_read_lip6_frame():
    path = LIP6 / "outdoor_kennedylong_000000.png"
    if not path.exists():
        pytest.skip(f"lip6-outdoor data not found at {LIP6}")
    img = read_image(path)
    assert img.shape == (192, 240, 3) and img.dtype == np.uint8
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(img, bgr[:, :, ::-1])


# ----------------------------------------------------------------------------- as_image
@pytest.mark.parametrize("dtype", [np.bool_, object, np.int32, np.int8, np.complex64, np.uint32])
def test_as_image_rejects_dtypes(dtype):
    arr = np.zeros((4, 5), dtype=dtype)
    with pytest.raises(TypeError):
        as_image(arr)
    with pytest.raises(ImageError):  # also an ImageError
        as_image(arr)
    assert issubclass(ImageDtypeError, TypeError)


@pytest.mark.parametrize("shape", [(5,), (2, 3, 4, 3), (4, 5, 2), (4, 5, 5), (0, 5), (4, 0, 3)])
def test_as_image_rejects_shapes(shape):
    with pytest.raises(ImageError):
        as_image(np.zeros(shape, np.uint8))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_as_image_rejects_non_finite(bad):
    arr = np.full((3, 3), 0.5)
    arr[1, 2] = bad
    with pytest.raises(ImageError, match="NaN"):
        as_image(arr)
    with pytest.raises(ValueError):
        as_image(arr.astype(np.float32))


def test_as_image_rejects_float_out_of_range():
    with pytest.raises(ImageError, match=r"\[0, 1\]"):
        as_image(np.full((3, 3), 2.0))
    with pytest.raises(ImageError):
        as_image(np.full((3, 3), -0.1))


def test_as_image_float_conversion():
    arr = np.array([[0.0, 1.0], [0.2, 0.6]], dtype=np.float32)
    out = as_image(arr)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, [[0, 255], [51, 153]])


def test_as_image_uint16_conversion():
    arr = np.array([[0, 65535], [257, 257 * 100]], dtype=np.uint16)
    np.testing.assert_array_equal(as_image(arr), [[0, 255], [1, 100]])


def test_as_image_channels():
    rgb = _rgb()
    np.testing.assert_array_equal(as_image(rgb), rgb)
    np.testing.assert_array_equal(as_image(rgb[:, :, :1]), rgb[:, :, 0])
    rgba = np.concatenate([rgb, np.zeros(rgb.shape[:2] + (1,), np.uint8)], axis=2)
    out = as_image(rgba)
    assert out.shape == rgb.shape and out.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(out, rgb)


def test_as_image_array_likes():
    # Nested float lists in [0, 1] are fine; Python ints become int64, which is refused
    # because there is no safe guess of their range.
    np.testing.assert_array_equal(as_image([[0.0, 1.0]]), [[0, 255]])
    with pytest.raises(TypeError, match="uint8"):
        as_image([[0, 1], [2, 3]])


def test_as_image_uint8_is_unchanged():
    rgb = _rgb()
    assert as_image(rgb) is rgb


# ----------------------------------------------------------------------------- to_grey
def test_to_grey_uses_rgb_order():
    red = np.zeros((2, 2, 3), np.uint8)
    red[..., 0] = 255
    blue = np.zeros((2, 2, 3), np.uint8)
    blue[..., 2] = 255
    # ITU-R BT.601 weights: R 0.299, B 0.114
    assert int(to_grey(red)[0, 0]) == round(0.299 * 255)
    assert int(to_grey(blue)[0, 0]) == round(0.114 * 255)


def test_to_grey_matches_bgr_conversion():
    rgb = _rgb(20, 30)
    expected = cv2.cvtColor(np.ascontiguousarray(rgb[:, :, ::-1]), cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(to_grey(rgb), expected)
    grey = expected
    out = to_grey(grey)
    assert out.shape == grey.shape
    np.testing.assert_array_equal(out, grey)


# (OpenCV writes 4-channel float TIFFs it cannot read back, so float is tested with 3)
@pytest.mark.parametrize("dtype,ext,channels", [
    (np.uint8, ".png", 3), (np.uint8, ".png", 4), (np.uint16, ".png", 3), (np.uint16, ".png", 4),
    (np.float32, ".tiff", 3), (np.int16, ".tiff", 3), (np.int16, ".tiff", 4), (np.float64, ".tiff", 3)])
def test_colour_files_read_as_the_channel_reversal_of_opencvs_decode(tmp_path, dtype, ext, channels):
    """BGR(A) -> RGB goes through cv2.cvtColor where it has a kernel (uint8, uint16, float32)
    and through numpy's channel reversal otherwise: the same pixels either way."""
    from fabplace.images import as_image, read_image_info

    rng = np.random.default_rng(channels)
    if np.dtype(dtype).kind == "f":
        raw = rng.random((13, 17, channels)).astype(dtype)
    else:
        info = np.iinfo(dtype)
        raw = rng.integers(max(info.min, 0), info.max, (13, 17, channels), endpoint=True).astype(dtype)
    path = tmp_path / f"img{ext}"
    if not cv2.imwrite(str(path), raw):
        pytest.skip(f"this OpenCV cannot write {np.dtype(dtype)} {ext}")
    decoded = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH)
    if decoded is None:
        pytest.skip(f"this OpenCV cannot read back its {channels}-channel {np.dtype(dtype)} {ext}")
    try:
        expected = as_image(np.ascontiguousarray(decoded[:, :, 2::-1]))
    except Exception as exc:  # a dtype as_image refuses: read_image_info must refuse it too
        with pytest.raises(type(exc)):
            read_image_info(path, max_side=0)
        return
    image, _ = read_image_info(path, max_side=0)
    assert image.shape == (13, 17, 3) and image.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(image, expected)
