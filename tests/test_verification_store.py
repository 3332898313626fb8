"""VerificationStore: lossless compact features, in RAM or in an append-only file."""
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.exceptions import FormatError
from fabplace.features import Features, OrbExtractor, SiftExtractor
from fabplace.geometry import verify_pair
from fabplace.images import read_image
from fabplace.verification_store import VerificationStore

DEMO = Path(str(resources.files("fabplace") / "data" / "demo" / "images"))


def _sift_like(rng, n, integer=True):
    kp = np.column_stack([rng.uniform(0, 240, n), rng.uniform(0, 192, n),
                          rng.uniform(1, 30, n), rng.uniform(0, 360, n)]).astype(np.float32)
    desc = rng.integers(0, 256, (n, 128)).astype(np.float32)
    if not integer:
        desc += 0.25
    return Features(kp, desc)


def _orb_like(rng, n):
    kp = rng.uniform(0, 200, (n, 4)).astype(np.float32)
    return Features(kp, rng.integers(0, 256, (n, 32), dtype=np.uint8), binary=True)


@pytest.fixture(params=["ram", "file"])
def make_store(request, tmp_path):
    def make():
        return VerificationStore(None if request.param == "ram" else tmp_path / "v.store")
    return make


def test_round_trip_is_exact_and_sift_takes_one_byte_per_component(make_store):
    rng = np.random.default_rng(0)
    feats = [_sift_like(rng, n) for n in (500, 0, 37, 1)]
    store = make_store()
    for f in feats:
        store.add(f)
    assert store.n_places == len(store) == 4
    for i, f in enumerate(feats):
        got = store.get(i)
        assert got == f and got.descriptors.dtype == np.float32 and not got.binary
    # 16 bytes of keypoint + 128 bytes of descriptor per keypoint (float32 would be 528)
    assert store.nbytes == sum(f.n for f in feats) * (16 + 128)


def test_non_integer_descriptors_are_kept_as_float32(make_store):
    rng = np.random.default_rng(1)
    exact, frac = _sift_like(rng, 20), _sift_like(rng, 20, integer=False)
    nan = Features(exact.keypoints, np.where(np.eye(20, 128) > 0, np.nan, exact.descriptors))
    store = make_store()
    for f in (exact, frac, nan):
        store.add(f)
    assert store.get(0) == exact
    assert store.get(1) == frac  # 0.25 steps survive: stored as float32, not rounded
    got = store.get(2)
    np.testing.assert_array_equal(got.descriptors, nan.descriptors)  # NaN positions kept
    assert store.nbytes == 20 * (16 + 128) + 2 * 20 * (16 + 4 * 128)


def test_binary_descriptors_round_trip(make_store):
    rng = np.random.default_rng(2)
    feats = [_orb_like(rng, n) for n in (300, 0, 5)]
    store = make_store()
    for f in feats:
        store.add(f)
    assert all(store.get(i) == f and store.get(i).binary for i, f in enumerate(feats))
    assert store.nbytes == 305 * (16 + 32)


def test_real_sift_and_orb_verify_exactly_as_the_original_features(make_store):
    paths = sorted(DEMO.glob("*.png"))[:4]
    for ext in (SiftExtractor(), OrbExtractor()):
        feats = [ext.extract(read_image(p)) for p in paths]
        store = make_store()
        for f in feats:
            store.add(f)
        # OpenCV's SIFT writes integer values into its float descriptors: one byte is exact
        per_kp = 16 + ext.descriptor_size
        assert store.nbytes == sum(f.n for f in feats) * per_kp
        for i in range(1, len(feats)):
            assert store.get(i) == feats[i]
            assert verify_pair(feats[0], store.get(i)) == verify_pair(feats[0], feats[i])


def test_file_store_keeps_records_out_of_ram(tmp_path):
    rng = np.random.default_rng(3)
    ram, disk = VerificationStore(), VerificationStore(tmp_path / "v.store")
    for _ in range(20):
        f = _sift_like(rng, 200)
        ram.add(f)
        disk.add(f)
    assert ram.nbytes == disk.nbytes == 20 * 200 * 144
    assert ram.ram_nbytes > ram.nbytes
    assert disk.ram_nbytes == 13 * 20  # offset, count and encoding per place
    assert (tmp_path / "v.store").stat().st_size == disk.nbytes + 40


