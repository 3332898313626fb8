"""Tests for fabplace.features: SIFT/ORB extraction and the Features container."""
import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from fabplace.exceptions import FabplaceError
from fabplace.features import (
    Features,
    OrbExtractor,
    SiftExtractor,
    extractor_from_params,
    make_extractor,
)
from fabplace.images import read_image, to_grey

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LIP6 = DATA / "lip6-outdoor" / "images"

EXTRACTORS = [SiftExtractor(), OrbExtractor()]
IDS = ["sift", "orb"]


def _texture(h=192, w=240, seed=0):
    """Blurred noise: plenty of blob- and corner-like structure, no data files needed."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h // 4, w // 4), dtype=np.uint8)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return np.stack([img, np.roll(img, 3, axis=1), img[::-1]], axis=2)  # RGB, channels differ


def _lip6(name="outdoor_kennedylong_000000.png"):
    path = LIP6 / name
    if not path.exists():
        pytest.skip(f"lip6-outdoor data not found at {LIP6}")
    return read_image(path)


# ----------------------------------------------------------------------------- Features
def test_features_empty():
    f = Features.empty(128, binary=False)
    assert f.n == 0 and f.keypoints.shape == (0, 4) and f.descriptors.shape == (0, 128)
    assert f.descriptors.dtype == np.float32 and not f.binary
    g = Features.empty(32, binary=True)
    assert g.descriptors.shape == (0, 32) and g.descriptors.dtype == np.uint8 and g.binary


def test_features_validation():
    kp = np.zeros((3, 4))
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        Features(np.zeros((3, 3)), np.zeros((3, 128)))
    with pytest.raises(ValueError, match="3 keypoints but 2"):
        Features(kp, np.zeros((2, 128)))
    with pytest.raises(TypeError, match="uint8"):
        Features(kp, np.zeros((3, 32), np.float32), binary=True)
    f = Features(kp, np.zeros((3, 128), np.float64))
    assert f.keypoints.dtype == np.float32 and f.descriptors.dtype == np.float32
    with pytest.raises(Exception):  # frozen
        f.binary = True
    assert f == Features(kp, np.zeros((3, 128), np.float32))
    assert f != Features(kp, np.ones((3, 128), np.float32))
    assert pickle.loads(pickle.dumps(f)) == f


# ----------------------------------------------------------------------------- extraction
@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_uniform_image_gives_no_keypoints(ex):
    for img in (np.full((120, 160), 128, np.uint8), np.zeros((120, 160, 3), np.uint8)):
        f = ex.extract(img)
        assert f.n == 0
        assert f.keypoints.shape == (0, 4)
        assert f.descriptors.shape == (0, ex.descriptor_size)
        assert f.descriptors.dtype == ex.descriptor_dtype
        assert f.binary == ex.binary


@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_tiny_image_gives_no_keypoints(ex):
    f = ex.extract(_texture(8, 8))
    assert f.n == 0 and f.descriptors.shape == (0, ex.descriptor_size)


@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_synthetic_texture_keypoints(ex):
    img = _texture()
    f = ex.extract(img)
    assert f.n > 20
    assert f.descriptors.shape == (f.n, ex.descriptor_size)
    assert f.descriptors.dtype == ex.descriptor_dtype
    h, w = img.shape[:2]
    assert np.all((f.keypoints[:, 0] >= 0) & (f.keypoints[:, 0] < w))
    assert np.all((f.keypoints[:, 1] >= 0) & (f.keypoints[:, 1] < h))
    assert np.all(f.keypoints[:, 2] > 0)
    # Same as calling OpenCV directly on the grey image.
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    kps, desc = ex._create().detectAndCompute(grey, None)
    np.testing.assert_array_equal(f.descriptors, desc)
    np.testing.assert_allclose(f.keypoints[:, :2], [k.pt for k in kps])


def test_sift_on_lip6_image():
    img = _lip6()
    f = SiftExtractor().extract(img)
    assert f.n > 50
    assert f.descriptors.shape == (f.n, 128) and f.descriptors.dtype == np.float32
    assert np.isfinite(f.descriptors).all()


def test_orb_on_lip6_image():
    img = _lip6()
    f = OrbExtractor(n_features=300).extract(img)
    assert 50 < f.n <= 300
    assert f.descriptors.shape == (f.n, 32) and f.descriptors.dtype == np.uint8


@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_colour_and_grey_give_same_keypoints(ex):
    try:
        img = _lip6()
    except pytest.skip.Exception:
        img = _texture()
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    fc, fg = ex.extract(img), ex.extract(grey)
    assert fc.n > 0
    np.testing.assert_array_equal(fc.keypoints, fg.keypoints)
    np.testing.assert_array_equal(fc.descriptors, fg.descriptors)
    # BGR input is a different grey image, so RGB order really matters.
    fb = ex.extract(np.ascontiguousarray(img[:, :, ::-1]))
    assert fb.n != fc.n or not np.array_equal(fb.keypoints, fc.keypoints)


@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_extraction_deterministic(ex):
    img = _texture(seed=3)
    a, b = ex.extract(img), ex.extract(img)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


def test_n_features_limits_count():
    img = _texture()
    n_all = SiftExtractor().extract(img).n
    assert n_all > 30
    assert SiftExtractor(n_features=10).extract(img).n <= 12  # OpenCV keeps ties at the cut
    assert OrbExtractor(n_features=25).extract(img).n <= 25


# ----------------------------------------------------------------------------- params, factory
@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_params_roundtrip_and_pickle(ex):
    params = ex.get_params()
    assert json.loads(json.dumps(params)) == params
    again = make_extractor(ex.name, **params)
    assert again == ex and again.get_params() == params
    assert extractor_from_params(ex.name, params) == ex
    clone = pickle.loads(pickle.dumps(ex))
    img = _texture()
    np.testing.assert_array_equal(clone.extract(img).descriptors, ex.extract(img).descriptors)


def test_attributes():
    s, o = SiftExtractor(), OrbExtractor()
    assert (s.name, s.binary, s.descriptor_size) == ("sift", False, 128)
    assert s.descriptor_dtype == np.float32
    assert (o.name, o.binary, o.descriptor_size) == ("orb", True, 32)
    assert o.descriptor_dtype == np.uint8
    assert s.get_params()["n_features"] == 0 and o.get_params()["n_features"] == 500


def test_make_extractor_unknown_name_lists_choices():
    with pytest.raises(ValueError, match=r"orb.*sift"):
        make_extractor("surf")
    assert isinstance(make_extractor("SIFT"), SiftExtractor)
    with pytest.raises(ValueError, match="unknown parameter"):
        make_extractor("orb", n_octave_layers=3)


def test_invalid_params_raise_on_extract():
    img = _texture()
    with pytest.raises(ValueError, match="n_features"):
        SiftExtractor(n_features=-1).extract(img)
    with pytest.raises(ValueError, match="scale_factor"):
        OrbExtractor(scale_factor=1.0).extract(img)
    with pytest.raises(TypeError, match="n_levels"):
        OrbExtractor(n_levels=2.5).extract(img)


def test_missing_sift_is_clear_error(monkeypatch):
    import threading

    from fabplace import features

    monkeypatch.setattr(features, "_DETECTORS", threading.local())  # no detector built yet
    monkeypatch.delattr(cv2, "SIFT_create")
    with pytest.raises(FabplaceError, match="SIFT_create"):
        SiftExtractor().extract(_texture())


@pytest.mark.parametrize("cls", [SiftExtractor, OrbExtractor])
def test_small_images_are_upsampled_and_keypoints_stay_in_original_pixels(cls):
    rng = np.random.default_rng(0)
    small = cv2.GaussianBlur(rng.integers(0, 255, (60, 80), dtype=np.uint8), (3, 3), 0)
    ext = cls()
    assert ext.upsample_factor(small.shape) == 3  # ceil(160 / 60)
    assert ext.upsample_factor((192, 240)) == 1
    up = ext.extract(small)
    off = cls(min_side=0).extract(small)
    assert up.n > off.n
    assert up.keypoints[:, 0].max() < 80 and up.keypoints[:, 1].max() < 60
    assert up.keypoints[:, :2].min() >= 0
    # the same image already large enough is not resized: identical to min_side=0
    big = cv2.resize(small, (240, 180), interpolation=cv2.INTER_CUBIC)
    assert cls().extract(big) == cls(min_side=0).extract(big)


def _keypoint_rows_reference(keypoints):
    """One (x, y, size, angle) tuple per keypoint, read attribute by attribute."""
    return np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in keypoints], dtype=np.float32).reshape(-1, 4)


def test_keypoint_conversion_equals_reading_each_keypoint():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from fabplace.features import _keypoints_to_array

    coord = st.floats(-1e4, 1e4, allow_nan=False, width=32)

    @settings(max_examples=60, deadline=None)
    @given(st.lists(st.tuples(coord, coord, st.floats(0.5, 500, width=32), st.floats(-1, 360, width=32)),
                    max_size=50))
    def check(rows):
        kps = [cv2.KeyPoint(x, y, s, a) for x, y, s, a in rows]
        got = _keypoints_to_array(kps)
        assert got.dtype == np.float32 and got.shape == (len(rows), 4)
        np.testing.assert_array_equal(got, _keypoint_rows_reference(kps))

    check()
    # and on what OpenCV's detector really returns
    img = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 256, (192, 240), dtype=np.uint8), (0, 0), 1.0)
    kps = cv2.ORB_create(500).detect(img, None)
    assert len(kps) > 50
    np.testing.assert_array_equal(_keypoints_to_array(kps), _keypoint_rows_reference(kps))


@pytest.mark.parametrize("cls", [SiftExtractor, OrbExtractor], ids=IDS)
def test_reused_detector_gives_a_fresh_detectors_answers_and_follows_set_params(cls):
    """The per-thread detector cache: the same features as a detector built for the image,
    new parameters take effect at once (and are validated), and threads get the same answers."""
    from concurrent.futures import ThreadPoolExecutor

    images = [_texture(seed=s) for s in range(4)]
    ex = cls(n_features=40)
    first = [ex.extract(im) for im in images]
    again = [ex.extract(im) for im in images]  # from the cached detector
    for a, b, im in zip(first, again, images):
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
        fresh = ex._create()  # a detector of its own, as before the cache
        kps, desc = fresh.detectAndCompute(to_grey(im), None)
        np.testing.assert_array_equal(b.descriptors, np.asarray(desc, b.descriptors.dtype))
    ex.set_params(n_features=10)
    assert all(ex.extract(im).n <= 12 for im in images)  # SIFT keeps ties at the cut
    bad = "n_features" if cls is SiftExtractor else "n_levels"
    ex.set_params(**{bad: -1})
    with pytest.raises(ValueError, match=bad):
        ex.extract(images[0])
    ex.set_params(**{bad: cls().get_params()[bad]})
    ex.set_params(n_features=40)
    with ThreadPoolExecutor(2) as pool:
        threaded = list(pool.map(ex.extract, images * 3))
    for a, b in zip(first * 3, threaded):
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
