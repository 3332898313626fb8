"""Fuzzing ``images.read_image`` with random and damaged image files.

Seeds: small valid PNG (grey, RGB, RGBA, 16-bit), JPEG, BMP, PPM/PGM, TIFF (8-bit, 16-bit
signed, float64, int32) and WebP files encoded by OpenCV. Each case (bytes flipped,
truncated, spliced, or random) must give a uint8 grey/RGB image or a one-line ImageError
naming the file, never a cv2.error or a hang, at every working resolution.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.exceptions import ImageError
from fabplace.images import read_image
from helpers import DAMAGE, damaged

RNG = np.random.RandomState(0)


def _img(shape, dtype, scale=255):
    return (RNG.rand(*shape) * scale).astype(dtype)


SEEDS = {
    "png_grey": (".png", _img((9, 7), np.uint8)),
    "png_rgb": (".png", _img((6, 8, 3), np.uint8)),
    "png_rgba": (".png", _img((5, 6, 4), np.uint8)),
    "png_16bit": (".png", _img((6, 5, 3), np.uint16, 65535)),
    "jpeg_grey": (".jpg", _img((16, 12), np.uint8)),
    "jpeg_rgb": (".jpg", _img((12, 16, 3), np.uint8)),
    "bmp": (".bmp", _img((5, 7, 3), np.uint8)),
    "ppm": (".ppm", _img((4, 6, 3), np.uint8)),
    "pgm": (".pgm", _img((4, 6), np.uint8)),
    "tiff_u8": (".tiff", _img((5, 4, 3), np.uint8)),
    "tiff_s16": (".tiff", _img((5, 4, 3), np.int16, 300)),
    "tiff_f64": (".tiff", _img((4, 5, 3), np.float64, 1.0)),
    "tiff_s32": (".tiff", _img((4, 5, 3), np.int32, 1000)),
    "webp": (".webp", _img((8, 8, 3), np.uint8)),
}


class _Seeds(dict):
    def __repr__(self):
        return f"<{len(self)} seed images>"


@pytest.fixture(scope="module")
def seeds():
    out = _Seeds()
    for name, (ext, arr) in SEEDS.items():
        ok, buf = cv2.imencode(ext, arr)
        assert ok, name
        out[name] = (ext, buf.tobytes())
    return out


MAX_SIDES = st.sampled_from([None, 0, 3, 1600])


def _read(fuzz_check, tmp_path_factory, name, ext, raw, max_side):
    path = tmp_path_factory.getbasetemp() / f"fuzzed_{name}{ext}"
    path.write_bytes(raw)
    kwargs = {} if max_side is None else {"max_side": max_side}
    img = fuzz_check(read_image, path, allowed=ImageError, **kwargs)
    if img is not None:
        assert img.dtype == np.uint8 and img.size > 0
        assert img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)
        assert img.flags.c_contiguous
        if max_side:
            assert max(img.shape[:2]) <= max_side
    return img


def test_seeds_read_or_refuse_cleanly(fuzz_check, tmp_path_factory, seeds):
    """The undamaged seeds: 8/16-bit images read; signed and float64 TIFFs are refused."""
    readable = set()
    for name, (ext, raw) in seeds.items():
        if _read(fuzz_check, tmp_path_factory, name, ext, raw, None) is not None:
            readable.add(name)
    assert {"png_grey", "png_rgb", "png_rgba", "png_16bit", "jpeg_rgb", "bmp", "tiff_u8"} \
        <= readable
    assert "tiff_s16" not in readable and "tiff_s32" not in readable


NAMES = sorted(SEEDS)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=120)
@given(DAMAGE, MAX_SIDES)
def test_damaged_images(fuzz_check, tmp_path_factory, seeds, name, damage, max_side):
    ext, raw = seeds[name]
    _read(fuzz_check, tmp_path_factory, name, ext, damaged(raw, damage), max_side)


@settings(max_examples=800)
@given(st.binary(min_size=0, max_size=300),
       st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"BM", b"P6\n",
                        b"P5\n4 4\n255\n", b"II*\x00", b"MM\x00*", b"RIFF\x00\x00\x00\x00WEBP",
                        b"GIF89a"]),
       st.sampled_from([".png", ".jpg", ".bmp", ".ppm", ".tiff", ".webp", ".gif", ".txt"]),
       MAX_SIDES)
def test_random_bytes(fuzz_check, tmp_path_factory, raw, magic, ext, max_side):
    """Random bytes, optionally behind a real format's magic number."""
    _read(fuzz_check, tmp_path_factory, "random", ext, magic + raw, max_side)


@settings(max_examples=300)
@given(st.sampled_from(["P5", "P6", "P2", "P3"]), st.integers(-1, 70000), st.integers(-1, 70000),
       st.sampled_from([1, 255, 256, 65535, 0, 70000]), st.binary(max_size=64), MAX_SIDES)
def test_netpbm_headers(fuzz_check, tmp_path_factory, magic, w, h, maxval, body, max_side):
    """Plain-text headers declaring any size, little or no data behind them."""
    raw = f"{magic}\n{w} {h}\n{maxval}\n".encode() + body
    _read(fuzz_check, tmp_path_factory, "pnm", ".ppm", raw, max_side)


@pytest.mark.parametrize("dtype", [np.int8, np.int16, np.int32, np.float64, np.uint16])
def test_unusual_depths_are_refused_or_read_when_shrunk(fuzz_check, tmp_path_factory, dtype):
    """A large TIFF of an unusual depth goes through the resize path: clean error or image."""
    ok, buf = cv2.imencode(".tiff", _img((4, 40, 3), dtype, 100))
    assert ok
    img = _read(fuzz_check, tmp_path_factory, f"depth_{np.dtype(dtype).name}", ".tiff",
                buf.tobytes(), 8)
    if dtype is np.uint16:
        assert img is not None and img.shape == (1, 8, 3)
