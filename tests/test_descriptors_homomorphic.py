"""Tests of the homomorphic filter (ALGORITHMS.md section 1)."""
import numpy as np
import pytest

from fabplace.descriptors.homomorphic import homomorphic_filter, homomorphic_transfer
from fabplace.exceptions import ImageError
from helpers import lip6_image


def _scene(h=48, w=64, seed=0):
    """Textured uint8-range float image spanning exactly 0..255."""
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, size=(h, w))
    img.flat[0], img.flat[1] = 0.0, 255.0
    return img


def _lip6_grey():
    from fabplace.images import to_grey

    return to_grey(lip6_image(0))


@pytest.mark.parametrize("kind", ["gaussian", "butterworth"])
@pytest.mark.parametrize("pad_rows", [True, False])
def test_unit_gains_are_identity(kind, pad_rows):
    img = _scene()
    raw = homomorphic_filter(img, gamma_low=1.0, gamma_high=1.0, kind=kind,
                             pad_rows=pad_rows, rescale=False)
    np.testing.assert_allclose(raw, img, rtol=0, atol=1e-9)
    # the input spans 0..255, so the rescale step is the identity too
    scaled = homomorphic_filter(img, gamma_low=1.0, gamma_high=1.0, kind=kind,
                                pad_rows=pad_rows)
    np.testing.assert_allclose(scaled, img, rtol=0, atol=1e-9)


def test_unit_gains_identity_uint8_real_image():
    grey = _lip6_grey()
    raw = homomorphic_filter(grey, gamma_low=1.0, gamma_high=1.0, rescale=False)
    np.testing.assert_allclose(raw, grey.astype(float), rtol=0, atol=1e-9)


@pytest.mark.parametrize("value", [0, 1, 100, 255])
@pytest.mark.parametrize("rescale", [True, False])
def test_constant_image_stays_constant(value, rescale):
    img = np.full((20, 30), value, dtype=np.uint8)
    out = homomorphic_filter(img, rescale=rescale)
    assert out.shape == img.shape
    assert np.ptp(out) <= 1e-9 * max(1.0, abs(out).max())
    assert np.all(np.isfinite(out))
    # DC gain gamma_L in the log domain: (1 + f)^gamma_L - 1
    np.testing.assert_allclose(out, (1.0 + value) ** 0.5 - 1.0, atol=1e-9)


def _low_freq_fraction(img, radius):
    """Share of the (mean-removed) spectral energy within `radius` cycles per image."""
    h, w = img.shape
    spec = np.abs(np.fft.fft2(img - img.mean())) ** 2
    d = np.hypot(np.fft.fftfreq(h)[:, None] * h, np.fft.fftfreq(w)[None, :] * w)
    return spec[d <= radius].sum() / spec.sum()


@pytest.mark.parametrize("kind", ["gaussian", "butterworth"])
def test_reduces_low_frequency_energy_of_illumination_ramp(kind):
    h, w = 64, 96
    rng = np.random.default_rng(1)
    reflectance = rng.uniform(0.3, 1.0, size=(h, w))
    yy, xx = np.mgrid[0:h, 0:w]
    illumination = 0.05 + 0.95 * (xx / (w - 1)) * (0.5 + 0.5 * yy / (h - 1))
    scene = 255.0 * reflectance * illumination
    out = homomorphic_filter(scene, kind=kind)
    radius = 0.1 * min(h, w)
    before = _low_freq_fraction(scene, radius)
    after = _low_freq_fraction(out, radius)
    assert after < 0.5 * before, (before, after)
    assert out.min() == pytest.approx(0.0, abs=1e-9)
    assert out.max() == pytest.approx(255.0, abs=1e-9)


@pytest.mark.parametrize("pad_rows", [True, False])
def test_equivariant_to_column_roll(pad_rows):
    img = _scene(32, 40, seed=3)
    ref = homomorphic_filter(img, pad_rows=pad_rows)
    for q in (1, 7, 20, 39):
        rolled = homomorphic_filter(np.roll(img, q, axis=1), pad_rows=pad_rows)
        np.testing.assert_allclose(rolled, np.roll(ref, q, axis=1), rtol=0, atol=1e-9)


