"""The online detector with sequence matching and descriptor fusion on, and the offline
rescoring of a traverse (fabplace.evaluation.protocol.rescore_traverse).

Synthetic binary observations over a tiny Chow-Liu tree (as tests/test_loop_closure.py);
every expectation is computed here, never copied from a run.
"""
import numpy as np
import pytest

from fabplace.chow_liu import ChowLiuTree
from fabplace.config import resolve_config
from fabplace.evaluation.protocol import rescore_traverse
from fabplace.fabmap import FabMap
from fabplace.loop_closure import LoopClosureDetector

V = 120
D = 24  # descriptor length


def _places(n, rng, density=0.08):
    return (rng.random((n, V)) < density).astype(np.uint8)


def _noisy(z, rng, flip, drop):
    out = z.copy()
    on = np.flatnonzero(z)
    out[rng.choice(on, size=int(drop * on.size), replace=False)] = 0
    out[rng.random(V) < flip] = 1
    return out


@pytest.fixture(scope="module", autouse=True)
def _one_numba_thread():
    """The kernels give the same numbers on any thread count; on a loaded 2-core machine the
    OpenMP start-up of a parallel region per frame costs ~0.1-0.4 s, so run them on one."""
    import numba

    n = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(n)


@pytest.fixture(scope="module")
def tree():
    return ChowLiuTree().fit(_places(300, np.random.default_rng(1)))


def _route(seed, *, flip=0.01, drop=0.2, desc_noise=0.3):
    """Frames 0..29 a route, 30..59 elsewhere, 60..89 the route again (noisy); descriptors too."""
    rng = np.random.default_rng(seed)
    route, other = _places(30, rng), _places(30, rng)
    frames = np.vstack([route, other, [_noisy(z, rng, flip, drop) for z in route]])
    d = rng.normal(size=(60, D))
    descs = np.vstack([d, d[:30] + desc_noise * rng.normal(size=(30, D))])
    truth = np.r_[np.full(60, -1), np.arange(30)]
    return frames, descs, truth


def _run(tree, frames, descs=None, **kw):
    det = LoopClosureDetector(FabMap(tree), **kw)
    res = [det.process(z, descriptor=None if descs is None else descs[i]) for i, z in enumerate(frames)]
    return det, res


# ----------------------------------------------------------------------------- (a) exclusion
@pytest.mark.parametrize("window, L, w", [(3, 7, 0.0), (10, 4, 0.0), (0, 5, 0.0), (2, 6, 1.0), (6, 0, 0.5),
                                          (5, 5, 2.0)])
def test_recent_frames_excluded_and_never_hypotheses(tree, window, L, w):
    frames, descs, _ = _route(0)
    det, res = _run(tree, frames, descs if w > 0 else None, window=window, sequence_length=L,
                    descriptor_weight=w)
    excluded = max(window, L)
    assert det.excluded_frames == excluded
    for i, r in enumerate(res):
        assert r.n_places == max(0, i - excluded), i
        if r.n_places == 0:
            assert r.best_place == -1 and r.best_frame == -1
        else:
            # places are frames 0 .. i - excluded - 1, in order; the best one among them
            assert 0 <= r.best_frame == r.best_place < i - excluded
            lp = r.log_posterior
            assert lp.shape == (1 + r.n_places,)
            assert np.all(np.isfinite(lp))
            assert np.exp(lp).sum() == pytest.approx(1.0, abs=1e-9)
            assert r.best_place == int(np.argmax(lp[1:]))
    # the last frame joined the queue after it was answered
    assert det.fabmap.n_places == len(frames) - 1 - excluded


# ----------------------------------------------------------------------------- (b) causality
@pytest.mark.parametrize("L, w", [(5, 0.0), (0, 1.0), (6, 1.0)])
def test_earlier_results_do_not_depend_on_later_frames(tree, L, w):
    frames, descs, _ = _route(1, flip=0.05, drop=0.5)
    k = 70
    rng = np.random.default_rng(99)
    junk = (rng.random((len(frames) - k - 1, V)) < 0.5).astype(np.uint8)
    junk_d = 100 * rng.normal(size=(len(frames) - k - 1, D))
    a_frames, a_descs = frames, descs
    b_frames, b_descs = np.vstack([frames[: k + 1], junk]), np.vstack([descs[: k + 1], junk_d])
    kw = dict(window=4, sequence_length=L, descriptor_weight=w)
    _, ra = _run(tree, a_frames, a_descs if w else None, **kw)
    _, rb = _run(tree, b_frames, b_descs if w else None, **kw)
    _, rc = _run(tree, frames[: k + 1], descs[: k + 1] if w else None, **kw)  # later frames never seen
    assert len(rc) == k + 1
    for i in range(k + 1):
        for other in (rb, rc):
            x, y = ra[i], other[i]
            assert (x.best_frame, x.n_places, x.accepted) == (y.best_frame, y.n_places, y.accepted), i
            assert x.probability == y.probability and x.log_odds == y.log_odds and x.score == y.score
            np.testing.assert_array_equal(x.log_posterior, y.log_posterior)
    # and the garbage did change what came after (the comparison is not vacuous)
    assert any(not np.array_equal(ra[i].log_posterior, rb[i].log_posterior) for i in range(k + 1, len(frames)))


