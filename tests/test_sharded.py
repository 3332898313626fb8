"""The sharded FAB-MAP 2.0 map equals one FabMap2 (ALGORITHMS.md section 20), in this process and on Dask.

References: a single :class:`FabMap2` built from the same tree, settings and observations
(its own correctness is tested against brute force in test_fabmap2.py), and brute-force
merges computed here from the dense scores (logsumexp of the whole row, a full sort).
"""
import os
import signal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp

from fabplace.batch import compare_sequence
from fabplace.chow_liu import ChowLiuTree
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.maps import load_map
from fabplace.sharded import ShardedFabMap2, ShardError, shard_like

TOL = 1e-12


def make_pair(tree, S, *, new_place="mean_field", train=None, model="chow_liu", client=None):
    ref = FabMap2(tree, new_place=new_place, model=model, random_state=3)
    sh = ShardedFabMap2(tree, n_shards=S, client=client, new_place=new_place, model=model, random_state=3)
    if train is not None:
        ref.add_training(train)
        sh.add_training(train)
    return ref, sh


def fill(maps, batch, frames, updates=()):
    """The same insertions in both maps: one batch, frame by frame, then place updates."""
    for fm in maps:
        if batch.shape[0]:
            fm.add(batch)
        for z in frames:
            fm.add(z)
        for place, z in updates:
            fm.update_place(place, z)


def brute_top(row, k):
    """Top-k of a dense score row, best first, ties to the lower index (a full sort)."""
    order = sorted(range(row.size), key=lambda i: (-row[i], i))[:k]
    return np.array(order, dtype=np.int64)


def assert_same_answers(ref, sh, Q, k):
    assert sh.n_places == ref.n_places
    a, b = ref.compare(Q), sh.compare(Q)
    np.testing.assert_allclose(b, a, rtol=0, atol=TOL)
    np.testing.assert_array_equal(sh.place_models(), ref.place_models())
    np.testing.assert_allclose(sh.defaults_, ref.defaults_, rtol=0, atol=TOL)
    np.testing.assert_allclose(sh.log_likelihood_offset(Q), ref.log_likelihood_offset(Q), rtol=0, atol=TOL)
    lse_ref = ref.log_normaliser(Q)
    np.testing.assert_allclose(sh.log_normaliser(Q), lse_ref, rtol=TOL, atol=TOL)
    with np.errstate(invalid="ignore"):  # brute force: the whole row at once
        np.testing.assert_allclose(sh.log_normaliser(Q), logsumexp(a, axis=1), rtol=1e-10, atol=1e-10)
    for z, row in zip(Q, a):
        t_ref, t_sh = ref.top_k(z, k), sh.top_k(z, k)
        np.testing.assert_array_equal(t_sh[0], t_ref[0])
        np.testing.assert_array_equal(t_sh[1], t_ref[1])
        np.testing.assert_array_equal(t_sh[0], brute_top(row[1:], k))
        s_ref, s_sh = ref.search(z, k), sh.search(z, k)
        np.testing.assert_array_equal(s_sh[0], s_ref[0])
        np.testing.assert_array_equal(s_sh[1], s_ref[1])
        assert s_sh[2] == pytest.approx(s_ref[2], rel=TOL, abs=TOL)
        m_ref, m_sh = ref.localize(z), sh.localize(z)
        np.testing.assert_allclose(m_sh.posterior, m_ref.posterior, rtol=0, atol=TOL)
        np.testing.assert_allclose(m_sh.log_posterior, m_ref.log_posterior, rtol=0, atol=1e-9)
    if ref.n_places:
        places = np.arange(ref.n_places)[::-2]
        np.testing.assert_allclose(sh.log_likelihood(Q, places), ref.log_likelihood(Q, places),
                                   rtol=0, atol=TOL)


