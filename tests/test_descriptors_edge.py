"""Tests for fabplace.descriptors.edge_histogram (MPEG-7 EHD, local and slices)."""
import importlib.util
import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from fabplace.descriptors.edge_histogram import (
    EDGE_TYPES,
    EdgeHistogram,
    EdgeSliceHistogram,
    edge_block_size,
    edge_histogram,
)
from fabplace.images import read_image

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
V, H, D45, D135, ND = range(5)


def _xm_reference(grey, b, layout="local", n_slices=4, threshold=11.0):
    """Loop-by-loop EHD in the style of the MPEG-7 XM (EdgeHistogramGeneration)."""
    grey = np.asarray(grey, dtype=np.float64)
    height, width = grey.shape
    n_reg = 16 if layout == "local" else n_slices
    hist = np.zeros((n_reg, 5))
    count = np.zeros(n_reg)
    for j in range(0, height - b + 1, b):
        for i in range(0, width - b + 1, b):
            if layout == "local":
                reg = (i * 4) // width + ((j * 4) // height) * 4
            else:
                reg = (j * n_slices) // height
            count[reg] += 1
            blk = grey[j : j + b, i : i + b]
            hb = b // 2
            a0, a1 = blk[:hb, :hb].mean(), blk[:hb, hb:].mean()
            a2, a3 = blk[hb:, :hb].mean(), blk[hb:, hb:].mean()
            strengths = [
                abs(a0 - a1 + a2 - a3), abs(a0 + a1 - a2 - a3), math.sqrt(2) * abs(a0 - a3),
                math.sqrt(2) * abs(a1 - a2), 2 * abs(a0 - a1 - a2 + a3),
            ]
            kind, best = 0, strengths[0]
            for t in range(1, 5):
                if strengths[t] > best:  # a later type wins only when strictly greater
                    kind, best = t, strengths[t]
            if best >= threshold:
                hist[reg, kind] += 1
    return (hist / count[:, None]).ravel()


