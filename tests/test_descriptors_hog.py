"""Tests of the panoramic and perspective HOG descriptors (ALGORITHMS.md section 3)."""
import json

import cv2
import numpy as np
import pytest

from fabplace.descriptors import hog as hog_module
from fabplace.descriptors.hog import PanoramicHOG, PerspectiveHOG, panoramic_hog, perspective_hog
from fabplace.descriptors.homomorphic import homomorphic_filter
from fabplace.exceptions import FabplaceError, ImageError
from helpers import lip6_image


def _synthetic(h=24, w=40, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(h, w), dtype=np.uint8)


def _lip6():
    return lip6_image(10)


def _brute_force_hog(img, n_cells, n_bins, signed, interpolate, norm):
    """Pixel-by-pixel reference with explicit wrap / reflect indexing."""
    f = img.astype(np.float64)
    h, w = f.shape
    period = 2 * np.pi if signed else np.pi
    hist = np.zeros((n_cells, n_bins))
    for r in range(h):
        band = r * n_cells // h  # inverse of the edges (i * h) // n_cells
        while (band + 1) * h // n_cells <= r:
            band += 1
        while band * h // n_cells > r:
            band -= 1
        up = r - 1 if r > 0 else 1
        down = r + 1 if r < h - 1 else h - 2
        for c in range(w):
            gx = f[r, (c + 1) % w] - f[r, (c - 1) % w]
            gy = f[down, c] - f[up, c] if h > 1 else 0.0
            m = np.hypot(gx, gy)
            t = np.arctan2(gy, gx) % period
            pos = t * n_bins / period
            if interpolate:
                lo = int(np.floor(pos))
                fr = pos - lo
                hist[band, lo % n_bins] += m * (1 - fr)
                hist[band, (lo + 1) % n_bins] += m * fr
            else:
                hist[band, int(np.floor(pos + 0.5)) % n_bins] += m
    for i in range(n_cells):
        s = np.sqrt(np.sum(hist[i] ** 2)) if norm == "l2" else hist[i].sum()
        if norm and s > 0:
            hist[i] /= s
    return hist.ravel()


