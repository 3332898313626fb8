"""Tests of the patch-normalised (SeqSLAM) and whole-image normalised thumbnails."""
import json

import numpy as np
import pytest

from fabplace.descriptors import DESCRIPTORS, make_descriptor
from fabplace.descriptors.thumbnail import Thumbnail, patch_normalize
from fabplace.exceptions import ImageError


def _textured(h, w, seed=0, low=0, high=256):
    return np.random.default_rng(seed).integers(low, high, size=(h, w), dtype=np.uint8)


def _blocks(h, w, patch):
    for y in range(0, h, patch):
        for x in range(0, w, patch):
            yield slice(y, min(y + patch, h)), slice(x, min(x + patch, w))


@pytest.mark.parametrize("width,height,patch",
                         [(64, 32, 8), (20, 12, 8), (17, 9, 4), (16, 12, None)])
def test_output_length(width, height, patch):
    d = Thumbnail(width, height, patch)
    out = d.compute(_textured(50, 70))
    assert out.shape == (width * height,) and out.dtype == np.float64
    assert d.output_length((50, 70)) == width * height
    assert d.output_length((5, 7, 3)) == width * height
    assert np.all(np.isfinite(out))


@pytest.mark.parametrize("width,height,patch", [(64, 32, 8), (20, 12, 8), (30, 10, 4)])
@pytest.mark.parametrize("shape", [(96, 192), (100, 170), (20, 40)])  # shrink and enlarge
def test_blocks_have_zero_mean_unit_std(width, height, patch, shape):
    img = _textured(*shape, seed=width + shape[0])
    t = Thumbnail(width, height, patch).compute(img).reshape(height, width)
    for ys, xs in _blocks(height, width, patch):
        block = t[ys, xs]
        if block.size < 2:
            continue
        assert block.mean() == pytest.approx(0.0, abs=1e-9)
        assert block.std() == pytest.approx(1.0, rel=1e-9)


def test_whole_image_mode_zero_mean_unit_norm():
    t = Thumbnail(16, 12, None).compute(_textured(60, 80, seed=3))
    assert t.mean() == pytest.approx(0.0, abs=1e-12)
    assert np.linalg.norm(t) == pytest.approx(1.0, rel=1e-12)