@st.composite
def scenario(draw):
    V = draw(st.integers(4, 20))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    density = draw(st.floats(0.05, 0.6))
    n_batch = draw(st.integers(0, 25))
    n_frames = draw(st.integers(0, 8))
    # rows drawn from a small pool: duplicate places make ties that the merge must break alike
    pool = (rng.random((draw(st.integers(3, 30)), V)) < density).astype(np.uint8)
    rows = pool[rng.integers(0, pool.shape[0], n_batch + n_frames + 6)]
    n = n_batch + n_frames
    updates = [(int(rng.integers(0, n)), rows[n + j]) for j in range(draw(st.integers(0, 2)))] if n else []
    return dict(V=V, seed=seed, density=density, batch=rows[:n_batch], frames=rows[n_batch:n],
                updates=updates, queries=np.vstack([rows[-4:], pool[:2]]),
                S=draw(st.sampled_from([1, 2, 4])), new_place=draw(st.sampled_from(["mean_field", "sampled", None])),
                model=draw(st.sampled_from(["chow_liu", "naive_bayes"])), k=draw(st.integers(0, 12)))


@settings(max_examples=40)
@given(scenario())
def test_sharded_equals_fabmap2_on_random_data(case):
    rng = np.random.default_rng(case["seed"] + 1)
    X = (rng.random((60, case["V"])) < case["density"]).astype(np.uint8)
    tree = ChowLiuTree().fit(X[:40])
    ref, sh = make_pair(tree, case["S"], new_place=case["new_place"], model=case["model"],
                        train=X[40:] if case["new_place"] == "sampled" else None)
    fill((ref, sh), case["batch"], case["frames"], case["updates"])
    assert sh.place_frames_ == ref.place_frames_
    assert_same_answers(ref, sh, case["queries"], case["k"])


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(7)
    V = 30
    X = (rng.random((400, V)) < np.where(rng.random(V) < 0.3, 0.5, 0.1)).astype(np.uint8)
    return ChowLiuTree().fit(X[:150]), X[150:250], X[250:350], X[350:]  # tree, map, query, train


@pytest.mark.parametrize("S", [1, 2, 4])
def test_round_robin_partition_and_repr(data, S):
    tree, M, _, _ = data
    sh = ShardedFabMap2(tree, n_shards=S)
    sh.add(M[:10])
    for z in M[10:13]:
        sh.add(z)
    sizes = sh.shard_sizes()
    assert sum(sizes) == 13 and max(sizes) - min(sizes) <= 1
    assert sizes == [len(range(s, 13, S)) for s in range(S)]
    assert f"n_shards={S}" in repr(sh) and "in-process" in repr(sh)


def test_same_model_as_fabmap2_and_online_loops(data):
    """The online layers work over it unchanged: compare_sequence gives FabMap2's matrices."""
    tree, M, Q, T = data
    ref, sh = make_pair(tree, 3, new_place="sampled", train=T)
    assert sh.same_model_as(ref) and ref.same_model_as(sh)
    assert not sh.same_model_as(FabMap(tree))  # other score offset
    r1, r2 = compare_sequence(ref, M[:40], window=2), compare_sequence(sh, M[:40], window=2)
    np.testing.assert_allclose(r2.log_likelihood, r1.log_likelihood, rtol=0, atol=TOL)
    np.testing.assert_allclose(r2.posterior, r1.posterior, rtol=0, atol=TOL)
    empty = sh.empty_like()
    assert isinstance(empty, ShardedFabMap2) and empty.n_places == 0 and empty.n_shards == 3


def test_loop_closure_detector_on_a_sharded_map(data):
    from fabplace.loop_closure import LoopClosureDetector

    tree, M, _, T = data
    ref, sh = make_pair(tree, 2, new_place="sampled", train=T)
    d1, d2 = LoopClosureDetector(ref), LoopClosureDetector(sh)
    for z in M[:30]:
        a, b = d1.process(z), d2.process(z)
        assert a.best_frame == b.best_frame and a.accepted == b.accepted
        assert b.probability == pytest.approx(a.probability, abs=TOL)


