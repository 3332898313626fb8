"""Dense grid keypoints (``keypoints="grid"`` / ``"auto"``) of the SIFT and ORB extractors."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.encoder import ENCODER_KIND, ObservationEncoder
from fabplace.evaluation.runners import extraction_report
from fabplace.exceptions import FormatError
from fabplace.features import (
    DEFAULT_MIN_KEYPOINTS,
    Features,
    grid_keypoints,
    grid_step,
    make_extractor,
)
from fabplace.io import load_npz, peek_params, save_npz
from fabplace.vocabulary import Vocabulary


def _brute_grid(h: int, w: int) -> list[tuple[float, float, float]]:
    """The grid written out cell by cell, from the formula in the docstring."""
    step = max(4, min(h, w) // 8)
    cols = [(w - (w // step) * step) / 2 + step / 2 + i * step for i in range(w // step)] or [w / 2]
    rows = [(h - (h // step) * step) / 2 + step / 2 + j * step for j in range(h // step)] or [h / 2]
    return [(x, y, 2.0 * step) for y in rows for x in cols]


def _texture(h=120, w=160, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.resize((rng.random((h // 4, w // 4)) * 255).astype(np.uint8), (w, h),
                     interpolation=cv2.INTER_CUBIC)
    return img


@settings(max_examples=40, deadline=None)
@given(h=st.integers(1, 700), w=st.integers(1, 700))
def test_grid_matches_brute_force_and_stays_inside(h, w):
    grid = grid_keypoints((h, w))
    expected = np.array(_brute_grid(h, w), np.float32)
    assert grid.dtype == np.float32 and grid.shape == (len(expected), 4)
    np.testing.assert_array_equal(grid[:, :3], expected)
    np.testing.assert_array_equal(grid[:, 3], 0.0)
    assert (grid[:, 0] > 0).all() and (grid[:, 0] < w).all()
    assert (grid[:, 1] > 0).all() and (grid[:, 1] < h).all()
    # every pixel lies within one step of a keypoint centre: the grid covers the image
    step = grid_step((h, w))
    if h >= step and w >= step:
        ys, xs = np.mgrid[0:h:max(1, h // 9), 0:w:max(1, w // 9)]
        dx = np.abs(xs.ravel()[:, None] + 0.5 - grid[None, :, 0])
        dy = np.abs(ys.ravel()[:, None] + 0.5 - grid[None, :, 1])
        assert (np.maximum(dx, dy).min(axis=1) <= step).all()


def test_grid_step_rule_and_bad_shape():
    assert grid_step((32, 64)) == 4
    assert grid_step((120, 160)) == 15
    assert grid_step((192, 240, 3)) == 24
    with pytest.raises(ValueError, match="at least one pixel"):
        grid_step((0, 5))


@pytest.mark.parametrize("min_side", [0, 160])
def test_sift_grid_keypoints_are_the_grid_and_deterministic(min_side):
    img = _texture(32, 64)
    ext = make_extractor("sift", keypoints="grid", min_side=min_side)
    a, b = ext.extract(img), ext.extract(img)
    assert a.grid and a == b
    np.testing.assert_allclose(a.keypoints, grid_keypoints(img.shape), atol=1e-4)
    assert a.descriptors.shape == (a.n, 128) and np.isfinite(a.descriptors).all()
    # the descriptor is computed, not blank: textured patches differ from one another
    assert np.unique(a.descriptors, axis=0).shape[0] > a.n // 2


def test_sift_grid_is_described_at_the_original_resolution():
    # the upsample is for the detector; the SIFT grid ignores it (same features either way)
    img = _texture(32, 64, seed=2)
    a = make_extractor("sift", keypoints="grid", min_side=0).extract(img)
    b = make_extractor("sift", keypoints="grid", min_side=160).extract(img)
    assert a == b


def test_orb_grid_keeps_grid_points_inside_the_border():
    img = _texture(120, 160)
    f = make_extractor("orb", keypoints="grid").extract(img)
    grid = grid_keypoints(img.shape)
    assert f.grid and f.binary and 0 < f.n <= len(grid)
    # ORB drops grid points whose patch crosses the border; the rest are grid points
    d = np.abs(f.keypoints[:, None, :3] - grid[None, :, :3]).max(axis=2)
    assert (d.min(axis=1) < 1e-3).all()
    np.testing.assert_array_equal(f.keypoints[:, 3], 0.0)


@pytest.mark.parametrize("name", ["sift", "orb"])
def test_auto_falls_back_exactly_below_the_threshold(name):
    flat = np.full((120, 160), 128, np.uint8)
    textured = _texture()
    detect = make_extractor(name, keypoints="detect")
    n = detect.extract(textured).n
    assert n > 0 and detect.extract(flat).n == 0
    # flat: nothing detected -> grid
    f = make_extractor(name, keypoints="auto").extract(flat)
    assert f.grid and f.n > 0
    # textured: exactly n detected; threshold n keeps them, n + 1 falls back
    kept = make_extractor(name, keypoints="auto", min_keypoints=n).extract(textured)
    assert not kept.grid and kept == detect.extract(textured)
    fell = make_extractor(name, keypoints="auto", min_keypoints=n + 1).extract(textured)
    assert fell.grid and fell == make_extractor(name, keypoints="grid").extract(textured)


def test_detect_is_the_default_and_unchanged():
    ext = make_extractor("sift")
    assert ext.keypoints == "detect" and ext.min_keypoints == DEFAULT_MIN_KEYPOINTS
    f = ext.extract(np.full((64, 64), 50, np.uint8))
    assert f.n == 0 and not f.grid


def _small_vocab(seed=0):
    descs = make_extractor("sift", keypoints="grid").extract(_texture(120, 160, seed)).descriptors
    return Vocabulary(8, random_state=0).fit([descs])


def test_small_image_yields_words_on_the_grid():
    # a smooth 64 x 32 frame (nordland's size): the detector finds (almost) nothing there
    img = cv2.GaussianBlur(_texture(32, 64, seed=3), (0, 0), 3)
    vocab = _small_vocab()
    detect = ObservationEncoder(make_extractor("sift"), vocab).encode(img)
    grid = ObservationEncoder(make_extractor("sift", keypoints="grid"), vocab).encode(img)
    assert grid.features.n == len(grid_keypoints(img.shape))
    assert grid.words.size > 0 and grid.words.size >= detect.words.size
    assert grid.bits.sum() == grid.words.size


@pytest.mark.parametrize("mode,threshold", [("grid", 50), ("auto", 7), ("detect", 50)])
def test_encoder_save_load_keeps_the_mode(tmp_path, mode, threshold):
    enc = ObservationEncoder(make_extractor("sift", keypoints=mode, min_keypoints=threshold),
                             _small_vocab())
    path = enc.save(tmp_path / "e.encoder.npz")
    back = ObservationEncoder.load(path)
    assert back.extractor.keypoints == mode and back.extractor.min_keypoints == threshold
    img = _texture(32, 64, seed=1)
    assert back.extractor.extract(img) == enc.extractor.extract(img)


def _rewrite_params(src, dst, edit):
    arrays, header = load_npz(src, ENCODER_KIND, max_version=99)
    params = header["params"]
    edit(params["extractor"]["params"])
    save_npz(dst, ENCODER_KIND, arrays, format_version=header["format_version"], params=params)
    return dst


def test_old_encoder_file_loads_as_detect(tmp_path):
    enc = ObservationEncoder(make_extractor("sift", keypoints="grid"), _small_vocab())
    path = enc.save(tmp_path / "new.encoder.npz")

    def drop(p):
        p.pop("keypoints")
        p.pop("min_keypoints")

    old = _rewrite_params(path, tmp_path / "old.encoder.npz", drop)
    assert "keypoints" not in peek_params(old)["extractor"]["params"]
    assert ObservationEncoder.load(old).extractor.keypoints == "detect"


@pytest.mark.parametrize("params,match", [
    ({"keypoints": "dense"}, "keypoints must be one of"),
    ({"keypoints": 3}, "keypoints must be one of"),
    ({"keypoints": "auto", "min_keypoints": -1}, "min_keypoints"),
    ({"keypoints": "auto", "min_keypoints": 2.5}, "min_keypoints"),
])
def test_bad_values_refused_with_one_line(params, match):
    with pytest.raises((ValueError, TypeError), match=match) as info:
        make_extractor("sift", **params).extract(_texture(32, 64))
    assert "\n" not in str(info.value)


def test_bad_mode_in_a_file_names_the_file(tmp_path):
    enc = ObservationEncoder(make_extractor("sift"), _small_vocab())
    path = enc.save(tmp_path / "e.encoder.npz")
    bad = _rewrite_params(path, tmp_path / "bad.encoder.npz",
                          lambda p: p.__setitem__("keypoints", "dense"))
    with pytest.raises(FormatError, match="bad.encoder.npz.*keypoints"):
        ObservationEncoder.load(bad)


def test_cli_refuses_an_unknown_mode(capsys):
    from fabplace.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "x", "--out", "y", "--keypoints", "dense"])
    assert "--keypoints" in capsys.readouterr().err


def test_features_grid_flag_is_provenance_not_content():
    kp = np.zeros((1, 4), np.float32)
    d = np.zeros((1, 128), np.float32)
    # stores that keep only keypoints and descriptors must still compare equal
    assert Features(kp, d) == Features(kp, d, grid=True)
    assert Features(kp, d, grid=1).grid is True
    assert "grid" in repr(Features(kp, d, grid=True)) and "grid" not in repr(Features(kp, d))


def test_extraction_report_counts_images_on_the_grid(tmp_path):
    paths = []
    imgs = [np.full((32, 64), 90, np.uint8), _texture(32, 64, seed=5)]
    for k, img in enumerate(imgs):
        p = tmp_path / f"{k}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    ext = make_extractor("sift", keypoints="auto", min_keypoints=10)
    enc = ObservationEncoder(ext, _small_vocab())
    feats = [ext.extract(img) for img in imgs]
    report = extraction_report(enc, paths, feats)
    assert report["keypoints"] == "auto" and report["min_keypoints"] == 10
    assert report["images_on_grid"] == sum(f.grid for f in feats) >= 1
    detect = ObservationEncoder(make_extractor("sift"), _small_vocab())
    plain = extraction_report(detect, paths, [detect.extractor.extract(i) for i in imgs])
    assert plain["keypoints"] == "detect" and plain["images_on_grid"] == 0
    assert plain["min_keypoints"] is None


def test_features_command_takes_keypoints(tmp_path, capsys):
    from fabplace.cli import main

    img = np.full((32, 64), 90, np.uint8)  # flat: the detector finds nothing, the grid does
    p = tmp_path / "flat.png"
    cv2.imwrite(str(p), img)
    out = {}
    for mode in ("detect", "grid"):
        out[mode] = tmp_path / f"{mode}.npz"
        assert main(["features", str(p), "--keypoints", mode, "--out", str(out[mode]), "-q"]) == 0
        assert f"keypoints {mode}" in capsys.readouterr().out
    detected, _ = load_npz(out["detect"], "features", max_version=1)
    grid, _ = load_npz(out["grid"], "features", max_version=1)
    assert int(detected["offsets"][-1]) == 0
    assert int(grid["offsets"][-1]) == len(grid_keypoints(img.shape))
    assert peek_params(out["grid"])["extractor_params"]["keypoints"] == "grid"