def _block_pattern(height, width, b, pattern):
    """Tile a (2, 2) sub-block pattern of grey levels over every b x b block."""
    tile = np.kron(np.asarray(pattern, dtype=np.float64), np.ones((b // 2, b // 2)))
    return np.tile(tile, (height // b, width // b)).astype(np.uint8)


def test_block_size_rule():
    assert edge_block_size(192, 240) == (1, 6)  # sqrt(46080 / 1100) = 6.47 -> 6
    assert edge_block_size(120, 160) == (1, 4)  # 4.18 -> 4
    assert edge_block_size(70, 70) == (1, 2)  # 2.1 -> 2
    assert edge_block_size(32, 64) == (3, 4)  # enlarged x3 to 96 x 192: 4.09 -> 4
    assert edge_block_size(10, 10) == (7, 2)  # minimum 2
    assert edge_block_size(480, 640) == (1, 16)  # 16.7 -> 16


@pytest.mark.parametrize(
    "pattern, kind",
    [
        ([[0, 255], [0, 255]], V),  # left dark, right bright
        ([[255, 255], [0, 0]], H),
        ([[255, 128], [128, 0]], D45),
        ([[128, 255], [0, 128]], D135),
        ([[255, 0], [0, 255]], ND),  # 2 x 2 checkerboard at sub-block scale
        ([[0, 12], [36, 24]], H),  # tie e_h = e_nd = 48: the earlier type (h) wins
        ([[0, 36], [12, 24]], V),  # tie e_v = e_nd = 48: v wins
    ],
)
@pytest.mark.parametrize("layout", ["local", "slices"])
def test_single_edge_type_everywhere(pattern, kind, layout):
    img = _block_pattern(192, 240, 6, pattern)  # b = 6 tiles 192 x 240 exactly
    desc = EdgeHistogram(layout=layout)
    out = desc.compute(img).reshape(-1, 5)
    expected = np.zeros_like(out)
    expected[:, kind] = 1.0
    np.testing.assert_array_equal(out, expected)


def test_uniform_image_gives_zeros():
    for layout in ("local", "slices"):
        out = EdgeHistogram(layout=layout).compute(np.full((100, 130, 3), 90, np.uint8))
        np.testing.assert_array_equal(out, 0.0)


def test_threshold():
    # step of height d: e_v = 2 d; a block has an edge iff 2 d >= T_e = 11
    for d, expected in ((5, 0.0), (6, 1.0)):
        img = _block_pattern(192, 240, 6, [[100, 100 + d], [100, 100 + d]])
        out = EdgeHistogram().compute(img).reshape(16, 5)
        np.testing.assert_array_equal(out[:, V], expected)
    img = _block_pattern(192, 240, 6, [[100, 105], [100, 105]])
    assert EdgeHistogram(threshold=10.0).compute(img).reshape(16, 5)[:, V].min() == 1.0


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("layout, n_slices", [("local", 4), ("slices", 1), ("slices", 3)])
def test_matches_xm_reference_with_ties(seed, layout, n_slices):
    # sub-block values from a tiny set produce many exact ties between edge types;
    # sizes are not multiples of b, so partial blocks at the borders are dropped
    rng = np.random.default_rng(seed)
    b = 4
    levels = np.array([0, 12, 24, 36], dtype=np.uint8)  # (0, 12, 36, 24) ties h and nd
    sub = levels[rng.integers(0, 4, (41, 53))]
    grey = np.kron(sub, np.ones((b // 2, b // 2), np.uint8))[:79, :103]
    desc = EdgeHistogram(layout=layout, n_slices=n_slices, block_size=b, min_side=1)
    ref = _xm_reference(grey, b, layout, n_slices)
    np.testing.assert_array_equal(desc.compute(grey), ref)


def test_rgb_grey_is_channel_mean():
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    grey = img.astype(np.float64).mean(axis=2)
    _, b = edge_block_size(90, 120)
    np.testing.assert_allclose(EdgeHistogram().compute(img), _xm_reference(grey, b))


def test_small_images_are_enlarged_by_replication():
    rng = np.random.default_rng(6)
    img = rng.integers(0, 256, (32, 64), dtype=np.uint8)
    big = np.repeat(np.repeat(img, 3, axis=0), 3, axis=1)  # factor 3: 96 x 192
    np.testing.assert_array_equal(
        EdgeHistogram().compute(img), EdgeHistogram(min_side=1).compute(big)
    )


def test_slices_invariant_to_rolls_by_multiples_of_block_side():
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, (192, 240, 3), dtype=np.uint8)  # b = 6 divides 240
    desc = EdgeSliceHistogram()
    ref = desc.compute(img)
    for q in (6, 12, 60, 234):
        np.testing.assert_array_equal(desc.compute(np.roll(img, q, axis=1)), ref)
    # the property is not vacuous: other shifts re-cut the blocks
    assert not np.array_equal(desc.compute(np.roll(img, 3, axis=1)), ref)
    # the local layout is not pan invariant
    assert not np.array_equal(
        EdgeHistogram().compute(np.roll(img, 60, axis=1)), EdgeHistogram().compute(img)
    )


def test_slices_with_forced_block_size_on_panorama():
    # 128 x 512 panorama: the MPEG-7 rule gives b = 6 (512 % 6 != 0); b = 8 divides 512
    rng = np.random.default_rng(8)
    img = rng.integers(0, 256, (128, 512), dtype=np.uint8)
    desc = EdgeSliceHistogram(block_size=8, n_slices=2)
    ref = desc.compute(img)
    for q in (8, 64, 504):
        np.testing.assert_array_equal(desc.compute(np.roll(img, q, axis=1)), ref)


@pytest.mark.parametrize("desc, length", [
    (EdgeHistogram(), 80), (EdgeSliceHistogram(), 20),
    (EdgeHistogram(layout="slices", n_slices=1), 5), (EdgeSliceHistogram(n_slices=7), 35),
])
def test_lengths(desc, length):
    img = np.random.default_rng(0).integers(0, 256, (80, 110), dtype=np.uint8)
    out = desc.compute(img)
    assert out.shape == (length,) == (desc.output_length(img.shape),)
    assert out.min() >= 0 and out.max() <= 1
    assert np.all(out.reshape(-1, 5).sum(axis=1) <= 1 + 1e-12)


def test_too_small_images_raise():
    with pytest.raises(ValueError, match="too few"):
        EdgeHistogram().compute(np.zeros((1, 1000), np.uint8))  # one row of blocks
    with pytest.raises(ValueError, match="slices"):
        EdgeSliceHistogram(n_slices=100).output_length((70, 70))  # 35 block rows
    with pytest.raises(ValueError, match="without any block"):
        # 5 block rows (tops 0, 4, ..., 16) in 22 rows cut into 5 slices: block tops
        # fall in slices 0, 0, 1, 2, 3, so the last slice has no block
        EdgeSliceHistogram(n_slices=5, block_size=4, min_side=1).output_length((22, 40))


@pytest.mark.parametrize(
    "kwargs, exc",
    [({"layout": "global"}, ValueError), ({"n_slices": 0}, ValueError),
     ({"threshold": -1}, ValueError), ({"block_size": 5}, ValueError),
     ({"block_size": 0}, ValueError), ({"min_side": 2.0}, TypeError),
     ({"homomorphic": None}, TypeError)],
)
def test_bad_parameters(kwargs, exc):
    with pytest.raises(exc):
        EdgeHistogram(**kwargs).compute(np.zeros((80, 80), np.uint8))


def test_params_pickle_twin_and_names():
    desc = EdgeSliceHistogram(n_slices=3, threshold=9.5, block_size=4)
    params = desc.get_params()
    json.dumps(params)
    assert params["layout"] == "slices"
    assert EdgeSliceHistogram(**params) == desc == pickle.loads(pickle.dumps(desc))
    img = np.random.default_rng(1).integers(0, 256, (80, 96, 3), dtype=np.uint8)
    np.testing.assert_array_equal(edge_histogram(img, **params), desc.compute(img))
    assert (EdgeHistogram.name, EdgeSliceHistogram.name) == ("edge", "edge_slices")
    assert EDGE_TYPES[0] == "vertical" and EDGE_TYPES[4] == "nondirectional"


@pytest.mark.skipif(
    importlib.util.find_spec("fabplace.descriptors.homomorphic") is None,
    reason="fabplace.descriptors.homomorphic not written yet",
)
def test_homomorphic_pretreatment():
    from fabplace.descriptors.homomorphic import homomorphic_filter

    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    desc = EdgeHistogram(homomorphic=True)
    grey = img.astype(np.float64).sum(axis=2) / 3.0
    expected = EdgeHistogram()._from_grey(homomorphic_filter(grey))
    np.testing.assert_array_equal(desc.compute(img), expected)


def test_real_images():
    lip6 = DATA / "lip6-outdoor" / "images" / "outdoor_kennedylong_000000.png"
    nordland = sorted((DATA / "nordland-64x32" / "reference").glob("*.png"))[:1]
    if not lip6.exists() or not nordland:
        pytest.skip(f"lip6-outdoor / nordland-64x32 data not found under {DATA}")
    for path in (lip6, nordland[0]):
        img = read_image(path)
        for desc in (EdgeHistogram(), EdgeSliceHistogram()):
            out = desc.compute(img)
            assert out.shape == (desc.output_length(img.shape),)
            assert 0 < out.sum() and out.max() <= 1
