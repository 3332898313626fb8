"""FabMap2.save / FabMap2.load: bit-exact round trips and FormatError on bad files."""
import json
import zipfile

import numpy as np
import pytest

from fabplace.exceptions import FormatError
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.io import load_npz, save_npz
from helpers import random_obs, random_tree

V = 40


def obs(rng, n, density=0.2):
    """``n`` random observations over this file's ``V`` words (:func:`helpers.random_obs`)."""
    return random_obs(n, V, rng, density)


def build(model="chow_liu", new_place="mean_field", seed=0, n_places=60):
    """A map grown the awkward way: several add batches, updates, custom frame ids."""
    rng = np.random.default_rng(seed)
    fm = FabMap2(random_tree(V, seed), model=model, new_place=new_place, n_samples=25,
                 p_obs_given_exists=rng.uniform(0.3, 0.6, V), p_obs_given_absent=0.01,
                 smoothing=0.95, random_state=7)
    fm.add(obs(rng, n_places // 2))
    fm.add(obs(rng, n_places - n_places // 2), frame_ids=np.arange(n_places - n_places // 2) + 1000)
    for i in rng.choice(n_places, size=10, replace=False):
        fm.update_place(int(i), obs(rng, 1, 0.3)[0])
    fm.add_training(obs(rng, 80))
    return fm, rng


def assert_same_answers(a, b, Q):
    np.testing.assert_array_equal(a.compare(Q), b.compare(Q))
    np.testing.assert_array_equal(a.new_place_score(Q), b.new_place_score(Q))
    np.testing.assert_array_equal(a.log_normaliser(Q), b.log_normaliser(Q))
    for z in Q:
        for k in (0, 1, 5, a.n_places + 3):
            pa, sa = a.top_k(z, k)
            pb, sb = b.top_k(z, k)
            np.testing.assert_array_equal(pa, pb)
            np.testing.assert_array_equal(sa, sb)
            ra, rb = a.search(z, k), b.search(z, k)
            np.testing.assert_array_equal(ra[0], rb[0])
            np.testing.assert_array_equal(ra[1], rb[1])
            assert ra[2] == rb[2]


@pytest.mark.parametrize("model", ["chow_liu", "naive_bayes"])
@pytest.mark.parametrize("new_place", ["mean_field", "sampled", None])
def test_round_trip_is_bit_exact(tmp_path, model, new_place):
    fm, rng = build(model, new_place, seed=3)
    path = fm.save(tmp_path / "map")
    assert path.suffix == ".npz" and path.exists()
    back = FabMap2.load(path)
    Q = obs(rng, 8)
    assert back.n_places == fm.n_places and back.n_words == fm.n_words
    assert back.place_frames_ == fm.place_frames_
    np.testing.assert_array_equal(back.location_models_binary(), fm.location_models_binary())
    np.testing.assert_array_equal(back.defaults_, fm.defaults_)
    np.testing.assert_array_equal(back.training_indices_, fm.training_indices_)
    assert (back.model, back.new_place, back.n_samples, back.smoothing, back.random_state) == \
        (fm.model, fm.new_place, fm.n_samples, fm.smoothing, fm.random_state)
    np.testing.assert_array_equal(back.deltas_, fm.deltas_)
    assert_same_answers(fm, back, Q)
    # the loaded map keeps evolving the same way
    more = obs(rng, 3)
    fm.add(more)
    back.add(more)
    fm.update_place(0, Q[0])
    back.update_place(0, Q[0])
    assert back.place_frames_ == fm.place_frames_
    assert_same_answers(fm, back, Q)


def test_loaded_index_is_compact(tmp_path):
    fm, _ = build(seed=1)
    back = FabMap2.load(fm.save(tmp_path / "m.npz"))
    assert back.postings_nnz == fm.postings_nnz
    ix = back._index
    assert not ix.extra and ix.waste == 0 and not ix.recent
    # CSR in the file, no postings slack
    arrays, _ = load_npz(tmp_path / "m.npz", "fabmap2_map", max_version=1)
    assert arrays["places_indices"].size == fm.postings_nnz
    assert "pool" not in arrays


def test_sampled_new_place_matches_brute_force_after_load(tmp_path):
    """The loaded sampled term still equals the mean over the stored training rows."""
    fm, rng = build(new_place="sampled", seed=5)
    back = FabMap2.load(fm.save(tmp_path / "m.npz"))
    arrays, _ = load_npz(tmp_path / "m.npz", "fabmap2_map", max_version=1)
    ip, ind = arrays["training_rows_indptr"], arrays["training_rows_indices"]
    assert ip.size - 1 == min(fm.n_samples, 80) == fm.training_indices_.size
    Xs = np.zeros((ip.size - 1, V), dtype=np.uint8)
    Xs[np.repeat(np.arange(ip.size - 1), np.diff(ip)), ind] = 1
    ref = FabMap2(back.tree, model=back.model, new_place=None,
                  p_obs_given_exists=back.p_obs_given_exists, p_obs_given_absent=0.01)
    ref.add(Xs)
    Q = obs(rng, 4)
    from scipy.special import logsumexp
    expected = logsumexp(ref.scores(Q), axis=1) - np.log(Xs.shape[0])
    np.testing.assert_allclose(back.new_place_score(Q), expected, rtol=1e-10, atol=1e-10)


def test_empty_map_round_trip(tmp_path):
    fm = FabMap2(random_tree(V, 2))
    back = FabMap2.load(fm.save(tmp_path / "e.npz"))
    assert back.n_places == 0 and back.place_frames_ == []
    z = np.zeros(V, dtype=np.uint8)
    z[:5] = 1
    np.testing.assert_array_equal(back.compare(z), fm.compare(z))
    assert back.top_k(z, 3)[0].size == 0


def test_save_leaves_no_temp_file(tmp_path):
    fm, _ = build(seed=4, n_places=10)
    fm.save(tmp_path / "a.npz")
    fm.save(tmp_path / "a.npz")  # overwrite
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_save_failure_leaves_no_temp_file(tmp_path, monkeypatch):
    fm, _ = build(seed=4, n_places=10)

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError):
        fm.save(tmp_path / "a.npz")
    assert list(tmp_path.iterdir()) == []


def test_truncated_file_raises(tmp_path):
    fm, _ = build(seed=6, n_places=20)
    path = fm.save(tmp_path / "m.npz")
    raw = path.read_bytes()
    for cut in (len(raw) // 2, len(raw) - 10, 30):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(raw[:cut])
        with pytest.raises(FormatError, match=bad.name):
            FabMap2.load(bad)


def test_fabmap1_file_is_wrong_kind(tmp_path):
    tree = random_tree(V, 8)
    fm1 = FabMap(tree)
    fm1.add(obs(np.random.default_rng(0), 5))
    path = fm1.save(tmp_path / "fabmap1.npz")
    with pytest.raises(FormatError, match="fabmap1.npz.*place_map"):
        FabMap2.load(path)


def _rewrite(src, dst, *, version=None, **changes):
    arrays, header = load_npz(src, "fabmap2_map", max_version=1)
    arrays.update(changes)
    return save_npz(dst, "fabmap2_map", arrays, format_version=version or header["format_version"],
                    params=header["params"])


def test_future_version_raises(tmp_path):
    fm, _ = build(seed=9, n_places=10)
    path = _rewrite(fm.save(tmp_path / "m.npz"), tmp_path / "future.npz", version=2)
    with pytest.raises(FormatError, match="future.npz.*version 2"):
        FabMap2.load(path)


@pytest.mark.parametrize("case", ["word_range", "indptr_len", "indptr_order", "frames_len",
                                  "defaults_shape", "defaults_value", "duplicate_word",
                                  "training_indices", "missing"])
def test_inconsistent_arrays_raise(tmp_path, case):
    fm, _ = build(seed=10, n_places=12)
    src = fm.save(tmp_path / "m.npz")
    arrays, header = load_npz(src, "fabmap2_map", max_version=1)
    a = {k: v.copy() for k, v in arrays.items()}
    if case == "word_range":
        a["places_indices"][0] = V
    elif case == "indptr_len":
        a["places_indptr"] = a["places_indptr"][:-1]
    elif case == "indptr_order":
        a["places_indptr"][1], a["places_indptr"][2] = a["places_indptr"][2], a["places_indptr"][1]
    elif case == "frames_len":
        a["frames_indptr"] = np.concatenate([a["frames_indptr"], a["frames_indptr"][-1:]])
    elif case == "defaults_shape":
        a["defaults"] = a["defaults"][:-1]
    elif case == "defaults_value":
        a["defaults"][3] += 1.0
    elif case == "duplicate_word":
        ip = a["places_indptr"]
        i = int(np.flatnonzero(np.diff(ip) >= 2)[0])
        a["places_indices"][ip[i] + 1] = a["places_indices"][ip[i]]
    elif case == "training_indices":
        a["training_indices"] = a["training_indices"][::-1].copy()
    elif case == "missing":
        del a["defaults"]
    bad = save_npz(tmp_path / "bad.npz", "fabmap2_map", a, format_version=1,
                   params=header["params"])
    with pytest.raises(FormatError, match="bad.npz"):
        FabMap2.load(bad)
    FabMap2.load(src)  # the untouched file still loads


def test_file_has_no_pickle_and_header_params(tmp_path):
    fm, _ = build(seed=11, n_places=10)
    path = fm.save(tmp_path / "m.npz")
    with zipfile.ZipFile(path) as zf:
        header = json.loads(bytes(np.load(path)["__header__"]).decode())
        assert all(n.endswith(".npy") for n in zf.namelist())
    assert header["kind"] == "fabmap2_map" and header["format_version"] == 1
    p = header["params"]
    assert p["model"] == "chow_liu" and p["n_samples"] == 25 and p["smoothing"] == 0.95
    assert p["random_state"] == 7 and p["n_places"] == 10
    arrays = np.load(path, allow_pickle=False)  # would fail on object arrays
    assert all(arrays[n].dtype != object for n in arrays.files)