def test_patch_normalize_brute_force():
    rng = np.random.default_rng(4)
    a = rng.normal(100.0, 20.0, size=(10, 13))
    a[8:, 12:] = 5.0  # a flat 2x1 corner block
    out = patch_normalize(a, 4)
    for ys, xs in _blocks(10, 13, 4):
        block = a[ys, xs]
        sd = block.std()
        exp = (block - block.mean()) / sd if sd > 1e-3 else np.zeros_like(block)
        np.testing.assert_allclose(out[ys, xs], exp, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(out[8:, 12:], 0.0)
    c = a - a.mean()
    np.testing.assert_allclose(patch_normalize(a, None), c / np.linalg.norm(c), rtol=1e-12)
    with pytest.raises(ValueError, match="2-D"):
        patch_normalize(np.zeros(5), 2)


@pytest.mark.parametrize("patch", [8, None])
@pytest.mark.parametrize("value", [0, 77, 255])
def test_flat_image_gives_zeros(patch, value):
    img = np.full((48, 80), value, dtype=np.uint8)
    np.testing.assert_array_equal(Thumbnail(patch=patch).compute(img), 0.0)


def test_flat_region_gives_zero_blocks_only_there():
    img = _textured(32, 64, seed=5)
    img[:, :8] = 128  # the first column of 8x8 blocks (thumbnail = image size) is flat
    t = Thumbnail(64, 32, 8).compute(img).reshape(32, 64)
    np.testing.assert_array_equal(t[:, :8], 0.0)
    assert t[:, 8:16].std() == pytest.approx(1.0, rel=1e-9)


@pytest.mark.parametrize("patch", [8, 4, None])
@pytest.mark.parametrize("shape", [(96, 192), (100, 170), (20, 40)])
@pytest.mark.parametrize("a,b", [(2, 17), (3, 1), (1, 100)])
def test_invariant_to_global_affine_brightness(patch, shape, a, b):
    img = _textured(*shape, seed=shape[1], low=0, high=(255 - b) // a + 1)
    img2 = (a * img.astype(np.int64) + b)
    assert img2.max() <= 255  # no clipping
    img2 = img2.astype(np.uint8)
    d = Thumbnail(64, 32, patch)
    ref = d.compute(img)
    assert np.abs(ref).max() > 0.01
    np.testing.assert_allclose(d.compute(img2), ref, rtol=0, atol=1e-6)


def test_not_invariant_to_local_change():
    # sanity: the descriptor does see content, it is not constant
    d = Thumbnail()
    a, b = d.compute(_textured(64, 128, seed=6)), d.compute(_textured(64, 128, seed=7))
    assert np.abs(a - b).max() > 0.5


@pytest.mark.parametrize("patch", [8, None])
def test_grey_and_rgb_of_the_same_grey_agree(patch):
    g = _textured(45, 90, seed=8)
    rgb = np.repeat(g[:, :, None], 3, axis=2)
    d = Thumbnail(32, 16, patch)
    np.testing.assert_array_equal(d.compute(rgb), d.compute(g))
    np.testing.assert_array_equal(d.compute(g[:, :, None]), d.compute(g))
    # float input in [0, 1] is the same image
    np.testing.assert_allclose(d.compute(g / 255.0), d.compute(g), atol=1e-9)


def test_registered_and_params_round_trip():
    assert DESCRIPTORS["thumbnail"] is Thumbnail
    assert Thumbnail.name == "thumbnail"
    for d in (Thumbnail(), Thumbnail(32, 16, None), Thumbnail(width=40, height=20, patch=5)):
        params = json.loads(json.dumps(d.get_params()))
        assert set(params) == {"width", "height", "patch"}
        twin = Thumbnail(**params)
        assert twin == d and hash(twin) == hash(d)
        again = make_descriptor("thumbnail", **params)
        img = _textured(30, 50, seed=9)
        np.testing.assert_array_equal(again.compute(img), d.compute(img))
    assert Thumbnail().get_params() == {"width": 64, "height": 32, "patch": 8}
    assert Thumbnail(patch=4) != Thumbnail(patch=8)
    d = Thumbnail().set_params(patch=None)
    assert d.patch is None and "patch=None" in repr(d)
    with pytest.raises(ValueError, match="invalid parameter"):
        Thumbnail().set_params(size=3)


def test_invalid_parameters():
    img = _textured(20, 30)
    with pytest.raises(ValueError, match="patch"):
        Thumbnail(64, 32, 40).compute(img)
    with pytest.raises(ValueError, match="patch"):
        Thumbnail(16, 8, 9).output_length((20, 30))
    with pytest.raises(ValueError, match="patch"):
        Thumbnail(patch=1).compute(img)
    with pytest.raises(ValueError, match="width"):
        Thumbnail(width=1).compute(img)
    with pytest.raises(ValueError, match="height"):
        Thumbnail(height=0).compute(img)
    with pytest.raises(TypeError, match="width"):
        Thumbnail(width=64.0).compute(img)
    with pytest.raises(TypeError, match="height"):
        Thumbnail(height="32").compute(img)
    with pytest.raises(TypeError, match="patch"):
        Thumbnail(patch=True).compute(img)
    with pytest.raises(TypeError, match="patch"):
        Thumbnail(patch=2.5).output_length((20, 30))
    with pytest.raises(ValueError, match="image_shape"):
        Thumbnail().output_length((0, 30))
    with pytest.raises(ImageError):
        Thumbnail().compute(np.zeros((0, 5), dtype=np.uint8))
    with pytest.raises(ImageError):
        Thumbnail().compute(np.zeros((4, 5, 2), dtype=np.uint8))
