"""Tests for fabplace.descriptors.colour (RGB + HSL histogram, paper B)."""
import colorsys
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from fabplace.descriptors.colour import ColourHistogram, colour_histogram
from fabplace.exceptions import ImageError
from fabplace.images import read_image

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _random_rgb(h=30, w=40, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _channels(out, n_channels, bins):
    return out.reshape(n_channels, bins)


def _reference(img, bins, channels, exclude_grey, s_thr):
    """Per-pixel reference with Python's colorsys (HLS in [0, 1]) and explicit bins."""
    hist = {c: np.zeros(bins) for c in channels}
    n_hue = 0
    for r, g, b in img.reshape(-1, 3).astype(float):
        h, l, s = colorsys.rgb_to_hls(r / 255, g / 255, b / 255)
        vals = {"r": r / 256, "g": g / 256, "b": b / 256, "h": h, "l": l, "s": s}
        for c in channels:
            if c == "h" and exclude_grey and s < s_thr:
                continue
            hist[c][min(int(vals[c] * bins), bins - 1)] += 1
        n_hue += not (exclude_grey and s < s_thr)
    n = img.shape[0] * img.shape[1]
    return np.concatenate(
        [hist[c] / (max(n_hue, 1) if c == "h" else n) for c in channels]
    )


def _off_edges(img, bins, s_thr):
    """Keep pixels whose H, L, S are not within 1e-4 of a bin edge or the S threshold
    (float32 OpenCV and float64 colorsys may round such values to different bins)."""
    keep = []
    edges = np.arange(bins + 1) / bins
    for px in img.reshape(-1, 3):
        h, l, s = colorsys.rgb_to_hls(*(px / 255.0))
        close = [np.min(np.abs(v - edges)) < 1e-4 for v in (h, l, s)]
        if not any(close) and abs(s - s_thr) > 1e-4:
            keep.append(px)
    return np.array(keep, dtype=np.uint8)[None]  # one row of pixels


@pytest.mark.parametrize("bins", [3, 4, 7])
@pytest.mark.parametrize("exclude_grey", [True, False])
def test_matches_colorsys_reference(bins, exclude_grey):
    img = _off_edges(_random_rgb(20, 30, seed=bins), bins, 0.1)
    # add exactly grey pixels (S = 0), which the hue histogram must skip when asked
    grey = np.repeat(np.array([[10], [100], [200]], np.uint8), 3, axis=1)[None]
    img = np.concatenate([img, grey], axis=1)
    desc = ColourHistogram(bins=bins, exclude_grey_hue=exclude_grey)
    ref = _reference(img, bins, "rgbhsl", exclude_grey, 0.1)
    np.testing.assert_allclose(desc.compute(img), ref, rtol=0, atol=1e-12)


def test_each_channel_sums_to_one():
    out = ColourHistogram().compute(_random_rgb())
    np.testing.assert_allclose(_channels(out, 6, 4).sum(axis=1), 1.0, atol=1e-12)
    assert np.all(out >= 0)


def test_pure_red():
    img = np.zeros((8, 10, 3), np.uint8)
    img[..., 0] = 255
    r, g, b, h, s, l = _channels(ColourHistogram().compute(img), 6, 4)
    np.testing.assert_array_equal(r, [0, 0, 0, 1])
    np.testing.assert_array_equal(g, [1, 0, 0, 0])
    np.testing.assert_array_equal(b, [1, 0, 0, 0])
    np.testing.assert_array_equal(h, [1, 0, 0, 0])  # hue 0 degrees
    np.testing.assert_array_equal(s, [0, 0, 0, 1])  # fully saturated
    np.testing.assert_array_equal(l, [0, 0, 1, 0])  # L = 0.5: bin 2 of [0, .25, .5, .75]
    l3 = _channels(ColourHistogram(bins=3).compute(img), 6, 3)[5]
    np.testing.assert_array_equal(l3, [0, 1, 0])  # the true middle bin


def test_hue_bins_cover_the_circle():
    # pure hues 0, 120, 240 degrees (red, green, blue) with 3 bins: one per bin
    img = np.zeros((1, 3, 3), np.uint8)
    img[0, 0, 0] = img[0, 1, 1] = img[0, 2, 2] = 255
    h = _channels(ColourHistogram(bins=3).compute(img), 6, 3)[3]
    np.testing.assert_allclose(h, [1 / 3, 1 / 3, 1 / 3])


def test_all_grey_image_has_empty_hue_histogram():
    img = np.repeat(np.linspace(0, 255, 50).astype(np.uint8)[None, :, None], 3, axis=2)
    out = _channels(ColourHistogram().compute(img), 6, 4)
    np.testing.assert_array_equal(out[3], 0.0)  # documented: no hue at all
    np.testing.assert_allclose(out[[0, 1, 2, 4, 5]].sum(axis=1), 1.0)
    # without the exclusion OpenCV's H = 0 piles every grey pixel into bin 0
    h = _channels(ColourHistogram(exclude_grey_hue=False).compute(img), 6, 4)[3]
    np.testing.assert_array_equal(h, [1, 0, 0, 0])


def test_hue_is_renormalised_over_saturated_pixels():
    img = np.zeros((1, 4, 3), np.uint8)
    img[0, 0] = (255, 0, 0)  # red, hue bin 0
    img[0, 1] = (0, 0, 255)  # blue, 240 degrees -> bin 2 of 4
    img[0, 2:] = 128  # grey, excluded
    h = _channels(ColourHistogram().compute(img), 6, 4)[3]
    np.testing.assert_allclose(h, [0.5, 0, 0.5, 0])


def test_saturation_threshold():
    img = np.zeros((1, 2, 3), np.uint8)
    img[0, 0] = (255, 0, 0)  # red, hue bin 0
    img[0, 1] = (115, 115, 140)  # faint blue, 240 deg: S = (25/255) / 1 ~ 0.098 < 0.1
    h = _channels(ColourHistogram().compute(img), 6, 4)[3]
    np.testing.assert_allclose(h, [1, 0, 0, 0])
    h = _channels(ColourHistogram(saturation_threshold=0.05).compute(img), 6, 4)[3]
    np.testing.assert_allclose(h, [0.5, 0, 0.5, 0])


def test_exact_roll_and_permutation_invariance():
    img = _random_rgb(24, 36, seed=4)
    desc = ColourHistogram(bins=5)
    ref = desc.compute(img)
    for q in (1, 5, 18, 35):
        np.testing.assert_array_equal(desc.compute(np.roll(img, q, axis=1)), ref)
    perm = np.random.default_rng(0).permutation(24 * 36)
    shuffled = img.reshape(-1, 3)[perm].reshape(img.shape)
    np.testing.assert_array_equal(desc.compute(shuffled), ref)


def test_grey_input_is_rejected():
    with pytest.raises(ImageError, match=r"RGB image \(H, W, 3\), got \(10, 12\)"):
        ColourHistogram().compute(np.zeros((10, 12), np.uint8))
    with pytest.raises(ImageError, match="RGB"):
        ColourHistogram().compute(np.zeros((10, 12, 1), np.uint8))
    with pytest.raises(ValueError, match="RGB"):
        ColourHistogram().output_length((10, 12))
    with pytest.raises(ValueError):
        ColourHistogram().compute(np.full((4, 4, 3), np.nan))


@pytest.mark.parametrize("bins, channels", [(4, "rgbhsl"), (8, "rgbhsl"), (3, "hs"), (2, "L")])
def test_length_and_channel_order(bins, channels):
    img = _random_rgb(seed=7)
    desc = ColourHistogram(bins=bins, channels=channels)
    out = desc.compute(img)
    assert out.shape == (len(channels) * bins,) == (desc.output_length(img.shape),)
    full = _channels(ColourHistogram(bins=bins).compute(img), 6, bins)
    order = ["rgbhsl".index(c) for c in channels.lower()]
    np.testing.assert_array_equal(out.reshape(len(channels), bins), full[order])


@pytest.mark.parametrize(
    "kwargs, exc",
    [({"bins": 0}, ValueError), ({"bins": 2.5}, TypeError), ({"channels": "rgbx"}, ValueError),
     ({"channels": "rr"}, ValueError), ({"channels": ""}, TypeError),
     ({"saturation_threshold": -0.1}, ValueError), ({"exclude_grey_hue": 1}, TypeError)],
)
def test_bad_parameters(kwargs, exc):
    with pytest.raises(exc):
        ColourHistogram(**kwargs).compute(_random_rgb())


def test_params_pickle_and_twin():
    desc = ColourHistogram(bins=6, channels="hsl", saturation_threshold=0.2)
    params = desc.get_params()
    json.dumps(params)
    assert ColourHistogram(**params) == desc == pickle.loads(pickle.dumps(desc))
    img = _random_rgb(seed=9)
    np.testing.assert_array_equal(colour_histogram(img, **params), desc.compute(img))
    assert ColourHistogram.name == "colour"


def test_real_image():
    path = DATA / "lip6-outdoor" / "images" / "outdoor_kennedylong_000000.png"
    if not path.exists():
        pytest.skip(f"lip6-outdoor data not found at {path.parent}")
    out = ColourHistogram().compute(read_image(path))
    assert out.shape == (24,)
    sums = _channels(out, 6, 4).sum(axis=1)
    np.testing.assert_allclose(sums[[0, 1, 2, 4, 5]], 1.0)
    assert sums[3] == pytest.approx(1.0) or sums[3] == 0.0
