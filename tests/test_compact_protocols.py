"""Localisation splits with protocol options, the compact-map metrics and the cached stages.

The shared-data tests pin the splits of the compact-map experiments (``SPLIT_PRESETS``) to
digests of the arrays the experiments used before their protocols moved into the package
(``scripts/compact_common.load_protocol``, checked equal array by array at the move), so a
change of map, queries or ground truth fails here.
"""
from __future__ import annotations

import hashlib
import logging
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from helpers import SHARED_DATA

from fabplace.datasets import Dataset, load_dataset
from fabplace.evaluation import cached_stages
from fabplace.evaluation.compact_eval import (
    SPLIT_PRESETS,
    compute_descriptors,
    load_split,
    localization_split,
    prepare_image,
)
from fabplace.evaluation.metrics import (
    cluster_hit_rate,
    dilate_by_frames,
    dilate_ground_truth,
    frame_error,
)

DEMO = Path(str(resources.files("fabplace") / "data" / "demo"))


def _dataset(kind, gt, *, names=None, tol=0, root=Path("/nowhere")):
    """A Dataset with fake image paths (a split never reads the images)."""
    n_q, n_m = gt.shape
    if kind == "sequence":
        maps = [root / "images" / (names[i] if names else f"{i:04d}.png") for i in range(n_m)]
        queries = maps
    else:
        maps = [root / "reference" / (names[i] if names else f"{i:04d}.png") for i in range(n_m)]
        queries = [root / "query" / (names[i] if names else f"{i:04d}.png") for i in range(n_q)]
    return Dataset("toy", kind, root, {}, maps, queries, np.asarray(gt, dtype=bool), tol)


def _diagonal_band(n, half_width):
    k = np.arange(n)
    return np.abs(k[:, None] - k[None, :]) <= half_width


# ----------------------------------------------------------------------------- splits
def test_default_split_is_unchanged_and_has_frame_indices():
    ds = _dataset("traverses", _diagonal_band(12, 1))
    s = localization_split(ds)
    assert s.n_map == s.n_query == 12
    np.testing.assert_array_equal(s.map_frames, np.arange(12))
    np.testing.assert_array_equal(s.query_frames, np.arange(12))
    np.testing.assert_array_equal(s.ground_truth, ds.ground_truth)
    # the alternative ground truth defaults to the strict one
    assert s.alt_ground_truth is s.strict_ground_truth
    assert s.protocol == "toy: map = reference traverse (12 frames), queries = query traverse (12 frames)"


def test_step_and_exclude_keep_frames_and_their_pairs():
    gt = _diagonal_band(20, 0)
    ds = _dataset("traverses", gt)
    s = localization_split(ds, step=3, exclude=["0006.png"])
    expected = np.array([0, 3, 9, 12, 15, 18])
    np.testing.assert_array_equal(s.map_frames, expected)
    np.testing.assert_array_equal(s.query_frames, expected)
    assert [p.name for p in s.map_images] == [f"{i:04d}.png" for i in expected]
    np.testing.assert_array_equal(s.ground_truth, gt[np.ix_(expected, expected)])
    assert "one frame in 3" in s.protocol and "1 excluded frames left out" in s.protocol


def test_tolerance_counts_frames_not_columns():
    # map frames 0, 2, 4, ...; query 4 lists map frame 4 only
    gt = np.zeros((10, 10), dtype=bool)
    gt[4, 4] = True
    s = localization_split(_dataset("traverses", gt), step=2, tolerance=2)
    # +-2 frames around frame 4 = frames 2, 4, 6 (columns 1..3), not columns 0..4
    row = s.ground_truth[list(s.query_frames).index(4)]
    np.testing.assert_array_equal(s.map_frames[row], [2, 4, 6])
    # the strict ground truth keeps the listed pair only
    np.testing.assert_array_equal(s.map_frames[s.strict_ground_truth[list(s.query_frames).index(4)]], [4])