# ----------------------------------------------------------------------------- (c) descriptors
def test_descriptor_required_when_fused(tree):
    frames, descs, _ = _route(2)
    det = LoopClosureDetector(FabMap(tree), window=2, descriptor_weight=1.0)
    with pytest.raises(ValueError, match="descriptor"):
        det.process(frames[0])  # even the first frame (empty map)
    assert det.n_frames == 0
    for i in range(6):
        det.process(frames[i], descriptor=descs[i])
    with pytest.raises(ValueError, match="descriptor"):
        det.process(frames[6])
    # without fusion no descriptor is needed
    LoopClosureDetector(FabMap(tree), window=2).process(frames[0])


def test_descriptor_of_wrong_length_refused(tree):
    frames, descs, _ = _route(3)
    det = LoopClosureDetector(FabMap(tree), window=2, descriptor_weight=1.0)
    for i in range(6):
        det.process(frames[i], descriptor=descs[i])
    assert det.fabmap.n_places == 3
    for bad in (descs[6][:-1], np.r_[descs[6], 0.0], descs[6][None, :], np.r_[descs[6][:-1], np.nan]):
        with pytest.raises(ValueError, match="descriptor"):
            det.process(frames[6], descriptor=bad)
    assert det.n_frames == 6  # a refused frame leaves no trace
    r = det.process(frames[6], descriptor=descs[6])
    assert r.n_places == 4 and det.n_frames == 7


def test_descriptor_length_checked_before_the_map_holds_any(tree):
    # the first frames are still inside the window (the map is empty): a frame with another
    # length must be refused at once, not later when the first frames join the map
    frames, descs, _ = _route(3)
    det = LoopClosureDetector(FabMap(tree), window=3, descriptor_weight=1.0)
    det.process(frames[0], descriptor=descs[0])
    with pytest.raises(ValueError, match="length"):
        det.process(frames[1], descriptor=descs[1][:-2])
    # the detector still works with the right length, and the map stays consistent
    res = [det.process(frames[i], descriptor=descs[i]) for i in range(1, 10)]
    assert [r.n_places for r in res] == [max(0, i - 3) for i in range(1, 10)]
    assert det._descriptors.n_places == det.fabmap.n_places


def test_fused_descriptor_changes_the_ranking(tree):
    # FAB-MAP sees pure noise on the revisit; the descriptor alone knows the place
    rng = np.random.default_rng(4)
    frames = _places(40, rng)
    descs = rng.normal(size=(40, D))
    frames[35] = _places(1, rng)[0]
    descs[35] = descs[12] + 0.05 * rng.normal(size=D)
    _, plain = _run(tree, frames, window=3)
    _, fused = _run(tree, frames, descs, window=3, descriptor_weight=3.0)
    assert plain[35].best_frame != 12
    assert fused[35].best_frame == 12


# ----------------------------------------------------------------------------- (d) revisit
def test_sequence_finds_more_of_a_noisy_revisit(tree):
    frames, _, truth = _route(0, flip=0.08, drop=0.7)

    def n_correct(L):
        _, res = _run(tree, frames, window=5, sequence_length=L)
        return sum(abs(res[i].best_frame - truth[i]) <= 1 for i in range(60, 90))

    single, seq = n_correct(0), n_correct(5)
    assert seq > single, (single, seq)
    assert seq >= 24, (single, seq)  # most of the revisit, not a marginal gain