def test_bad_input_is_refused(make_store):
    rng = np.random.default_rng(4)
    store = make_store()
    with pytest.raises(TypeError, match="needs Features"):
        store.add(np.zeros((3, 128)))
    store.add(_sift_like(rng, 3))
    with pytest.raises(ValueError, match="binary"):
        store.add(_orb_like(rng, 3))
    with pytest.raises(ValueError, match="size 64"):
        store.add(Features(np.zeros((2, 4)), np.zeros((2, 64), np.float32)))
    with pytest.raises(IndexError):
        store.get(1)
    with pytest.raises(IndexError):
        store.get(-1)


def test_refuses_to_overwrite_a_file_that_is_not_a_store(tmp_path):
    precious = tmp_path / "notes.txt"
    precious.write_text("keep me")
    with pytest.raises(ValueError, match="not a verification store"):
        VerificationStore(precious)
    assert precious.read_text() == "keep me"
    old = VerificationStore(tmp_path / "v.store")
    old.add(_sift_like(np.random.default_rng(5), 4))
    old.close()
    assert VerificationStore(tmp_path / "v.store").n_places == 0  # a store is replaced


def test_state_round_trip_ram():
    rng = np.random.default_rng(6)
    store = VerificationStore()
    feats = [_sift_like(rng, n, integer=bool(n % 2)) for n in (10, 11, 0, 7)]
    for f in feats:
        store.add(f)
    arrays, params = store.get_state()
    again = VerificationStore.from_state(arrays, params)
    assert again.n_places == 4 and all(again.get(i) == f for i, f in enumerate(feats))
    extra = _sift_like(rng, 3)
    again.add(extra)
    assert again.get(4) == extra


def test_file_state_truncates_what_was_written_after_it(tmp_path):
    rng = np.random.default_rng(7)
    path = tmp_path / "v.store"
    store = VerificationStore(path)
    feats = [_sift_like(rng, 9) for _ in range(5)]
    for f in feats[:3]:
        store.add(f)
    arrays, params = store.get_state()  # the checkpoint
    size_at_checkpoint = path.stat().st_size
    for f in feats[3:]:
        store.add(f)  # written after the checkpoint, then the process "dies"
    store.close()
    assert path.stat().st_size > size_at_checkpoint
    resumed = VerificationStore.from_state(arrays, params)
    assert resumed.n_places == 3 and path.stat().st_size == size_at_checkpoint
    resumed.add(feats[3])
    assert [resumed.get(i) == f for i, f in enumerate(feats[:4])] == [True] * 4


def test_file_state_refuses_foreign_or_truncated_files(tmp_path):
    rng = np.random.default_rng(8)
    a = VerificationStore(tmp_path / "a.store")
    a.add(_sift_like(rng, 9))
    arrays, params = a.get_state()
    a.close()
    b = VerificationStore(tmp_path / "b.store")
    b.add(_sift_like(rng, 9))
    b.close()
    with pytest.raises(FormatError, match="another run"):
        VerificationStore.from_state(arrays, params, path=tmp_path / "b.store")
    with open(tmp_path / "a.store", "r+b") as fh:
        fh.truncate(100)
    with pytest.raises(FormatError, match="truncated"):
        VerificationStore.from_state(arrays, params)
    with pytest.raises(FormatError, match="missing"):
        VerificationStore.from_state(arrays, params, path=tmp_path / "none.store")
    bad = dict(arrays, counts=arrays["counts"] + 1)
    with pytest.raises(FormatError, match="offsets"):
        VerificationStore.from_state(bad, params, path=tmp_path / "b.store")


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 40), st.booleans()), min_size=1, max_size=8),
       st.integers(0, 2**31 - 1))
def test_any_sequence_of_places_round_trips_through_the_state(spec, seed):
    rng = np.random.default_rng(seed)
    store = VerificationStore()
    feats = [_sift_like(rng, n, integer=i) for n, i in spec]
    for f in feats:
        store.add(f)
    again = VerificationStore.from_state(*store.get_state())
    assert [again.get(i) == f for i, f in enumerate(feats)] == [True] * len(feats)