def test_drop_unmatched_and_same_frame_and_alt_tolerance():
    gt = _diagonal_band(8, 2)
    gt[5] = False  # query 5 has no listed match
    ds = _dataset("traverses", gt)
    s = localization_split(ds, drop_unmatched=True, strict="same_frame", alt_tolerance=1)
    assert 5 not in s.query_frames and s.n_query == 7
    # main = listed pairs (band of half-width 2), strict = only the same frame index
    np.testing.assert_array_equal(s.ground_truth, gt[s.query_frames])
    np.testing.assert_array_equal(s.strict_ground_truth, s.query_frames[:, None] == s.map_frames[None, :])
    # alt = listed pairs widened by 1 frame: a band of half-width 3, cut at the ends
    np.testing.assert_array_equal(s.alt_ground_truth, _diagonal_band(8, 3)[s.query_frames] & (gt.any(1)[s.query_frames, None]))
    assert (s.ground_truth <= s.alt_ground_truth).all()
    # without drop_unmatched a traverses split keeps every query
    assert localization_split(ds).n_query == 8


def test_sequence_map_end():
    n = 30
    gt = np.zeros((n, n), dtype=bool)
    gt[12, 2] = gt[20, 15] = gt[25, 5] = True  # first revisit: frame 12
    ds = _dataset("sequence", gt)
    default = localization_split(ds)
    assert default.n_map == 12 and list(default.query_frames) == [12, 25]  # 20 matches frame 15 >= 12
    s = localization_split(ds, map_end=18)
    assert s.n_map == 18 and list(s.query_frames) == [20, 25]
    assert "map = frames 0-17 (the first traverse)" in s.protocol
    assert s.strict_ground_truth[0, 15] and s.strict_ground_truth[1, 5]


@pytest.mark.parametrize("kwargs, match", [
    ({"step": 0}, "step"),
    ({"strict": "nearest"}, "strict"),
    ({"alt_tolerance": -1}, "alt_tolerance"),
    ({"tolerance": -2}, "tolerance"),
    ({"map_end": 3}, "map_end applies"),
])
def test_bad_split_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        localization_split(_dataset("traverses", _diagonal_band(6, 0)), **kwargs)


def test_sequence_map_end_out_of_range():
    gt = np.zeros((6, 6), dtype=bool)
    gt[4, 1] = True
    with pytest.raises(ValueError, match="map_end must be < 6"):
        localization_split(_dataset("sequence", gt), map_end=6)


def test_load_split_reads_the_exclude_list(tmp_path, caplog):
    ds = _dataset("traverses", _diagonal_band(6, 0), root=tmp_path)
    (tmp_path / "skip.txt").write_text("0001.png\n0004.png\n")
    s = load_split(ds, exclude_list="skip.txt")
    np.testing.assert_array_equal(s.map_frames, [0, 2, 3, 5])
    with caplog.at_level(logging.WARNING):
        s = load_split(ds, exclude_list="missing.txt")
    assert s.n_map == 6 and "missing.txt" in caplog.text
    with pytest.raises(ValueError, match="unknown split preset"):
        load_split(ds, "no-such-dataset")


def test_load_split_on_a_folder_equals_localization_split():
    a, b = load_split(DEMO), localization_split(load_dataset(DEMO))
    assert a.map_images == b.map_images and a.query_images == b.query_images
    np.testing.assert_array_equal(a.ground_truth, b.ground_truth)


# ----------------------------------------------------------------------------- metrics
def test_dilate_by_frames_equals_column_dilation_on_contiguous_frames():
    gt = np.random.default_rng(0).random((9, 40)) < 0.05
    for tol in (0, 1, 4):
        np.testing.assert_array_equal(dilate_by_frames(gt, np.arange(40), tol), dilate_ground_truth(gt, tol))


def test_dilate_by_frames_matches_brute_force_with_gaps():
    rng = np.random.default_rng(1)
    frames = np.sort(rng.choice(200, size=50, replace=False))
    gt = rng.random((7, 50)) < 0.06
    out = dilate_by_frames(gt, frames, 5)
    ref = np.array([[any(gt[i, m] and abs(frames[m] - frames[j]) <= 5 for m in range(50)) for j in range(50)]
                    for i in range(7)])
    np.testing.assert_array_equal(out, ref)
    with pytest.raises(ValueError, match="map_frames"):
        dilate_by_frames(gt, frames[:-1], 5)


