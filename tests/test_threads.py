"""fabplace.threads: hot stages run inside the thread limit, user settings win, results unchanged."""
import numpy as np
import pytest
import threadpoolctl

import fabplace.threads as threads
from fabplace.chow_liu import ChowLiuTree
from fabplace.cli import main
from fabplace.threads import USER_THREAD_VARS, limit_threads
from fabplace.vocabulary import Vocabulary


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    """No user thread variables, the auto policy re-decided at every stage."""
    for var in USER_THREAD_VARS + (threads.ENV_VAR,):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(threads, "AUTO_TTL", 0.0)


def pool_threads():
    """{(user_api, filepath): threads} of every loaded BLAS / OpenMP pool, plus numba."""
    import numba

    n_numba = numba.get_num_threads()  # first: starting numba's threading layer loads a libgomp
    out = {(i["user_api"], i["filepath"]): i["num_threads"] for i in threadpoolctl.threadpool_info()}
    out[("numba", "")] = n_numba
    return out


def multi_threaded():
    """Pools that could be limited: skip where every pool already has one thread."""
    import sklearn.cluster  # noqa: F401  (load scikit-learn's OpenMP pool)

    before = pool_threads()
    if max(before.values()) < 2:
        pytest.skip("every thread pool has a single thread here: nothing to limit")
    return before


def record_pools(monkeypatch, owner, name):
    """Wrap ``owner.name`` so that each call records the pools' thread counts inside it."""
    seen = []
    original = getattr(owner, name)

    def wrapper(*args, **kwargs):
        seen.append(pool_threads())
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapper)
    return seen


def sift_like(n, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.gamma(0.6, 25.0, (40, 128)).astype(np.float32)
    return np.maximum(centres[rng.integers(0, 40, n)] + rng.normal(0, 8, (n, 128)).astype(np.float32), 0)


# ----------------------------------------------------------------------------- the stages
def test_vocabulary_fit_runs_inside_the_explicit_limit(monkeypatch):
    from sklearn.cluster import MiniBatchKMeans

    before = multi_threaded()
    monkeypatch.setenv(threads.ENV_VAR, "1")
    seen = record_pools(monkeypatch, MiniBatchKMeans, "fit")
    Vocabulary(20, n_init=1, max_iter=5, random_state=0).fit(sift_like(600))
    assert len(seen) == 1
    assert set(seen[0].values()) == {1}, seen[0]  # BLAS, both OpenMPs and numba
    assert pool_threads() == before  # restored


def test_auto_policy_follows_the_idle_cpus(monkeypatch):
    """Loaded (0 idle CPUs): one thread in every pool; idle: the pools keep their threads."""
    before = multi_threaded()
    voc = Vocabulary(50, n_init=1, max_iter=5, random_state=0).fit(sift_like(800))
    seen = record_pools(monkeypatch, Vocabulary, "assign")
    descs = [sift_like(300, seed=s) for s in range(3)]

    monkeypatch.setattr(threads, "idle_cpus", lambda *a, **k: 0.0)
    loaded = voc.transform(descs)
    assert set(seen[-1].values()) == {1}, seen[-1]

    monkeypatch.setattr(threads, "idle_cpus", lambda *a, **k: float(threads.available_cpus()))
    idle = voc.transform(descs)
    assert seen[-1] == before  # an idle machine keeps every thread
    np.testing.assert_array_equal(loaded, idle)


def test_encoder_and_tree_run_inside_the_limit(monkeypatch):
    from fabplace.encoder import ObservationEncoder
    from fabplace.features import SiftExtractor

    multi_threaded()
    monkeypatch.setattr(threads, "idle_cpus", lambda *a, **k: 0.0)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (120, 160), dtype=np.uint8) for _ in range(3)]
    voc = Vocabulary(20, n_init=1, max_iter=5, random_state=0).fit(sift_like(400))
    enc = ObservationEncoder(SiftExtractor(min_side=0), voc)
    seen = record_pools(monkeypatch, Vocabulary, "assign")
    enc.encode_many(images)
    assert seen and all(set(s.values()) == {1} for s in seen)

    import fabplace.chow_liu as chow_liu

    seen = record_pools(monkeypatch, chow_liu, "_cooccurrence_counts")
    ChowLiuTree().fit((rng.random((50, 30)) < 0.3).astype(np.uint8))
    assert len(seen) == 1 and set(seen[0].values()) == {1}


# ----------------------------------------------------------------------------- policy
def test_user_thread_variables_are_left_alone(monkeypatch):
    before = multi_threaded()
    monkeypatch.setattr(threads, "idle_cpus", lambda *a, **k: 0.0)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert threads.thread_setting() == "off"
    with limit_threads() as n:
        assert n is None
        assert pool_threads() == before
    monkeypatch.setenv(threads.ENV_VAR, "1")  # fabplace's own variable still applies
    with limit_threads() as n:
        assert n == 1 and set(pool_threads().values()) == {1}


def test_off_and_bad_values(monkeypatch):
    before = multi_threaded()
    monkeypatch.setattr(threads, "idle_cpus", lambda *a, **k: 0.0)
    monkeypatch.setenv(threads.ENV_VAR, "off")
    with limit_threads() as n:
        assert n is None and pool_threads() == before
    for bad in ("0", "-2", "many", "1.5"):
        monkeypatch.setenv(threads.ENV_VAR, bad)
        with pytest.raises(ValueError, match=threads.ENV_VAR):
            threads.thread_setting()
    for bad in (0, -1, 1.5, True, "two"):
        with pytest.raises(ValueError, match="n_threads"):
            with limit_threads(bad):
                pass