@pytest.mark.parametrize(
    "n_cells,n_bins,signed,interpolate,norm",
    [(4, 8, False, False, None), (3, 6, True, True, "l2"), (5, 9, False, True, "l1")],
)
def test_matches_brute_force(n_cells, n_bins, signed, interpolate, norm):
    img = _synthetic(13, 17, seed=n_bins)  # 13 rows: unequal bands
    d = PanoramicHOG(n_cells=n_cells, n_bins=n_bins, signed=signed, interpolate=interpolate,
                     normalize=norm if norm else False, homomorphic=False)
    ref = _brute_force_hog(img, n_cells, n_bins, signed, interpolate, norm)
    np.testing.assert_allclose(d.compute(img), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("homomorphic", [False, True])
@pytest.mark.parametrize("interpolate", [False, True])
@pytest.mark.parametrize("signed", [False, True])
def test_exactly_invariant_to_column_roll(homomorphic, interpolate, signed):
    img = _synthetic(24, 40, seed=1)
    d = PanoramicHOG(homomorphic=homomorphic, interpolate=interpolate, signed=signed)
    ref = d.compute(img)
    for q in (1, 3, 20, 39):
        np.testing.assert_allclose(d.compute(np.roll(img, q, axis=1)), ref, rtol=0, atol=1e-12)


def test_roll_invariance_unnormalised_real_image():
    img = _lip6()
    d = PanoramicHOG(normalize=False)
    ref = d.compute(img)
    for q in (5, 100, 239):
        np.testing.assert_allclose(d.compute(np.roll(img, q, axis=1)), ref, rtol=1e-12)


@pytest.mark.parametrize("homomorphic", [False, True])
def test_vertical_stripes_fill_theta_zero_bin(homomorphic):
    cols = np.where((np.arange(40) // 4) % 2 == 0, 30, 220).astype(np.uint8)
    img = np.tile(cols, (16, 1))
    out = PanoramicHOG(n_cells=4, n_bins=8, normalize="l1",
                       homomorphic=homomorphic).compute(img).reshape(4, 8)
    np.testing.assert_allclose(out[:, 0], 1.0, atol=1e-9)
    np.testing.assert_allclose(out[:, 1:], 0.0, atol=1e-9)


def test_horizontal_stripes_fill_theta_half_pi_bin():
    rows = np.where((np.arange(32) // 4) % 2 == 0, 30, 220).astype(np.uint8)
    img = np.tile(rows[:, None], (1, 20))
    out = PanoramicHOG(n_cells=1, n_bins=8, normalize="l1",
                       homomorphic=False).compute(img)
    assert out[4] == pytest.approx(1.0)  # bin 4 is centred on pi/2
    np.testing.assert_allclose(np.delete(out, 4), 0.0, atol=1e-12)


def test_signed_separates_opposite_gradients():
    # rows are not periodic (reflect padding), so a vertical ramp has one gradient sign
    img = np.tile(np.arange(0, 200, 10, dtype=np.uint8)[:, None], (1, 8))  # +y gradient
    flipped = img[::-1].copy()  # -y gradient
    kw = dict(n_cells=1, n_bins=4, normalize="l1", homomorphic=False)
    down = PanoramicHOG(signed=True, **kw).compute(img)
    up = PanoramicHOG(signed=True, **kw).compute(flipped)
    np.testing.assert_allclose(down, [0, 1, 0, 0])  # theta = pi/2
    np.testing.assert_allclose(up, [0, 0, 0, 1])  # theta = -pi/2 = 3 pi/2
    for im in (img, flipped):  # unsigned: both pi/2
        np.testing.assert_allclose(PanoramicHOG(signed=False, **kw).compute(im), [0, 0, 1, 0])


@pytest.mark.parametrize("norm,check", [
    (True, lambda b: np.linalg.norm(b, axis=1)),
    ("l2", lambda b: np.linalg.norm(b, axis=1)),
    ("l1", lambda b: b.sum(axis=1)),
])
def test_band_normalisation(norm, check):
    img = _synthetic(32, 48, seed=2)
    out = PanoramicHOG(n_cells=8, n_bins=8, normalize=norm).compute(img).reshape(8, 8)
    np.testing.assert_allclose(check(out), 1.0, rtol=1e-12)
    assert np.all(out >= 0)


def test_flat_band_stays_zero_when_normalised():
    img = np.full((16, 20), 128, dtype=np.uint8)
    img[8:] = _synthetic(8, 20, seed=3)
    out = PanoramicHOG(n_cells=4, n_bins=8, homomorphic=False).compute(img).reshape(4, 8)
    np.testing.assert_array_equal(out[0], 0.0)  # rows 0-3: no gradient at all
    np.testing.assert_allclose(np.linalg.norm(out[2:], axis=1), 1.0)
    assert np.all(np.isfinite(out))


def test_too_few_rows_raises():
    img = _synthetic(5, 40)
    with pytest.raises(ValueError, match=r"5 rows.*n_cells=8"):
        PanoramicHOG(n_cells=8).compute(img)
    with pytest.raises(ValueError, match="n_cells"):
        PanoramicHOG(n_cells=8).output_length(img.shape)
    assert PanoramicHOG(n_cells=5, homomorphic=False).compute(img).shape == (40,)


def test_length_params_and_twin():
    img = _synthetic(24, 40)
    d = PanoramicHOG(n_cells=6, n_bins=5)
    out = d.compute(img)
    assert out.shape == (30,) == (d.output_length(img.shape),)
    assert out.dtype == np.float64
    assert PanoramicHOG(**json.loads(json.dumps(d.get_params()))) == d
    np.testing.assert_array_equal(panoramic_hog(img, n_cells=6, n_bins=5), out)
    assert PanoramicHOG.name == "hog"


def test_invalid_parameters():
    img = _synthetic()
    with pytest.raises(ValueError, match="normalize"):
        PanoramicHOG(normalize="max").compute(img)
    with pytest.raises(ValueError, match="n_bins"):
        PanoramicHOG(n_bins=0).compute(img)
    with pytest.raises(TypeError, match="signed"):
        PanoramicHOG(signed=1).compute(img)
    with pytest.raises(ImageError):
        PanoramicHOG().compute(np.zeros((16, 16, 2), np.uint8))


# ------------------------------------------------------------------ perspective HOG
def test_perspective_matches_opencv():
    img = _synthetic(48, 80, seed=5)
    d = PerspectiveHOG(homomorphic=False)
    resized = cv2.resize(img, (64, 64), interpolation=cv2.INTER_AREA)
    ref = cv2.HOGDescriptor((64, 64), (16, 16), (8, 8), (8, 8), 9).compute(resized).ravel()
    out = d.compute(img)
    np.testing.assert_array_equal(out, ref.astype(np.float64))
    assert out.shape == (1764,) == (d.output_length(img.shape),)


def test_perspective_with_filter_and_custom_geometry():
    img = _lip6()
    d = PerspectiveHOG(win_size=(48, 32), block=(16, 16), stride=(8, 8), cell=(8, 8),
                       n_bins=6, homomorphic=True)
    from fabplace.images import to_grey

    grey8 = np.clip(np.rint(homomorphic_filter(to_grey(img))), 0, 255).astype(np.uint8)
    resized = cv2.resize(grey8, (48, 32), interpolation=cv2.INTER_AREA)
    ref = cv2.HOGDescriptor((48, 32), (16, 16), (8, 8), (8, 8), 6).compute(resized).ravel()
    out = d.compute(img)
    np.testing.assert_array_equal(out, ref.astype(np.float64))
    # (48-16)/8+1 = 5 by (32-16)/8+1 = 3 blocks of 2x2 cells
    assert d.output_length(img.shape) == 5 * 3 * 4 * 6 == out.size
    assert PerspectiveHOG(**json.loads(json.dumps(d.get_params()))) == d
    np.testing.assert_array_equal(
        perspective_hog(img, win_size=(48, 32), n_bins=6), out
    )


def test_perspective_invalid_geometry():
    with pytest.raises(ValueError, match="stride"):
        PerspectiveHOG(win_size=(60, 64)).output_length((32, 32))
    with pytest.raises(ValueError, match="cell"):
        PerspectiveHOG(cell=(6, 8)).output_length((32, 32))
    with pytest.raises(ValueError, match="exceeds"):
        PerspectiveHOG(win_size=(8, 8)).compute(_synthetic())
    with pytest.raises(TypeError, match="pair"):
        PerspectiveHOG(win_size=64).compute(_synthetic())


def test_perspective_without_hogdescriptor_raises(monkeypatch):
    monkeypatch.delattr(hog_module.cv2, "HOGDescriptor")
    with pytest.raises(FabplaceError, match="HOGDescriptor"):
        PerspectiveHOG().compute(_synthetic())