def test_cluster_hit_rate_matches_a_loop():
    rng = np.random.default_rng(2)
    gt = rng.random((30, 25)) < 0.08
    labels = rng.integers(-1, 6, 25)
    searched = rng.integers(-1, 6, (30, 2))
    has = gt.any(axis=1)
    hit = [np.isin(searched[i][searched[i] >= 0], labels[gt[i]][labels[gt[i]] >= 0]).any() for i in range(30)]
    assert cluster_hit_rate(searched, labels, gt) == pytest.approx(np.mean(np.asarray(hit)[has]))
    assert np.isnan(cluster_hit_rate(np.zeros((30, 0), int), labels, gt))
    assert np.isnan(cluster_hit_rate(searched, labels, np.zeros_like(gt)))


def test_frame_error_is_distance_to_the_nearest_true_frame():
    gt = np.array([[0, 1, 0, 1], [0, 0, 0, 0], [1, 0, 0, 0]], dtype=bool)
    frames = np.array([0, 10, 20, 30])
    err = frame_error([24.0, 3.0, 7.0], gt, frames)
    np.testing.assert_array_equal(err[[0, 2]], [6.0, 7.0])
    assert np.isnan(err[1])


# ----------------------------------------------------------------------------- descriptors
def test_compute_descriptors_takes_objects_and_skips_rows():
    from fabplace.descriptors import make_descriptor

    imgs = load_dataset(DEMO).map_images[:3]
    by_name = compute_descriptors(imgs, "hog")
    d = make_descriptor("hog")
    by_object = compute_descriptors(imgs, d, skipped=[1])
    np.testing.assert_array_equal(by_object[[0, 2]], by_name[[0, 2]])
    np.testing.assert_array_equal(by_object[1], 0)
    with pytest.raises(TypeError, match="descriptor object"):
        compute_descriptors(imgs, d, n_bins=4)


def test_prepare_image_grey_then_resize():
    rgb = (np.random.default_rng(3).random((40, 60, 3)) * 255).astype(np.uint8)
    out = prepare_image(rgb, size=(30, 20), grey=True)
    assert out.shape == (20, 30) and out.dtype == np.uint8
    assert prepare_image(rgb, size=(60, 40)) is rgb  # already that size: untouched


def test_image_descriptors_cache(tmp_path, monkeypatch, caplog):
    imgs = load_dataset(DEMO).map_images[:3]
    params = {"hog": {}, "gist": {"n_blocks": 2}}
    X, ms = cached_stages.image_descriptors(imgs, tmp_path, descriptors=params, tag="demo", jobs=1)
    np.testing.assert_array_equal(X["hog"], compute_descriptors(imgs, "hog"))
    np.testing.assert_array_equal(X["gist"], compute_descriptors(imgs, "gist", n_blocks=2))
    assert ms["hog"].shape == (3,) and (ms["hog"] > 0).all()
    files = list(tmp_path.glob("desc_demo_native_*.npz"))
    assert len(files) == 1 and (tmp_path / ".gitignore").exists()

    # the second call reads the cache: no computation at all
    def boom(*a, **k):
        raise AssertionError("recomputed a cached stage")

    monkeypatch.setattr(cached_stages, "run_parallel", boom)
    X2, ms2 = cached_stages.image_descriptors(imgs, tmp_path, descriptors=params, tag="demo", jobs=1)
    np.testing.assert_array_equal(X2["hog"], X["hog"])
    np.testing.assert_array_equal(ms2["gist"], ms["gist"])
    monkeypatch.undo()

    # a damaged cache file is recomputed, with a warning
    files[0].write_bytes(b"not an npz")
    with caplog.at_level(logging.WARNING):
        X3, _ = cached_stages.image_descriptors(imgs, tmp_path, descriptors=params, tag="demo", jobs=1)
    assert "unreadable" in caplog.text
    np.testing.assert_array_equal(X3["gist"], X["gist"])

    # a common size: grey, resized, a different cache file
    Xs, _ = cached_stages.image_descriptors(imgs, tmp_path, descriptors={"hog": {}}, tag="demo",
                                            size=(64, 32), jobs=1)
    np.testing.assert_array_equal(Xs["hog"], compute_descriptors(imgs, "hog", size=(64, 32), grey=True))
    assert len(list(tmp_path.glob("desc_demo_64x32_*.npz"))) == 1


def test_split_descriptors_and_run_parallel(tmp_path):
    split = localization_split(load_dataset(DEMO))
    D, ms = cached_stages.split_descriptors(split, tmp_path, descriptors={"hog": {}}, tag="demo", jobs=1)
    assert D["hog"][0].shape == (split.n_map, 64) and D["hog"][1].shape == (split.n_query, 64)
    assert ms["hog"] > 0
    assert cached_stages.run_parallel(abs, [-1, -2, 3], 2, "abs") == [1, 2, 3]