@pytest.mark.parametrize("new_place", ["mean_field", "sampled"])
def test_save_is_a_fabmap2_file_and_load_shards_it(tmp_path, data, new_place):
    tree, M, Q, T = data
    ref, sh = make_pair(tree, 3, new_place=new_place, train=T if new_place == "sampled" else None)
    fill((ref, sh), M[:50], M[50:55], [(4, M[60]), (11, M[61])])
    path = sh.save(tmp_path / "sharded.npz")
    single = load_map(path)  # any FabMap2 reader opens it
    assert type(single) is FabMap2
    np.testing.assert_allclose(single.compare(Q), ref.compare(Q), rtol=0, atol=TOL)
    assert single.place_frames_ == ref.place_frames_
    ref.save(tmp_path / "single.npz")
    for src in (path, tmp_path / "single.npz"):
        again = ShardedFabMap2.load(src, n_shards=4)
        assert again.n_shards == 4 and again.place_frames_ == ref.place_frames_
        assert_same_answers(ref, again, Q[:5], 6)
        if new_place == "sampled":
            np.testing.assert_array_equal(again.training_indices_, ref.training_indices_)
        # frames keep counting from where the saved map stopped
        assert again.add(Q[0])[0] == ref.n_places
        assert again.place_frames_[-1] == [sum(len(f) for f in ref.place_frames_)]


def test_a_shard_failing_mid_query_raises_and_returns_nothing(data, monkeypatch):
    tree, M, Q, _ = data
    sh = ShardedFabMap2(tree, n_shards=4)
    sh.add(M[:20])
    victim = sh._shards.shards[2]
    calls = []

    def broken(*args):
        calls.append(args)
        raise MemoryError("simulated shard failure")

    for method in ("search", "scores_one", "scores", "log_normaliser", "top_k"):
        monkeypatch.setattr(victim, method, broken)
    with pytest.raises(ShardError, match="shard 2 of 4 failed during search: MemoryError"):
        sh.search(Q[0], 3)
    for call in (lambda: sh.localize(Q[0]), lambda: sh.compare(Q[:2]), lambda: sh.log_normaliser(Q[:2]),
                 lambda: sh.top_k(Q[0], 2), lambda: sh.compare_trusted(Q[0])):
        with pytest.raises(ShardError, match="shard 2 of 4"):
            call()
    assert calls  # the failing shard was reached
    monkeypatch.undo()  # a failed query changes nothing: the map answers again
    ref = FabMap2(tree)
    ref.add(M[:20])
    np.testing.assert_allclose(sh.compare(Q[:3]), ref.compare(Q[:3]), rtol=0, atol=TOL)


def test_a_shard_failing_while_adding_makes_the_map_refuse(data, monkeypatch):
    tree, M, Q, _ = data
    sh = ShardedFabMap2(tree, n_shards=2)
    sh.add(M[:6])
    monkeypatch.setattr(sh._shards.shards[1], "add", lambda Z: (_ for _ in ()).throw(OSError("disk gone")))
    with pytest.raises(ShardError, match="shard 1 of 2 failed during add: OSError: disk gone"):
        sh.add(M[6:10])
    assert sh.n_places == 6 and len(sh.place_frames_) == 6
    with pytest.raises(ShardError, match="cannot be used.*no longer agree"):
        sh.compare(Q[0])