# ----------------------------------------------------------------------------- (e) flush
@pytest.mark.parametrize("window, L, w", [(5, 0, 0.0), (3, 8, 1.0)])
def test_flush_keep_zero_puts_every_frame_in_the_map(tree, window, L, w):
    frames, descs, _ = _route(5)
    n = 25
    det, _ = _run(tree, frames[:n], descs[:n] if w else None, window=window, sequence_length=L,
                  descriptor_weight=w)
    excluded = max(window, L)
    assert det.fabmap.n_places == n - 1 - excluded  # the last frame was answered, then queued
    det.flush()  # default: what the next process() would do first
    assert det.fabmap.n_places == n - excluded
    det.flush(keep=2)
    assert det.fabmap.n_places == n - 2
    det.flush(keep=0)
    assert det.fabmap.n_places == n
    assert det._place_first_frame == list(range(n))
    assert list(det.fabmap.place_frames_) == [[i] for i in range(n)] or \
        [list(f) for f in det.fabmap.place_frames_] == [[i] for i in range(n)]
    if w:
        assert det._descriptors.n_places == n
        np.testing.assert_array_equal(det._descriptors.matrix, descs[:n])
    # the next frame is compared with every frame seen
    r = det.process(frames[n - 1], descriptor=descs[n - 1] if w else None)
    assert r.n_places == n and r.log_posterior.shape == (1 + n,)
    if L == 0:  # single frames: an exact copy of the last frame finds it
        assert r.best_frame == n - 1


def test_flush_refuses_negative_keep(tree):
    frames, _, _ = _route(5)
    det, _ = _run(tree, frames[:10], window=4)
    with pytest.raises(ValueError, match="keep"):
        det.flush(keep=-1)
    assert det.fabmap.n_places == 10 - 1 - 4  # unchanged


# ----------------------------------------------------------------------------- rescore_traverse
def _traverse_ll(rng, n_q, n_m):
    ll = rng.normal(-500.0, 30.0, size=(n_q, 1 + n_m))
    ll[rng.random((n_q, 1 + n_m)) < 0.05] = -np.inf
    ll[:, 0] = rng.normal(-500.0, 30.0, n_q)
    return ll


@pytest.mark.parametrize("name_override", ["descriptor.name=none", "descriptor.weight=0"])
def test_rescore_without_sequence_or_descriptor_is_identity(name_override):
    rng = np.random.default_rng(0)
    ll = _traverse_ll(rng, 20, 15)
    before = ll.copy()
    cfg = resolve_config(["sequence.length=0", name_override])
    out = rescore_traverse(ll, cfg)
    np.testing.assert_array_equal(out, before)
    np.testing.assert_array_equal(ll, before)  # the input is not modified


@pytest.mark.parametrize("overrides, fused", [
    (["sequence.length=4", "descriptor.name=none"], False),
    (["sequence.length=0", "descriptor.weight=1.5"], True),
    (["sequence.length=5", "descriptor.weight=1.0"], True),
    (["sequence.length=3", "descriptor.weight=1.0", "descriptor.similarity=correlation",
      "sequence.contrast_window=3"], True),
])
def test_rescore_row_depends_on_earlier_rows_only(overrides, fused):
    rng = np.random.default_rng(1)
    n_q, n_m = 24, 18
    ll = _traverse_ll(rng, n_q, n_m)
    mdesc = rng.normal(size=(n_m, D))
    qdesc = rng.normal(size=(n_q, D))
    cfg = resolve_config(overrides)
    kw = dict(map_descriptors=mdesc, query_descriptors=qdesc) if fused else {}
    full = rescore_traverse(ll, cfg, **kw)
    assert full.shape == ll.shape
    assert not np.array_equal(full, ll)  # rescoring did something
    for i in (0, 1, 5, 12, n_q - 2):
        junk = ll.copy()
        junk[i + 1:] = rng.normal(0.0, 1e3, size=junk[i + 1:].shape)
        jq = qdesc.copy()
        jq[i + 1:] = 1e3 * rng.normal(size=jq[i + 1:].shape)
        kw_j = dict(map_descriptors=mdesc, query_descriptors=jq) if fused else {}
        out = rescore_traverse(junk, cfg, **kw_j)
        np.testing.assert_array_equal(out[: i + 1], full[: i + 1], err_msg=f"row <= {i}")
        assert not np.array_equal(out[i + 1:], full[i + 1:])
    # the prefix alone gives the same rows (nothing after row i is even needed)
    kw_p = dict(map_descriptors=mdesc, query_descriptors=qdesc[:10]) if fused else {}
    np.testing.assert_array_equal(rescore_traverse(ll[:10], cfg, **kw_p), full[:10])


def test_rescore_fusion_needs_descriptors():
    rng = np.random.default_rng(2)
    cfg = resolve_config(["descriptor.weight=1.0"])
    with pytest.raises(ValueError, match="descriptors"):
        rescore_traverse(_traverse_ll(rng, 5, 6), cfg)