def test_bad_variable_is_a_one_line_cli_error(monkeypatch, tmp_path, capsys):
    X = tmp_path / "x.npy"
    np.save(X, (np.random.default_rng(0).random((10, 8)) < 0.4).astype(np.uint8))
    monkeypatch.setenv(threads.ENV_VAR, "lots")
    assert main(["tree", "--observations", str(X), "--out", str(tmp_path / "t.tree.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fabplace tree: error:") and threads.ENV_VAR in err[0]


def test_never_raises_a_pool_and_restores_nested_limits():
    before = multi_threaded()
    with threadpoolctl.threadpool_limits(1):  # the user's own limit
        with limit_threads(4) as n:
            assert n == 4
            assert {v for k, v in pool_threads().items() if k[0] != "numba"} == {1}
    assert pool_threads() == before
    with limit_threads(1):
        assert set(pool_threads().values()) == {1}
        with limit_threads(2):  # back up to (at most) the pools' own counts
            inner = pool_threads()
            assert all(inner[k] == min(2, before[k]) for k in before)
        assert set(pool_threads().values()) == {1}
        assert threads.current_limit() == 1
    assert pool_threads() == before and threads.current_limit() is None


def test_restored_after_an_exception():
    before = multi_threaded()
    with pytest.raises(RuntimeError):
        with limit_threads(1):
            raise RuntimeError("stage failed")
    assert pool_threads() == before


def test_idle_cpus_counts_only_this_process_cpus(monkeypatch, tmp_path):
    """Pinned to CPUs 0-1 of 4: CPU 0 busy, 1-3 idle -> 1 idle CPU (not 3, nor 2 of 2)."""
    stat = tmp_path / "stat"
    ticks = [0]

    def write():
        t = ticks[0]
        lines = ["cpu  1 1 1 1 1 1 1 1 0 0", f"cpu0 {100 + t} 0 0 100 0 0 0 0 0 0"]
        lines += [f"cpu{i} 100 0 0 {100 + t} 0 0 0 0 0 0" for i in (1, 2, 3)]
        stat.write_text("\n".join(lines + ["intr 1 2 3", "ctxt 5"]) + "\n")

    class FakeTime:  # each 50 ms sample: CPU 0 runs 5 ticks, CPUs 1-3 are idle 5 ticks
        monotonic = staticmethod(threads.time.monotonic)

        @staticmethod
        def sleep(_):
            ticks[0] += 5
            write()

    write()
    monkeypatch.setattr(threads, "_PROC_STAT", str(stat))
    monkeypatch.setattr(threads, "time", FakeTime)
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (0.0, 0.0, 0.0))  # must not be used
    assert threads.available_cpus() <= 2
    assert threads.idle_cpus() == pytest.approx(min(1.0, threads.available_cpus()))
    assert threads.auto_threads() == 1


def test_idle_cpus_is_a_plausible_count():
    idle = threads.idle_cpus(0.02)
    assert idle is None or 0.0 <= idle <= threads.available_cpus()
    assert threads.auto_threads() in (None, *range(1, threads.available_cpus() + 1))


# ----------------------------------------------------------------------------- same results
def fitted(n_threads, fn):
    with threadpoolctl.threadpool_limits(n_threads):
        import numba

        n0 = numba.get_num_threads()
        numba.set_num_threads(min(n_threads, numba.config.NUMBA_NUM_THREADS))
        try:
            return fn()
        finally:
            numba.set_num_threads(n0)


def test_results_identical_with_one_and_all_threads(monkeypatch):
    """Words, labels, bits and trees do not depend on the thread count (only the last bits
    of scikit-learn's OpenMP inertia sum may)."""
    multi_threaded()
    monkeypatch.setenv(threads.ENV_VAR, "off")  # the thread count comes from `fitted` only
    n_all = max(2, threads.available_cpus())
    x = sift_like(3000)
    rng = np.random.default_rng(1)
    binary = rng.integers(0, 256, (5000, 32), dtype=np.uint8)  # 5000 x 500 words: the parallel kernel
    X = (rng.random((300, 400)) < 0.3).astype(np.uint8)  # dense: the BLAS co-occurrence path

    def run():
        v = Vocabulary(60, n_init=2, max_iter=10, random_state=0).fit(x)
        h = Vocabulary(500, n_init=1, max_iter=3, random_state=0).fit(binary)
        t = ChowLiuTree().fit(X)
        return v, v.quantize(x), h, h.quantize(binary), t

    one = fitted(1, run)
    many = fitted(n_all, run)
    np.testing.assert_array_equal(one[0].words_, many[0].words_)
    assert one[0].n_iter_ == many[0].n_iter_
    assert one[0].inertia_ == pytest.approx(many[0].inertia_, rel=1e-5)
    np.testing.assert_array_equal(one[1], many[1])
    np.testing.assert_array_equal(one[2].words_, many[2].words_)
    assert one[2].inertia_ == many[2].inertia_
    np.testing.assert_array_equal(one[3], many[3])
    for a in ("parent_", "p_", "p_given_parent_present_", "p_given_parent_absent_", "edge_mi_"):
        np.testing.assert_array_equal(getattr(one[4], a), getattr(many[4], a))
