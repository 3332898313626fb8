"""Tests of the Fourier Signature (ALGORITHMS.md section 2)."""
import json

import numpy as np
import pytest

from fabplace.descriptors.fourier import FourierSignature, estimate_shift, fourier_signature
from fabplace.exceptions import ImageError
from helpers import lip6_image


def _synthetic(h=24, w=64, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(h, w), dtype=np.uint8)


def _lip6():
    return lip6_image(5)


def test_matches_brute_force_dft():
    img = _synthetic(6, 20, seed=1)
    k1 = 5
    m = np.arange(20)
    ref = np.array(
        [[np.sum(img[n] * np.exp(-2j * np.pi * k * m / 20)) for k in range(k1)]
         for n in range(6)]
    )
    mag, phase = FourierSignature(k1=k1).transform(img)
    np.testing.assert_allclose(mag, np.abs(ref), atol=1e-9)
    np.testing.assert_allclose(np.exp(1j * phase), np.exp(1j * np.angle(ref)), atol=1e-9)
    # column stacking (paper A), see the class Notes
    np.testing.assert_array_equal(FourierSignature(k1=k1).compute(img), mag.ravel(order="F"))


@pytest.mark.parametrize("homomorphic", [False, True])
def test_magnitude_invariant_to_every_column_roll(homomorphic):
    img = _synthetic(12, 32, seed=2)
    fs = FourierSignature(k1=16, homomorphic=homomorphic)
    ref = fs.compute(img)
    for q in range(32):
        np.testing.assert_allclose(fs.compute(np.roll(img, q, axis=1)), ref, rtol=0,
                                   atol=1e-9 * max(1.0, ref.max()))


def test_magnitude_invariant_on_real_image():
    img = _lip6()
    fs = FourierSignature()
    ref = fs.compute(img)
    for q in (1, 17, 120, 239):
        np.testing.assert_allclose(fs.compute(np.roll(img, q, axis=1)), ref, rtol=1e-12,
                                   atol=1e-9)


@pytest.mark.parametrize("k1", [2, 4, 16])
def test_phase_recovers_shift_synthetic(k1):
    img = _synthetic(10, 40, seed=3)
    fs = FourierSignature(k1=k1)
    _, pa = fs.transform(img)
    for q in (0, 1, 5, 19, 20, 33, 39):
        _, pb = fs.transform(np.roll(img, q, axis=1))
        assert estimate_shift(pa, pb, 40) == q
        assert fs.estimate_shift(pa, pb, 40) == q


def test_phase_recovers_shift_real_image():
    img = _lip6()
    fs = FourierSignature()
    _, pa = fs.transform(img)
    n = img.shape[1]
    for q in (3, 60, 121, n - 1):
        _, pb = fs.transform(np.roll(img, q, axis=1))
        assert fs.estimate_shift(pa, pb, n) == q


def test_phase_shift_robust_to_noise():
    rng = np.random.default_rng(4)
    img = _synthetic(20, 64, seed=4).astype(float)
    fs = FourierSignature(k1=8)
    _, pa = fs.transform(img)
    noisy = np.clip(np.roll(img, 11, axis=1) + rng.normal(0, 10, img.shape), 0, 255)
    _, pb = fs.transform(noisy)
    assert fs.estimate_shift(pa, pb, 64) == 11


def test_output_length_and_params():
    img = _synthetic(24, 64)
    fs = FourierSignature(k1=8)
    out = fs.compute(img)
    assert out.shape == (24 * 8,) == (fs.output_length(img.shape),)
    assert fs.output_length((24, 64, 3)) == 24 * 8
    assert out.dtype == np.float64
    params = json.loads(json.dumps(fs.get_params()))
    assert FourierSignature(**params) == fs
    assert FourierSignature.name == "fs"
    np.testing.assert_array_equal(fourier_signature(img, k1=8), out)


def test_colour_and_grey_agree():
    from fabplace.images import to_grey

    rng = np.random.default_rng(6)
    rgb = rng.integers(0, 256, size=(8, 32, 3), dtype=np.uint8)
    np.testing.assert_array_equal(fourier_signature(rgb), fourier_signature(to_grey(rgb)))


def test_k1_too_large_raises():
    img = _synthetic(8, 30)
    with pytest.raises(ValueError, match=r"k1=16.*30 columns"):
        FourierSignature(k1=16).compute(img)
    with pytest.raises(ValueError, match="k1"):
        FourierSignature(k1=16).output_length((8, 30))
    assert FourierSignature(k1=15).output_length((8, 30)) == 8 * 15
    with pytest.raises(ValueError, match="k1"):
        FourierSignature(k1=0).compute(img)


def test_invalid_inputs():
    with pytest.raises(ImageError):
        FourierSignature().compute(np.full((8, 32), np.nan))
    with pytest.raises(TypeError, match="homomorphic"):
        FourierSignature(homomorphic="yes").compute(_synthetic())
    pa = np.zeros((4, 8))
    with pytest.raises(ValueError, match="same shape"):
        estimate_shift(pa, np.zeros((4, 7)), 32)
    with pytest.raises(ValueError, match="k1=2"):
        estimate_shift(np.zeros((4, 1)), np.zeros((4, 1)), 32)
    with pytest.raises(ValueError, match="NaN"):
        estimate_shift(pa, np.full((4, 8), np.nan), 32)
    with pytest.raises(ValueError, match="k1"):
        estimate_shift(pa, pa, 10)


def test_row_pooling_keeps_roll_invariance_and_shortens():
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    fs = FourierSignature(k1=8, n_rows=6)
    a = fs.compute(img)
    assert a.shape == (6 * 8,) == (fs.output_length(img.shape),)
    for q in (1, 7, 33):
        np.testing.assert_allclose(fs.compute(np.roll(img, q, axis=1)), a, atol=1e-9)
    # pooling = band means: the DC terms equal the column sums of the band means
    bands = img.astype(float).reshape(6, 8, 64).mean(axis=1)
    np.testing.assert_allclose(a[:6], bands.sum(axis=1), rtol=1e-12)
    with pytest.raises(ValueError, match="n_rows"):
        FourierSignature(n_rows=100).compute(img)