def test_bad_arguments_give_clear_errors(data):
    tree, M, _, _ = data
    for bad in (0, -1, True, 2.0, "2"):
        with pytest.raises(ValueError, match="n_shards must be an integer >= 1"):
            ShardedFabMap2(tree, n_shards=bad)
    with pytest.raises(TypeError, match="client must be a distributed.Client"):
        ShardedFabMap2(tree, client="tcp://127.0.0.1:8786")
    with pytest.raises(ValueError, match="timeout"):
        ShardedFabMap2(tree, timeout=0)
    with pytest.raises(TypeError, match="fitted ChowLiuTree"):
        ShardedFabMap2("not a tree")
    sh = ShardedFabMap2(tree, n_shards=2)
    sh.add(M[:5])
    with pytest.raises(ValueError, match="k must be an integer"):
        sh.top_k(M[0], -1)
    with pytest.raises(ValueError, match="words"):
        sh.compare(np.ones((1, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="places must lie in"):
        sh.log_likelihood(M[:1], [7])
    with pytest.raises(TypeError, match="only FAB-MAP 2.0"):
        shard_like(FabMap(tree), n_shards=2)
    with pytest.raises(ValueError, match="empty map"):
        shard_like(_filled(tree, M), n_shards=2)
    sh.close()
    with pytest.raises(ShardError, match="closed"):
        sh.compare(M[0])


def _filled(tree, M):
    fm = FabMap2(tree)
    fm.add(M[:2])
    return fm


# ------------------------------------------------------------------------ on Dask
@pytest.mark.parametrize("S", [2, 4])
def test_dask_shards_equal_fabmap2(dask_workers, data, S):
    tree, M, Q, T = data
    ref, sh = make_pair(tree, S, new_place="sampled", train=T, client=dask_workers)
    fill((ref, sh), M[:60], M[60:66], [(5, M[70])])
    assert "dask" in repr(sh) and sum(sh.shard_sizes()) == 66
    assert_same_answers(ref, sh, Q[:6], 8)
    sh.close()


def test_run_shards_gives_the_same_outputs(dask_workers, data, tmp_path):
    """``fabplace run --observations ... --shards S`` writes the files the unsharded run writes."""
    from fabplace.cli import main

    tree, M, _, T = data
    np.save(tmp_path / "obs.npy", M[:40])
    np.save(tmp_path / "train.npy", T)
    base = ["run", "--observations", str(tmp_path / "obs.npy"), "--train-observations",
            str(tmp_path / "train.npy"), "--variant", "fabmap2", "--new-place", "sampled", "-q"]
    assert main(base + ["--out", str(tmp_path / "one")]) == 0
    assert main(base + ["--shards", "3", "--out", str(tmp_path / "three")]) == 0
    assert main(base + ["--shards", "2", "--scheduler", dask_workers.scheduler.address,
                        "--out", str(tmp_path / "dask")]) == 0
    names = ["posteriors.npy", "log_likelihoods.npy", "results.txt"]
    if (tmp_path / "one" / "detections.csv").exists():
        names.append("detections.csv")
    for name in names:
        ref = (tmp_path / "one" / name).read_bytes()
        assert (tmp_path / "three" / name).read_bytes() == ref, name
        assert (tmp_path / "dask" / name).read_bytes() == ref, name


def test_run_shards_refusals(tmp_path, data, capsys, monkeypatch):
    from fabplace.cli import main

    tree, M, _, T = data
    np.save(tmp_path / "obs.npy", M[:5])
    base = ["run", "--observations", str(tmp_path / "obs.npy"), "--train-observations", str(tmp_path / "obs.npy"),
            "--out", str(tmp_path / "o"), "-q"]
    with pytest.raises(SystemExit, match="--shards needs --variant fabmap2"):
        main(base + ["--variant", "fabmap1", "--shards", "2"])
    with pytest.raises(SystemExit, match="add --shards"):
        main(base + ["--variant", "fabmap2", "--workers", "2"])
    monkeypatch.setitem(__import__("sys").modules, "distributed", None)  # the extra is missing
    with pytest.raises(SystemExit) as exc:
        main(base + ["--variant", "fabmap2", "--shards", "2", "--workers", "2"])
    assert str(exc.value) == ("fabplace run: --workers needs the [dask] extra: pip install 'fabplace[dask]'")


def test_a_dead_worker_raises_shard_error(dask_workers, data):
    """Kill the worker process holding a shard mid-session: the next query raises ShardError.

    The last test of the module: the cluster is shut down after it (its nanny restarts the
    worker, but the shard's state is gone)."""
    tree, M, Q, _ = data
    # timeout: a call to a worker that is already dead would wait for Dask's connect timeout (30 s)
    sh = ShardedFabMap2(tree, n_shards=2, client=dask_workers, timeout=3)
    sh.add(M[:20])
    sh.search(Q[0], 3)
    worker = sorted(dask_workers.scheduler_info()["workers"])[0]
    pid = dask_workers.run(os.getpid, workers=[worker])[worker]
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(ShardError, match="shard 0 of 2 failed during search"):
        sh.search(Q[0], 3)
    with pytest.raises(ShardError):
        sh.localize(Q[1])