def test_cached_compact_map(tmp_path, monkeypatch):
    X = np.random.default_rng(4).random((40, 5))
    cm, sec = cached_stages.cached_compact_map(X, 4, method="spectral", metric="euclidean",
                                               cache_dir=tmp_path, tag="t", random_state=0)
    assert cm.n_clusters == 4 and sec > 0
    import fabplace.compact

    def boom(*a, **k):
        raise AssertionError("clustered again")

    monkeypatch.setattr(fabplace.compact, "build_compact_map", boom)
    cm2, sec2 = cached_stages.cached_compact_map(X, 4, method="spectral", metric="euclidean",
                                                 cache_dir=tmp_path, tag="t", random_state=0)
    np.testing.assert_array_equal(cm2.labels, cm.labels)
    assert sec2 == sec
    # another seed is another clustering
    with pytest.raises(AssertionError, match="clustered again"):
        cached_stages.cached_compact_map(X, 4, method="spectral", metric="euclidean",
                                         cache_dir=tmp_path, tag="t", random_state=1)
    with pytest.raises(TypeError, match="random_state"):
        cached_stages.cached_compact_map(X, 4, method="spectral", metric="euclidean",
                                         cache_dir=tmp_path, tag="t", random_state=None)


# ----------------------------------------------------------------------------- shared data
def _digest(a) -> str:
    return hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def _names(paths) -> str:
    return hashlib.sha1("\n".join(Path(p).name for p in paths).encode()).hexdigest()[:16]


#: Digests of the compact experiments' arrays as computed before the move (see module doc).
PINNED = {
    "lip6-outdoor": dict(map_frames="5458a724d07b82f3", query_frames="634d255af64aba1e",
                         ground_truth="6de1a4dec86f419d", alt_ground_truth="eb2654ec97156bc2",
                         strict_ground_truth="eb2654ec97156bc2", map_names="8d349945d0e787f5",
                         query_names="0db581b111c2886a"),
    "corridor": dict(map_frames="fe33852004a93c4c", query_frames="fe33852004a93c4c",
                     ground_truth="0e8a03cdcffee766", alt_ground_truth="162e969476ae0b04",
                     strict_ground_truth="162e969476ae0b04", map_names="eb3eabc1e36bc083",
                     query_names="eb3eabc1e36bc083"),
    "nordland-64x32": dict(map_frames="3e7e52fa2d9b7b75", query_frames="3e7e52fa2d9b7b75",
                           ground_truth="cf887caf5b31ba59", alt_ground_truth="8754d8d72c14216e",
                           strict_ground_truth="cf887caf5b31ba59", map_names="cffab6e59794813f",
                           query_names="cffab6e59794813f"),
}


@pytest.mark.parametrize("name", sorted(SPLIT_PRESETS))
def test_shared_dataset_presets_are_the_experiments_protocols(name):
    root = SHARED_DATA / name
    if not (root / "dataset.json").exists():
        pytest.skip(f"{name} not found at {root}")
    s = load_split(root, name)
    got = {k: _digest(getattr(s, k)) for k in ("map_frames", "query_frames", "ground_truth",
                                              "alt_ground_truth", "strict_ground_truth")}
    got.update(map_names=_names(s.map_images), query_names=_names(s.query_images))
    assert got == PINNED[name]
    # documented properties of each protocol
    assert s.strict_ground_truth.any(axis=1).all()  # every query has an exact match
    assert (s.strict_ground_truth <= s.ground_truth).all()
    if name == "lip6-outdoor":
        assert s.n_map == 460 and s.query_frames.min() >= 460 and s.tolerance == 10
        assert (s.alt_ground_truth == s.strict_ground_truth).all()
    elif name == "corridor":
        assert (s.strict_ground_truth == np.eye(111, dtype=bool)).all()
    else:
        assert (s.map_frames % 4 == 0).all()
        dark = set((root / "dark_frames.txt").read_text().split())
        assert not dark & {p.name for p in s.map_images + s.query_images}
        assert (s.ground_truth <= s.alt_ground_truth).all() and s.alt_ground_truth.sum() > s.ground_truth.sum()
