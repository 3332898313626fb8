"""Tests for fabplace.descriptors.gist (LMgist grid / panoramic bands, Payá variant)."""
import importlib.util
import json
import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from fabplace.descriptors import gist as gist_mod
from fabplace.descriptors.gist import Gist, PanoramicGist, PayaGist, gist
from fabplace.images import read_image, to_grey

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _texture(h, w, seed=0, colour=True):
    """Smooth random texture with structure at several scales."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w))
    for step in (2, 5, 11):
        small = rng.random((max(2, h // step), max(2, w // step)))
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.clip((img - img.min()) / (img.max() - img.min()) * 255, 0, 255).astype(np.uint8)
    if not colour:
        return img
    return np.stack([img, np.roll(img, 3, axis=1), img[::-1]], axis=2)


def _grating(h, w, freq, angle):
    """cos grating, wave vector at ``angle`` in (column, row) coordinates, rows down."""
    r, c = np.mgrid[0:h, 0:w].astype(np.float64)
    phase = 2 * np.pi * freq * (c * math.cos(angle) + r * math.sin(angle))
    return np.rint(128 + 100 * np.cos(phase)).astype(np.uint8)


# --------------------------------------------------------------------------- oracle
def _lmgist_literal(img, orientations=(8, 8, 8, 8), n_blocks=4, fc=4.0, be=32):
    """Line-by-line NumPy transcription of Torralba's LMgist.m for a square grey image
    already at imageSize (prefilt.m, createGabor.m, gistGabor.m, downN)."""
    img = np.asarray(img, dtype=np.float64)
    img = img - img.min()
    img = 255 * img / img.max()
    # prefilt(img, fc)
    w = 5
    s1 = fc / np.sqrt(np.log(2))
    x = np.log(img + 1)
    x = np.pad(x, w, mode="symmetric")
    sn = x.shape[0]
    n = sn + sn % 2
    x = np.pad(x, ((0, n - sn), (0, n - sn)), mode="symmetric")
    fx, fy = np.meshgrid(np.arange(-n / 2, n / 2), np.arange(-n / 2, n / 2))
    gf = np.fft.fftshift(np.exp(-(fx**2 + fy**2) / s1**2))
    out = x - np.real(np.fft.ifft2(np.fft.fft2(x) * gf))
    localstd = np.sqrt(np.abs(np.fft.ifft2(np.fft.fft2(out**2) * gf)))
    out = out / (0.2 + localstd)
    out = out[w : sn - w, w : sn - w]
    # createGabor(orientations, imageSize + 2 * boundaryExtension)
    n = out.shape[0] + 2 * be
    params = []
    for i, o in enumerate(orientations):
        for j in range(o):
            params.append((0.35, 0.3 / 1.85**i, 16 * o**2 / 32**2, np.pi / o * j))
    fx, fy = np.meshgrid(np.arange(-n / 2, n / 2), np.arange(-n / 2, n / 2))
    fr = np.fft.fftshift(np.sqrt(fx**2 + fy**2))
    t = np.fft.fftshift(np.angle(fx + 1j * fy))
    # gistGabor
    x = np.fft.fft2(np.pad(out, be, mode="symmetric"))
    g = []
    for p0, p1, p2, p3 in params:
        tr = t + p3
        tr = tr + 2 * np.pi * (tr < -np.pi) - 2 * np.pi * (tr > np.pi)
        G = np.exp(-10 * p0 * (fr / n / p1 - 1) ** 2 - 2 * p2 * np.pi * tr**2)
        ig = np.abs(np.fft.ifft2(x * G))[be : n - be, be : n - be]
        e = np.fix(np.linspace(0, ig.shape[0], n_blocks + 1)).astype(int)
        v = np.empty((n_blocks, n_blocks))
        for xx in range(n_blocks):
            for yy in range(n_blocks):
                v[xx, yy] = ig[e[xx] : e[xx + 1], e[yy] : e[yy + 1]].mean()
        g.extend(v.ravel(order="F"))  # MATLAB reshape is column-major
    return np.array(g)


def test_lmgist_matches_literal_transcription_on_square_image():
    img = _texture(128, 128, seed=3, colour=False)
    ours = Gist().compute(img)
    ref = _lmgist_literal(img)
    assert ours.shape == ref.shape == (512,)
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-12)


def test_lmgist_literal_other_settings():
    img = _texture(64, 64, seed=4, colour=False)
    ours = Gist(orientations_per_scale=(6, 4), n_blocks=3, image_size=64,
                fc_prefilter=3, boundary=16).compute(img)
    ref = _lmgist_literal(img, orientations=(6, 4), n_blocks=3, fc=3, be=16)
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- lengths
@pytest.mark.parametrize(
    "desc, expected",
    [
        (Gist(), 32 * 16),
        (PanoramicGist(), 32 * 4),
        (Gist(orientations_per_scale=(4, 6), n_blocks=3), 10 * 9),
        (Gist(layout="bands", n_bands=5, orientations_per_scale=[8, 4]), 12 * 5),
        (PayaGist(), 2 * 8 * 4),
        (PayaGist(paya_orientations=6, n_bands=3), 2 * 6 * 3),
        (Gist(variant="paya", paya_orientations=4, n_blocks=2), 2 * 4 * 4),
    ],
)
@pytest.mark.parametrize("shape", [(40, 90), (64, 48, 3)])
def test_output_length(desc, expected, shape):
    img = _texture(*shape[:2], colour=len(shape) == 3)
    out = desc.compute(img)
    assert out.shape == (expected,) == (desc.output_length(shape),)
    assert out.dtype == np.float64 and np.all(np.isfinite(out))


# --------------------------------------------------------------------------- invariance
@pytest.mark.parametrize(
    "desc, shape",
    [
        (PanoramicGist(), (48, 100)),  # rows upsampled 48 -> 128
        (PanoramicGist(image_size=32, n_bands=3), (80, 75)),  # rows downsampled, odd width
        (PanoramicGist(image_size=None, orientations_per_scale=(4, 4)), (30, 64)),
        (PayaGist(), (40, 96)),
        (PayaGist(paya_orientations=5, n_bands=3, paya_wavelength=5.0), (33, 51)),
    ],
)
def test_panoramic_variants_are_invariant_to_column_rolls(desc, shape):
    img = _texture(*shape, seed=1)
    ref = desc.compute(img)
    for q in (1, 2, 7, shape[1] // 2, shape[1] - 1):
        np.testing.assert_allclose(desc.compute(np.roll(img, q, axis=1)), ref, rtol=0, atol=1e-9)


def test_grid_layout_is_not_roll_invariant():
    # the invariance test above can fail: the grid layout does change under a roll
    img = _texture(48, 100, seed=1)
    a = Gist().compute(img)
    b = Gist().compute(np.roll(img, 25, axis=1))
    assert np.abs(a - b).max() > 1e-3


# --------------------------------------------------------------------------- orientation
@pytest.mark.parametrize("j", range(8))
def test_lmgist_grating_peaks_in_its_orientation(j):
    scale = 1
    desc = Gist(orientations_per_scale=(8, 8, 8), n_blocks=1)
    img = _grating(128, 128, 0.3 / 1.85**scale, -math.pi * j / 8)
    energy = desc.compute(img).reshape(3, 8)  # scale x orientation (one block)
    assert int(np.argmax(energy[scale])) == j


@pytest.mark.parametrize("j", [1, 2, 3, 5])
def test_lmgist_grating_orientation_on_wide_image(j):
    # 4:1 image without resizing: only per-axis frequencies keep the angle right
    desc = Gist(layout="bands", n_bands=1, image_size=None, orientations_per_scale=(8, 8))
    img = _grating(64, 256, 0.3 / 1.85, -math.pi * j / 8)
    energy = desc.compute(img).reshape(2, 8)
    assert int(np.argmax(energy[1])) == j


def test_row_resampling_keeps_orientation():
    # 45 degree grating on a 64-row image upsampled to 128 rows: anisotropic pixels are
    # compensated by dividing the horizontal frequencies by the row scale
    desc = PanoramicGist(n_bands=1, orientations_per_scale=(8, 8, 8))
    img = _grating(64, 200, 0.3 / 1.85**2 * 2, -math.pi * 2 / 8)  # scale 2 after x2 resize
    energy = desc.compute(img).reshape(3, 8)
    assert int(np.argmax(energy[2])) == 2


@pytest.mark.parametrize("j", range(6))
def test_paya_grating_peaks_in_its_orientation(j):
    desc = PayaGist(paya_orientations=6, n_bands=1, paya_wavelength=8.0)
    img = _grating(64, 128, 1 / 8.0, -math.pi * j / 6)
    energy = desc.compute(img).reshape(2, 6)  # level x orientation
    assert int(np.argmax(energy[0])) == j


def test_paya_fft_filtering_matches_explicit_wrap_padded_filter2d():
    """Brute-force reference: cv2.filter2D on a wrap/mirror-padded image."""
    rng = np.random.default_rng(2)
    grey = rng.integers(0, 256, (24, 30)).astype(np.uint8)
    for layout in ("bands", "grid"):
        circular = layout == "bands"
        desc = Gist(variant="paya", layout=layout, paya_orientations=3, n_bands=2,
                    n_blocks=2, paya_wavelength=4.0)
        ours = desc.compute(grey).reshape(2, 3, -1)
        level0 = grey / 255.0
        levels = (level0, gist_mod._binomial_blur(level0, circular)[::2])
        for lev, img in enumerate(levels):
            for j in range(3):
                even, odd = gist_mod._paya_kernels(4.0, -math.pi * j / 3)
                if lev == 1:
                    even, odd = gist_mod._dilate_columns(even), gist_mod._dilate_columns(odd)
                responses = []
                for k in (even, odd):
                    kh, kw = k.shape[0] // 2, k.shape[1] // 2
                    x = np.pad(img, ((kh, kh), (0, 0)), mode="symmetric")
                    x = np.pad(x, ((0, 0), (kw, kw)), mode="wrap" if circular else "symmetric")
                    y = cv2.filter2D(x, cv2.CV_64F, k, borderType=cv2.BORDER_CONSTANT)
                    responses.append(y[kh : kh + img.shape[0], kw : kw + img.shape[1]])
                mag = np.hypot(*responses)
                if circular:
                    e = np.linspace(0, img.shape[0], 3).astype(int)
                    ref = [mag[e[b] : e[b + 1]].mean() for b in range(2)]
                else:
                    er = np.linspace(0, img.shape[0], 3).astype(int)
                    ec = np.linspace(0, img.shape[1], 3).astype(int)
                    ref = [mag[er[r] : er[r + 1], ec[c] : ec[c + 1]].mean()
                           for c in range(2) for r in range(2)]
                np.testing.assert_allclose(ours[lev, j], ref, rtol=1e-10, atol=1e-14)


def test_row_resampling_matrix():
    m = gist_mod._resample_rows_matrix(10, 10)
    np.testing.assert_allclose(m, np.eye(10), atol=1e-15)
    for n_in, n_out, tol in ((10, 25, 1e-9), (40, 7, 0.05)):
        m = gist_mod._resample_rows_matrix(n_in, n_out)
        np.testing.assert_allclose(m.sum(axis=1), 1.0)  # constants are preserved
        assert m.min() >= 0
        # a ramp maps onto the output pixel centres away from the edges (exactly when
        # interpolating; within a small fraction of a pixel with the widened kernel)
        ramp = m @ np.arange(n_in, dtype=float)
        inner = slice(n_out // 4, 3 * n_out // 4)
        centres = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
        np.testing.assert_allclose(ramp[inner], centres[inner], atol=tol)


# --------------------------------------------------------------------------- errors etc.
def test_too_small_image_raises():
    with pytest.raises(ValueError, match="too small"):
        Gist().compute(np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError, match="too small"):
        Gist().output_length((3, 40))
    with pytest.raises(ValueError, match="too small"):
        PanoramicGist(n_bands=4).compute(np.zeros((3, 50), np.uint8))
    with pytest.raises(ValueError, match="too small"):
        PayaGist(n_bands=4).compute(np.zeros((6, 50), np.uint8))  # 2x level has 3 rows
    assert PayaGist(n_bands=4).output_length((7, 50)) == 64
    with pytest.raises(ValueError, match="image_size"):
        Gist(image_size=3).compute(np.zeros((40, 40), np.uint8))


@pytest.mark.parametrize(
    "kwargs, exc",
    [
        ({"layout": "rings"}, ValueError),
        ({"variant": "gabor"}, ValueError),
        ({"orientations_per_scale": ()}, TypeError),
        ({"orientations_per_scale": (8, 0)}, ValueError),
        ({"n_blocks": 0}, ValueError),
        ({"fc_prefilter": 0}, ValueError),
        ({"boundary": -1}, ValueError),
        ({"homomorphic": "yes"}, TypeError),
        ({"paya_wavelength": 1.0}, ValueError),
    ],
)
def test_bad_parameters(kwargs, exc):
    with pytest.raises(exc):
        Gist(**kwargs).compute(_texture(32, 32))


def test_bad_images():
    with pytest.raises(ValueError):
        Gist().compute(np.full((32, 32), np.nan))
    with pytest.raises(TypeError):
        Gist().compute(np.zeros((32, 32), dtype=bool))


def test_constant_image_gives_zeros():
    for desc in (Gist(), PanoramicGist(), PayaGist()):
        out = desc.compute(np.full((40, 64), 77, np.uint8))
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(out, 0.0, atol=1e-12)


def test_params_roundtrip_pickle_and_cache():
    desc = PanoramicGist(orientations_per_scale=(4, 4), n_bands=3)
    params = desc.get_params()
    json.dumps(params)
    assert params["layout"] == "bands" and params["orientations_per_scale"] == [4, 4]
    assert PanoramicGist(**params) == desc
    img = _texture(40, 64)
    out = desc.compute(img)
    assert desc.__dict__.get("_filter_cache")  # bank cached ...
    assert desc.get_params() == params  # ... without touching the parameters
    blob = pickle.dumps(desc)
    assert len(blob) < 2000  # the cache is not pickled
    clone = pickle.loads(blob)
    np.testing.assert_array_equal(clone.compute(img), out)
    np.testing.assert_array_equal(desc.compute(img), out)  # cached path == fresh path
    desc.set_params(orientations_per_scale=(4, 4, 4))  # the cache key follows params
    assert desc.compute(img).shape == (12 * 3,)


def test_functional_twin_and_names():
    img = _texture(40, 64)
    np.testing.assert_array_equal(gist(img, layout="bands"), PanoramicGist().compute(img))
    np.testing.assert_array_equal(gist(img, variant="paya", layout="bands"),
                                  PayaGist().compute(img))
    assert (Gist.name, PanoramicGist.name, PayaGist.name) == ("gist", "gist_panoramic", "gist_paya")


def test_colour_and_grey_input_agree():
    img = _texture(40, 64)
    np.testing.assert_array_equal(Gist().compute(img), Gist().compute(to_grey(img)))


@pytest.mark.skipif(
    importlib.util.find_spec("fabplace.descriptors.homomorphic") is None,
    reason="fabplace.descriptors.homomorphic not written yet",
)
def test_homomorphic_pretreatment():
    from fabplace.descriptors.homomorphic import homomorphic_filter

    img = _texture(40, 96, seed=5)
    for cls in (PanoramicGist, PayaGist):
        plain = cls().compute(img)
        filt = cls(homomorphic=True)
        out = filt.compute(img)
        expected = cls()._from_grey(homomorphic_filter(to_grey(img).astype(np.float64)))
        np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-12)
        assert np.abs(out - plain).max() > 1e-6
        # the filter is circular along the columns: still rotation invariant
        np.testing.assert_allclose(filt.compute(np.roll(img, 17, axis=1)), out, atol=1e-9)


def test_real_images():
    lip6 = sorted((DATA / "lip6-outdoor" / "images").glob("*.png"))[:1]
    nordland = sorted((DATA / "nordland-64x32" / "reference").glob("*.png"))[:1]
    if not lip6 or not nordland:
        pytest.skip(f"lip6-outdoor / nordland-64x32 data not found under {DATA}")
    for path in lip6 + nordland:
        img = read_image(path)
        for desc in (Gist(), PanoramicGist(), PayaGist()):
            out = desc.compute(img)
            assert out.shape == (desc.output_length(img.shape),)
            assert np.all(np.isfinite(out)) and out.max() > 0