def test_row_padding_changes_result_but_not_shape():
    img = _scene(30, 40, seed=4)
    a = homomorphic_filter(img, pad_rows=True)
    b = homomorphic_filter(img, pad_rows=False)
    assert a.shape == b.shape == img.shape
    assert not np.allclose(a, b)


def test_transfer_function_values():
    h = homomorphic_transfer((20, 30), gamma_low=0.5, gamma_high=2.0, c=1.0, d0=3.0)
    assert h[0, 0] == pytest.approx(0.5)  # DC
    # centred view is symmetric about the centre and rises towards gamma_H
    centred = np.fft.fftshift(h)
    assert centred[10, 15] == pytest.approx(0.5)
    assert centred[0, 0] == pytest.approx(2.0, abs=1e-6)
    # D = 3 cycles along columns: (gH - gL)(1 - e^-1) + gL
    assert h[0, 3] == pytest.approx(1.5 * (1 - np.exp(-1)) + 0.5)
    bw = homomorphic_transfer((20, 30), d0=3.0, kind="butterworth", order=2)
    assert bw[0, 0] == pytest.approx(0.5)
    assert bw[0, 3] == pytest.approx(1.5 / 2 + 0.5)  # D = D0: halfway


def test_rgb_input_is_converted():
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, size=(16, 20, 3), dtype=np.uint8)
    from fabplace.images import to_grey

    np.testing.assert_array_equal(homomorphic_filter(rgb), homomorphic_filter(to_grey(rgb)))


def test_validation():
    img = _scene(16, 16)
    with pytest.raises(ImageError, match="NaN"):
        homomorphic_filter(np.full((4, 4), np.nan))
    with pytest.raises(ImageError, match="non-negative"):
        homomorphic_filter(-img)
    with pytest.raises(ImageError, match="empty"):
        homomorphic_filter(np.zeros((0, 5)))
    with pytest.raises(ValueError, match="kind"):
        homomorphic_filter(img, kind="ideal")
    with pytest.raises(ValueError, match="gamma_low"):
        homomorphic_filter(img, gamma_low=0.0)
    with pytest.raises(ValueError, match="d0"):
        homomorphic_filter(img, d0=-1.0)
    with pytest.raises(TypeError, match="order"):
        homomorphic_filter(img, order=1.5)


def test_rfft_layout_matches_full_transfer():
    full = homomorphic_transfer((12, 17), d0=2.5, kind="butterworth")
    half = homomorphic_transfer((12, 17), d0=2.5, kind="butterworth", rfft=True)
    np.testing.assert_array_equal(half, full[:, : 17 // 2 + 1])
    full = homomorphic_transfer((12, 16), d0=2.5)
    half = homomorphic_transfer((12, 16), d0=2.5, rfft=True)
    np.testing.assert_allclose(half, full[:, :9], rtol=0, atol=0)


def test_matches_complex_fft_reference():
    img = _scene(20, 28, seed=9)
    h, w = img.shape
    z = np.pad(np.log1p(img), ((h // 2, h - h // 2), (0, 0)), mode="symmetric")
    p, q = z.shape
    # the section 1 recipe, literally: centred spectrum times a filter built on the
    # centred grid (D in cycles per unpadded image, distance from the centre)
    ii, jj = np.mgrid[0:p, 0:q]
    d2 = ((ii - p // 2) * h / p) ** 2 + (jj - q // 2) ** 2
    d0 = 0.1 * min(h, w)
    centred_filter = (2.0 - 0.5) * (1 - np.exp(-d2 / d0**2)) + 0.5
    zc = np.fft.fftshift(np.fft.fft2(z)) * centred_filter
    g = np.expm1(np.fft.ifft2(np.fft.ifftshift(zc)).real[h // 2 : h // 2 + h])
    ref = (g - g.min()) * 255.0 / (g.max() - g.min())
    np.testing.assert_allclose(homomorphic_filter(img), ref, atol=1e-9)
