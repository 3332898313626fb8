"""Visual vocabulary: cluster local descriptors into words, quantise images into words.

Two metrics:

- ``"euclidean"`` for real-valued descriptors (SIFT): words are the centres of
  scikit-learn's ``MiniBatchKMeans``.
- ``"hamming"`` for packed binary descriptors (ORB, ``uint8``): k-majority clustering
  (Grana et al. 2013; the DBoW2 approach for binary features): points are assigned by
  Hamming distance and each centre becomes the bitwise majority of its members.

Quantisation is always the *exact* nearest word (ties go to the lowest word index), so a
fitted vocabulary needs nothing but its ``words_`` array; that is all :meth:`Vocabulary.save`
stores, and loading takes milliseconds. Observations (:meth:`Vocabulary.transform`) may also
set each descriptor's next nearest words (``assignment="multiple"``, :mod:`fabplace.assignment`).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from . import io as _io
from .assignment import ASSIGNMENTS, MAX_K, AssignmentRule, k_nearest_words, words_of_assignment
from .choices import VOCABULARY_ALGORITHMS
from .estimator import EstimatorBase
from .exceptions import FormatError, NotFittedError
from .threads import limit_threads
from .validation import check_choice, check_int, check_random_state, jsonable_random_state

logger = logging.getLogger(__name__)

__all__ = ["Vocabulary"]

FORMAT_KIND = "vocabulary"
FORMAT_VERSION = 1
_METRICS = ("auto", "euclidean", "hamming")
ALGORITHMS = VOCABULARY_ALGORITHMS  # declared once in fabplace.choices
# Lloyd rounds of one hierarchical node stop when the inertia improves by less than this.
_LLOYD_TOL = 1e-4
# Above this many (descriptor, word) pairs the parallel Hamming kernel is worth its threads.
_PARALLEL_MIN_PAIRS = 2_000_000
# Rows per chunk of the float64 search and of training assignments: (chunk, K) blocks of
# 2**22 elements (32 MB in float64).
_CHUNK_ELEMENTS = 1 << 22
# The same for the float32 search (a (chunk, K) block near 8 MB stays in cache better).
_CHUNK_ELEMENTS_F32 = 1 << 21
# Above this magnitude float32 products could overflow: quantise in float64 instead.
_F32_SAFE_MAX = 1e15
# Absolute error of float32 products that underflow (smallest normal float32 is ~1.2e-38).
_F32_TINY = 1e-37


# ----------------------------------------------------------------------------- helpers
def _descriptor_array(x) -> np.ndarray:
    # Accept fabplace.features.Features (or anything with .descriptors) as well as arrays.
    return np.asarray(getattr(x, "descriptors", x))


def _metric_for_dtype(dtype: np.dtype) -> str:
    if dtype == np.uint8:
        return "hamming"
    if dtype.kind == "f":
        return "euclidean"
    raise TypeError(
        f"descriptors have dtype {dtype}; use float (e.g. SIFT, float32) for the "
        "euclidean metric or uint8 packed bits (e.g. ORB) for the hamming metric"
    )


def _check_dtype_for_metric(dtype: np.dtype, metric: str) -> None:
    if metric == "hamming" and dtype != np.uint8:
        raise TypeError(
            f"the hamming metric needs uint8 packed-bit descriptors (e.g. ORB); got dtype "
            f"{dtype}. Use metric='euclidean' for real-valued descriptors"
        )
    if metric == "euclidean" and dtype.kind != "f":
        raise TypeError(
            f"the euclidean metric needs float descriptors (e.g. SIFT); got dtype {dtype}. "
            "Use metric='hamming' for uint8 binary descriptors, or convert with "
            ".astype(np.float32) if these really are real-valued"
        )


def _check_finite(x: np.ndarray, what: str) -> None:
    if x.dtype.kind == "f" and x.size and not np.isfinite(x).all():
        raise ValueError(f"{what} contain NaN or infinite values; remove or repair them first")


def _pack_words(x: np.ndarray) -> np.ndarray:
    """uint8 (N, B) packed bits -> uint64 (N, ceil(B/8)); zero padding keeps distances."""
    n, b = x.shape
    n_words = (b + 7) // 8
    buf = np.zeros((n, n_words * 8), dtype=np.uint8)
    buf[:, :b] = x
    return buf.view(np.uint64)


def _unpack_words(c: np.ndarray, n_bytes: int) -> np.ndarray:
    """Inverse of :func:`_pack_words`."""
    return np.ascontiguousarray(np.ascontiguousarray(c).view(np.uint8)[:, :n_bytes])


def _hamming_nearest(x64: np.ndarray, c64: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from ._kernels import hamming as _hk

    n = x64.shape[0]
    labels = np.empty(n, dtype=np.int64)
    dists = np.empty(n, dtype=np.int64)
    if n == 0:
        return labels, dists
    kernel = (
        _hk._hamming_nearest_parallel
        if n * c64.shape[0] >= _PARALLEL_MIN_PAIRS
        else _hk._hamming_nearest
    )
    kernel(x64, c64, labels, dists)
    return labels, dists


def _relocate_empty(
    x64: np.ndarray, labels: np.ndarray, dists: np.ndarray, centres: np.ndarray
) -> int:
    """Re-seed empty clusters in place from the points farthest from their centre.

    Farthest first, ties to the lowest point index (stable sort), so it is deterministic.
    Points at distance 0 are never used (they would duplicate a centre). Returns the
    number of clusters re-seeded.
    """
    k = centres.shape[0]
    sizes = np.bincount(labels, minlength=k)
    empty = np.flatnonzero(sizes == 0)
    if empty.size == 0:
        return 0
    order = np.argsort(-dists, kind="stable")
    n_done = 0
    for j, p in zip(empty, order):
        if dists[p] <= 0:
            break
        centres[j] = x64[p]
        labels[p] = j
        dists[p] = 0
        n_done += 1
    return n_done


def _k_majority(
    x64: np.ndarray, init_centres: np.ndarray, max_iter: int
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """k-majority clustering of packed binary descriptors.

    Parameters
    ----------
    x64 : ndarray of uint64, shape (N, W)
        Packed descriptors (see :func:`_pack_words`).
    init_centres : ndarray of uint64, shape (K, W)
        Initial centres (not modified).
    max_iter : int
        Maximum number of assign / update rounds.

    Returns
    -------
    centres : ndarray of uint64, shape (K, W)
    labels : ndarray of int64, shape (N,)
        Nearest centre of each point under the returned centres.
    inertia : int
        Sum of Hamming distances to the nearest centre.
    n_iter : int
        Rounds run; fewer than ``max_iter`` when the assignment stopped changing.
    """
    from ._kernels import hamming as _hk

    centres = np.array(init_centres, dtype=np.uint64, copy=True)
    k = centres.shape[0]
    counts = np.zeros(k, dtype=np.int64)
    prev = None
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        labels, dists = _hamming_nearest(x64, centres)
        _relocate_empty(x64, labels, dists, centres)
        if prev is not None and np.array_equal(labels, prev):
            break  # same assignment -> the majority update would give the same centres
        centres = _hk._majority_update(x64, labels, centres, counts)
        prev = labels
    labels, dists = _hamming_nearest(x64, centres)
    return centres, labels, int(dists.sum()), n_iter


# ----------------------------------------------------------------------------- k-means tree
def _assign_f32(x: np.ndarray, centres: np.ndarray, x2: np.ndarray):
    """Nearest centre by float32 BLAS (training only; quantisation uses the exact search).

    Returns labels (int64) and squared distances (float64, clipped at 0).
    """
    k, d = centres.shape
    c64 = centres.astype(np.float64)
    aug = np.empty((k, d + 1), dtype=np.float32)
    aug[:, :d] = -c64
    aug[:, d] = 0.5 * np.einsum("ij,ij->i", c64, c64)
    n = x.shape[0]
    labels = np.empty(n, dtype=np.int64)
    dist = np.empty(n, dtype=np.float64)
    chunk = max(1, _CHUNK_ELEMENTS // max(k, 1))
    buf = np.empty((min(chunk, n), d + 1), dtype=np.float32)
    buf[:, d] = 1.0
    for s in range(0, n, chunk):
        m = min(chunk, n - s)
        buf[:m, :d] = x[s:s + m]
        h = buf[:m] @ aug.T
        lab = np.argmin(h, axis=1)
        labels[s:s + m] = lab
        dist[s:s + m] = x2[s:s + m] + 2.0 * h[np.arange(m), lab]
    np.maximum(dist, 0.0, out=dist)
    return labels, dist


def _centroids(x: np.ndarray, labels: np.ndarray, k: int, old: np.ndarray) -> np.ndarray:
    """Mean of each cluster (float64 sums in a fixed order: deterministic); empty keep ``old``."""
    import scipy.sparse as sp  # here, not at module level: loading a vocabulary needs no scipy

    n = x.shape[0]
    sums = np.zeros((k, x.shape[1]), dtype=np.float64)
    step = 65536  # float64 copies of x one block at a time
    for s in range(0, n, step):
        lab = labels[s:s + step]
        m = lab.shape[0]
        onehot = sp.csr_matrix((np.ones(m), (lab, np.arange(m))), shape=(k, m))
        sums += onehot @ np.asarray(x[s:s + step], dtype=np.float64)
    counts = np.bincount(labels, minlength=k)
    out = old.astype(np.float64)
    nz = counts > 0
    out[nz] = sums[nz] / counts[nz, None]
    return out.astype(np.float32)


def _lloyd(x, x2, init, max_iter):
    """Lloyd's k-means from ``init`` (float32 (k, D)); empty clusters re-seeded farthest-first.

    Returns centres, labels, inertia, rounds.
    """
    centres = np.array(init, dtype=np.float32, copy=True)
    k = centres.shape[0]
    prev = np.inf
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        labels, dist = _assign_f32(x, centres, x2)
        inertia = float(dist.sum())
        sizes = np.bincount(labels, minlength=k)
        empty = np.flatnonzero(sizes == 0)
        moved = 0
        if empty.size:
            order = np.argsort(-dist, kind="stable")
            for j, p in zip(empty, order):
                if dist[p] <= 0:
                    break  # only points sitting on a centre are left (duplicates)
                centres[j] = x[p]
                labels[p] = j
                dist[p] = 0.0
                moved += 1
        if np.isfinite(prev) and prev - inertia <= _LLOYD_TOL * prev and not moved:
            return centres, labels, inertia, n_iter  # labels belong to these centres
        prev = inertia
        centres = _centroids(x, labels, k, centres)
    labels, dist = _assign_f32(x, centres, x2)
    return centres, labels, float(dist.sum()), n_iter


def _kmeanspp(x: np.ndarray, x2: np.ndarray, k: int, rng) -> np.ndarray:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii 2007; scikit-learn's variant with
    2 + ln k candidates per centre, keeping the one that lowers the potential most).

    float32 BLAS distances, no per-call validation: scikit-learn's ``kmeans_plusplus``
    upcasts float32 data block by block and dominated the k-means tree's run time.
    Returns the indices of the chosen points (int64, shape (k,)).
    """
    n = x.shape[0]
    trials = 2 + int(np.log(k))
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = rng.randint(n)

    x2f = x2.astype(np.float32)

    def sqdist(idx):  # (len(idx), n) squared distances, clipped at 0
        d = x[idx] @ x.T
        d *= -2.0
        d += x2f[None, :]
        d += x2f[idx][:, None]
        return np.maximum(d, 0.0, out=d)

    closest = sqdist(chosen[:1])[0].astype(np.float64)
    for c in range(1, k):
        cum = np.cumsum(closest)
        pot = cum[-1]
        if pot > 0:
            cand = np.searchsorted(cum, rng.random_sample(trials) * pot, side="right")
            cand = np.minimum(cand, n - 1)
        else:  # every point already sits on a centre: any choice is as good
            cand = rng.randint(n, size=trials)
        d = sqdist(cand).astype(np.float64)
        np.minimum(d, closest[None, :], out=d)
        b = int(np.argmin(d.sum(axis=1)))
        chosen[c] = cand[b]
        closest = d[b]
    return chosen


def _kmeans_node(x, k, max_iter, n_init, init_size, rng):
    """Best of ``n_init`` seeded k-means++ + Lloyd runs on ``x`` (float32 (n, D), n > k)."""
    x2 = np.einsum("ij,ij->i", x, x, dtype=np.float64)
    n = x.shape[0]
    best = None
    for _ in range(n_init):
        if n > init_size:
            sub = np.sort(rng.choice(n, size=init_size, replace=False))
            init = x[sub[_kmeanspp(x[sub], x2[sub], k, rng)]]
        else:
            init = x[_kmeanspp(x, x2, k, rng)]
        run = _lloyd(x, x2, init, max_iter)
        if best is None or run[2] < best[2]:
            best = run
    return best


def _share_words(k: int, sizes: np.ndarray) -> np.ndarray:
    """Split ``k`` words among cells in proportion to ``sizes``: >= 1 per non-empty cell,
    never more than a cell's points, sum exactly ``k`` (largest remainder, ties to the
    lowest cell). Needs #non-empty cells <= k <= sizes.sum()."""
    sizes = np.asarray(sizes, dtype=np.int64)
    ideal = k * sizes / sizes.sum()
    share = np.minimum(np.maximum(np.floor(ideal).astype(np.int64), (sizes > 0).astype(np.int64)),
                       sizes)
    while share.sum() < k:
        room = np.flatnonzero(share < sizes)
        pick = room[np.argsort(-(ideal[room] - share[room]), kind="stable")]
        need = k - int(share.sum())
        share[pick[:need]] += 1
    while share.sum() > k:
        over = np.flatnonzero(share > 1)
        pick = over[np.argsort(-(share[over] - ideal[over]), kind="stable")]
        extra = int(share.sum()) - k
        share[pick[:extra]] -= 1
    return share


def _fit_hierarchical(x, k, branching, max_iter, n_init, batch_size, rng):
    """k-means tree: returns (words float32 (k, D), inertia to the nearest word, max rounds)."""
    init_size = 3 * batch_size
    # levels of the tree: branching^levels >= k; the last level is a flat k-means of the
    # cell's share of words (which may exceed ``branching`` when cells are uneven)
    levels = 1
    while branching ** levels < k:
        levels += 1
    words = []
    rounds = 0
    # explicit stack, children pushed in reverse so cells are handled in label order
    stack = [(np.arange(x.shape[0]), k, 1)]
    while stack:
        idx, kn, level = stack.pop()
        pts = x if idx.shape[0] == x.shape[0] else x[idx]  # the root needs no copy
        if kn >= pts.shape[0]:
            words.append(pts[:kn])
            continue
        if kn == 1:
            words.append(pts.mean(axis=0, dtype=np.float64)[None].astype(np.float32))
            continue
        kc = kn if (level >= levels or kn <= branching) else branching
        centres, labels, _, n_iter = _kmeans_node(
            pts, kc, max_iter, n_init, max(init_size, 3 * kc), rng
        )
        rounds = max(rounds, n_iter)
        if kc == kn:
            words.append(centres)
            continue
        share = _share_words(kn, np.bincount(labels, minlength=kc))
        for c in range(kc - 1, -1, -1):
            if share[c]:
                stack.append((idx[labels == c], int(share[c]), level + 1))
    words = np.ascontiguousarray(np.concatenate(words, axis=0), dtype=np.float32)
    # inertia against the exact nearest word (a point may end nearer a word of another cell)
    labels = _euclidean_nearest(x, words)
    inertia = 0.0
    for s in range(0, x.shape[0], 65536):
        diff = x[s:s + 65536].astype(np.float64) - words[labels[s:s + 65536]]
        inertia += float(np.einsum("ij,ij->", diff, diff))
    logger.debug("k-means tree: %d words, branching %d, inertia %.6g", k, branching, inertia)
    return words, inertia, rounds


# ----------------------------------------------------------------------------- estimator
class Vocabulary(EstimatorBase):
    """Visual vocabulary of ``n_words`` words over local descriptors.

    Parameters
    ----------
    n_words : int, default 1000
        Number of words ``K``.
    metric : {"auto", "euclidean", "hamming"}, default "auto"
        ``"auto"`` picks ``"euclidean"`` for float descriptors and ``"hamming"`` for
        ``uint8`` (packed binary) descriptors.
    max_descriptors : int, default 200_000
        Training descriptors beyond this are subsampled (without replacement, seeded).
    batch_size : int, default 4096
        Mini-batch size of ``MiniBatchKMeans`` (euclidean only). ``"hierarchical"``: each
        node's k-means++ seeding uses at most ``3 * batch_size`` of its points.
    max_iter : int, default 100
        Maximum iterations (epochs for ``MiniBatchKMeans``, assign/update rounds for
        k-majority, Lloyd rounds per node for ``"hierarchical"``).
    n_init : int, default 3
        Number of seeded initialisations; the one with the lowest inertia is kept (for
        ``"hierarchical"``: at every node of the tree).
    algorithm : {"minibatch", "hierarchical"}, default "minibatch"
        Euclidean clustering. ``"minibatch"``: scikit-learn's ``MiniBatchKMeans`` over all
        ``n_words`` centres. ``"hierarchical"``: a k-means tree (Nister & Stewenius 2006):
        seeded k-means++ and Lloyd rounds into ``branching`` cells, the words shared among
        the cells in proportion to their sizes, then k-means inside each cell for its share
        (for ceil(log_branching(n_words)) levels); the words are the leaves. Each point is
        compared with about ``2 sqrt(n_words)`` centres instead of ``n_words``: 10k words
        from 1M SIFT-like descriptors took 3-5 minutes on 2 cores
        (benchmarks/bench_training.py). Flat k-means reaches a lower distortion when it
        converges; ``MiniBatchKMeans`` with the default batch size does not at 10k words
        (a batch smaller than ``n_words``), where the tree was both much faster and lower
        in distortion. Quantisation is the exact nearest word either way. Binary
        descriptors always use k-majority.
    branching : int or None, default None
        Branching factor of ``"hierarchical"`` (>= 2); ``None`` = ceil(sqrt(n_words)), i.e.
        two levels.
    random_state : int, RandomState or None, default None
        Seed for subsampling and initialisation; the same seed and data give the same
        words.
    assignment : {"hard", "multiple"}, default "hard"
        How :meth:`transform` / :meth:`transform_words` turn descriptors into words:
        ``"hard"`` sets each descriptor's nearest word; ``"multiple"`` its
        ``assignment_k`` nearest (:mod:`fabplace.assignment`). :meth:`quantize` is always
        the nearest word.
    assignment_k : int, default 2
        Words per descriptor under ``"multiple"`` (1 to 16; 1 is the same as ``"hard"``).
    assignment_ratio : float or None, default None
        ``"multiple"`` only: the j-th nearest word is set only when ``d_j <= ratio * d_1``
        (Euclidean or Hamming distance; >= 1). None sets all ``assignment_k``.

    Attributes
    ----------
    words_ : ndarray, shape (n_words_, descriptor_size_)
        float32 centres (euclidean) or uint8 packed-bit centres (hamming).
    n_words_ : int
        ``K``.
    metric_ : str
        Resolved metric, ``"euclidean"`` or ``"hamming"``.
    descriptor_size_ : int
        ``D`` (bytes for binary descriptors).
    inertia_ : float
        Sum of squared Euclidean (or of Hamming) distances of the training sample to its
        nearest word.
    n_iter_ : int
        Iterations run by the selected initialisation.
    n_training_descriptors_ : int
        Descriptors actually clustered (after subsampling).

    Notes
    -----
    Binary clustering is k-majority (k-means++ seeding with squared Hamming weights,
    Hamming assignment, bitwise-majority update, ties keep the old bit, empty clusters
    re-seeded from the farthest points) running in numba kernels.
    """

    def __init__(
        self,
        n_words: int = 1000,
        *,
        metric: str = "auto",
        max_descriptors: int = 200_000,
        batch_size: int = 4096,
        max_iter: int = 100,
        n_init: int = 3,
        algorithm: str = "minibatch",
        branching: int | None = None,
        random_state=None,
        assignment: str = "hard",
        assignment_k: int = 2,
        assignment_ratio: float | None = None,
    ):
        self.n_words = n_words
        self.metric = metric
        self.max_descriptors = max_descriptors
        self.batch_size = batch_size
        self.max_iter = max_iter
        self.n_init = n_init
        self.algorithm = algorithm
        self.branching = branching
        self.random_state = random_state
        self.assignment = assignment
        self.assignment_k = assignment_k
        self.assignment_ratio = assignment_ratio

    # ------------------------------------------------------------------ fitting
    def fit(self, descriptors, y=None) -> "Vocabulary":
        """Cluster training descriptors into words.

        Parameters
        ----------
        descriptors : ndarray of shape (N, D), or list of such arrays
            One array, or one array per image (concatenated; items may also be
            :class:`fabplace.features.Features`). Float for euclidean, uint8 for hamming.
        y : ignored

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Fewer descriptors than ``n_words``, NaN/inf values, inconsistent ``D``,
            bad parameters.
        TypeError
            A dtype that does not fit the metric.
        """
        k = check_int("n_words", self.n_words, 1)
        max_desc = check_int("max_descriptors", self.max_descriptors, 1)
        batch_size = check_int("batch_size", self.batch_size, 1)
        max_iter = check_int("max_iter", self.max_iter, 1)
        n_init = check_int("n_init", self.n_init, 1)
        check_choice("metric", self.metric, _METRICS)
        check_choice("algorithm", self.algorithm, ALGORITHMS)
        branching = None
        if self.branching is not None:
            branching = check_int("branching", self.branching, 2)
        if max_desc < k:
            raise ValueError(
                f"max_descriptors ({max_desc}) must be >= n_words ({k}): cannot fit more "
                "words than training descriptors"
            )
        rng = check_random_state(self.random_state)
        _ = self.assignment_rule  # bad assignment settings fail before the (long) clustering

        arrays = self._training_arrays(descriptors)
        dtype = arrays[0].dtype
        metric = _metric_for_dtype(dtype) if self.metric == "auto" else self.metric
        _check_dtype_for_metric(dtype, metric)
        if metric == "hamming" and self.algorithm != "minibatch":
            raise ValueError(
                f"algorithm={self.algorithm!r} is for the euclidean metric; binary "
                "descriptors are clustered by k-majority (leave algorithm='minibatch')"
            )
        d = arrays[0].shape[1]
        n_total = sum(a.shape[0] for a in arrays)
        if n_total < k:
            raise ValueError(
                f"got {n_total} training descriptors but n_words={k}; need at least as "
                "many descriptors as words (lower n_words or add images)"
            )
        x = self._gather(arrays, n_total, max_desc, rng, metric)
        _check_finite(x, "training descriptors")
        logger.info(
            "fitting %d-word %s vocabulary on %d of %d descriptors (D=%d)",
            k, metric, x.shape[0], n_total, d,
        )
        if metric == "euclidean" and self.algorithm == "minibatch":
            import sklearn.cluster  # noqa: F401  (its OpenMP pool must be loaded to be limited)
        elif metric == "hamming":
            from ._kernels import hamming  # noqa: F401  (the same for numba's pool)
        # BLAS / OpenMP / numba threads only on free CPUs: on a loaded machine helper threads
        # stall every one of the thousands of small calls here (fabplace.threads)
        with limit_threads():
            if metric == "euclidean" and self.algorithm == "hierarchical":
                if branching is None:
                    branching = max(2, int(np.ceil(np.sqrt(k))))
                words, inertia, n_iter = _fit_hierarchical(
                    x, k, branching, max_iter, n_init, batch_size, rng
                )
            elif metric == "euclidean":
                words, inertia, n_iter = self._fit_kmeans(x, k, batch_size, max_iter, n_init, rng)
            else:
                words, inertia, n_iter = self._fit_kmajority(x, k, max_iter, n_init, rng)

        self.words_ = words
        self.n_words_ = int(k)
        self.metric_ = metric
        self.descriptor_size_ = int(d)
        self.inertia_ = float(inertia)
        self.n_iter_ = int(n_iter)
        self.n_training_descriptors_ = int(x.shape[0])
        return self

    @staticmethod
    def _training_arrays(descriptors) -> list[np.ndarray]:
        if isinstance(descriptors, np.ndarray) or hasattr(descriptors, "descriptors"):
            items = [descriptors]
        elif isinstance(descriptors, (list, tuple)) or isinstance(descriptors, Iterable):
            items = list(descriptors)
        else:
            raise TypeError(
                "descriptors must be an (N, D) array or a list of them; "
                f"got {type(descriptors).__name__}"
            )
        arrays = [_descriptor_array(a) for a in items]
        if not arrays:
            raise ValueError("no training descriptors: got an empty list")
        for i, a in enumerate(arrays):
            if a.ndim != 2:
                raise ValueError(f"descriptor array {i} must have shape (N, D); got {a.shape}")
            if a.dtype == object or a.dtype.kind not in "fu" or a.dtype == np.bool_:
                raise TypeError(
                    f"descriptor array {i} has dtype {a.dtype}; "
                    "expected float (SIFT) or uint8 (ORB)"
                )
        d = arrays[0].shape[1]
        bad = [i for i, a in enumerate(arrays) if a.shape[1] != d]
        if bad:
            raise ValueError(
                f"descriptor arrays disagree on D: array 0 has {d} columns, array {bad[0]} "
                f"has {arrays[bad[0]].shape[1]}"
            )
        kinds = {("u8" if a.dtype == np.uint8 else a.dtype.kind) for a in arrays}
        if len(kinds) > 1:
            raise TypeError("descriptor arrays mix dtypes; use all float or all uint8")
        return arrays

    @staticmethod
    def _gather(arrays, n_total, max_desc, rng, metric) -> np.ndarray:
        # Subsample by global index without concatenating everything first (memory).
        out_dtype = np.float32 if metric == "euclidean" else np.uint8
        if n_total > max_desc:
            idx = np.sort(rng.choice(n_total, size=max_desc, replace=False))
        else:
            idx = None
        parts = []
        start = 0
        for a in arrays:
            stop = start + a.shape[0]
            if idx is None:
                parts.append(a)
            else:
                lo, hi = np.searchsorted(idx, [start, stop])
                if hi > lo:
                    parts.append(a[idx[lo:hi] - start])
            start = stop
        x = np.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]
        if metric == "euclidean":
            _check_finite(x, "training descriptors")  # before float32 could hide NaN/overflow
        return np.ascontiguousarray(x, dtype=out_dtype)

    @staticmethod
    def _fit_kmeans(x, k, batch_size, max_iter, n_init, rng):
        from sklearn.cluster import MiniBatchKMeans

        seed = int(rng.randint(np.iinfo(np.int32).max))
        km = MiniBatchKMeans(
            n_clusters=k,
            init="k-means++",
            max_iter=max_iter,
            batch_size=batch_size,
            n_init=n_init,
            random_state=seed,
        )
        km.fit(x)
        words = np.ascontiguousarray(km.cluster_centers_, dtype=np.float32)
        return words, float(km.inertia_), int(km.n_iter_)

    @staticmethod
    def _fit_kmajority(x, k, max_iter, n_init, rng):
        from ._kernels import hamming as _hk

        x64 = _pack_words(x)
        n = x64.shape[0]
        best = None
        for run in range(n_init):
            first = int(rng.randint(n))
            uniforms = rng.random_sample(k)
            init_idx = _hk._kmeanspp_hamming(x64, k, first, uniforms)
            centres, _, inertia, n_iter = _k_majority(x64, x64[init_idx], max_iter)
            logger.debug("k-majority init %d: inertia %d after %d rounds", run, inertia, n_iter)
            if best is None or inertia < best[1]:
                best = (centres, inertia, n_iter)
        centres, inertia, n_iter = best
        words = _unpack_words(centres, x.shape[1])
        n_distinct = np.unique(words, axis=0).shape[0]
        if n_distinct < k:
            logger.warning(
                "only %d distinct words out of %d: the training descriptors have too few "
                "distinct values", n_distinct, k,
            )
        return words, float(inertia), n_iter

    # ------------------------------------------------------------------ using
    def __sklearn_is_fitted__(self) -> bool:
        return hasattr(self, "words_")

    def _check_fitted(self) -> None:
        if not hasattr(self, "words_"):
            raise NotFittedError(
                "This Vocabulary instance is not fitted yet. Call 'fit' with training "
                "descriptors or use Vocabulary.load(path) before quantising."
            )

    def _validate(self, descriptors) -> np.ndarray:
        x = _descriptor_array(descriptors)
        if x.dtype == object:
            raise TypeError("descriptors have dtype object; pass a numeric (N, D) array")
        if x.ndim == 1 and x.size == 0:
            x = x.reshape(0, self.descriptor_size_)
        if x.ndim != 2:
            raise ValueError(
                f"descriptors must have shape (N, D); got {x.shape} "
                "(for one descriptor use x[None, :])"
            )
        if x.shape[1] != self.descriptor_size_ and not (x.shape[0] == 0 and x.shape[1] == 0):
            raise ValueError(
                f"vocabulary has D={self.descriptor_size_} but descriptors have "
                f"{x.shape[1]} columns (was it trained on another descriptor type?)"
            )
        if x.shape[0] == 0:
            return x.reshape(0, self.descriptor_size_)
        _check_dtype_for_metric(x.dtype, self.metric_)
        _check_finite(x, "descriptors")
        return x

    def quantize(self, descriptors) -> np.ndarray:
        """Exact nearest word of every descriptor.

        Parameters
        ----------
        descriptors : ndarray, shape (N, D)
            Float for a euclidean vocabulary, uint8 for a hamming one (or a
            :class:`~fabplace.features.Features`). ``N`` may be 0.

        Returns
        -------
        ndarray of int64, shape (N,)
            Word index in ``[0, n_words_)``; among equidistant words the lowest index.

        Raises
        ------
        NotFittedError
            Before ``fit`` / ``load``.
        ValueError
            Wrong ``D`` or NaN/inf values.
        TypeError
            A dtype that does not fit the metric.
        """
        self._check_fitted()
        return self._nearest(self._validate(descriptors))

    def _nearest(self, x: np.ndarray) -> np.ndarray:
        """:meth:`quantize` of already validated descriptors."""
        if x.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        if self.metric_ == "hamming":
            labels, _ = _hamming_nearest(_pack_words(np.ascontiguousarray(x)), self._packed_words())
            return labels
        return _euclidean_nearest(x, self.words_)

    @property
    def assignment_rule(self) -> AssignmentRule:
        """The validated ``assignment`` / ``assignment_k`` / ``assignment_ratio`` settings.

        Raises
        ------
        ValueError, TypeError
            An unknown assignment or a ``k`` / ``ratio`` out of range.
        """
        return AssignmentRule(self.assignment, self.assignment_k, self.assignment_ratio)

    def assign(self, descriptors) -> np.ndarray:
        """The words each descriptor sets under the assignment rule.

        Parameters
        ----------
        descriptors : ndarray, shape (N, D)

        Returns
        -------
        ndarray of int64, shape (N, k)
            ``k = 1`` for hard assignment (the column is :meth:`quantize`), else
            ``assignment_k``: word ids nearest first (ties to the lower id), ``-1`` where
            the ratio rule left a word out.
        """
        self._check_fitted()
        rule = self.assignment_rule
        x = self._validate(descriptors)
        if rule.is_hard:
            return self._nearest(x)[:, None]
        return k_nearest_words(x, self.words_, self.metric_, rule.k, rule.ratio)

    def _packed_words(self) -> np.ndarray:
        cache = self.__dict__.get("_packed_cache")
        if cache is None or cache[0] is not self.words_:
            cache = (self.words_, _pack_words(self.words_))
            self.__dict__["_packed_cache"] = cache
        return cache[1]

    def __getstate__(self):
        state = super().__getstate__()
        state = dict(state)
        state.pop("_packed_cache", None)  # derived from words_; rebuilt on demand
        return state

    def transform_words(self, descriptors) -> np.ndarray:
        """Words seen in one image.

        Parameters
        ----------
        descriptors : ndarray, shape (N, D)

        Returns
        -------
        ndarray of int64, shape (n_seen,)
            Sorted, unique word indices (empty if ``N == 0``): every word a descriptor
            sets under the assignment rule (:meth:`assign`).
        """
        return words_of_assignment(self.assign(descriptors))

    def transform(self, descriptors_per_image) -> np.ndarray:
        """Binary bag-of-words observation of each image.

        Parameters
        ----------
        descriptors_per_image : sequence of ndarray, each (N_i, D)
            One descriptor array (or :class:`~fabplace.features.Features`) per image;
            a 3-D array (n_images, N, D) also works. ``N_i`` may be 0.

        Returns
        -------
        ndarray of uint8, shape (n_images, n_words_)
            ``1`` where at least one of the image's descriptors sets that word (its nearest
            word; under ``assignment="multiple"`` also the next ones, see :meth:`assign`).
        """
        self._check_fitted()
        _ = self.assignment_rule  # validated before any work
        if isinstance(descriptors_per_image, np.ndarray) and descriptors_per_image.ndim == 2:
            raise TypeError(
                "transform expects one descriptor array per image (a list); for a single "
                "image use transform([descriptors]) or transform_words(descriptors)"
            )
        items = [self._validate(a) for a in descriptors_per_image]
        out = np.zeros((len(items), self.n_words_), dtype=np.uint8)
        sizes = np.array([a.shape[0] for a in items], dtype=np.int64)
        if sizes.sum() == 0:
            return out
        nonempty = [a for a in items if a.shape[0]]
        # One quantisation call over all images amortises BLAS / kernel overhead.
        if self.metric_ == "hamming":
            from ._kernels import hamming  # noqa: F401  (numba's pool, limited below)
        with limit_threads():
            labels = self.assign(np.concatenate(nonempty, axis=0))  # (N, k)
        rows = np.repeat(np.arange(len(items)), sizes * labels.shape[1])
        labels = labels.ravel()
        keep = labels >= 0  # -1: left out by the ratio rule
        out[rows[keep], labels[keep]] = 1
        return out

    # ------------------------------------------------------------------ persistence
    def _json_params(self) -> dict[str, Any]:
        params = self.get_params()
        # an RNG object is not JSON and is dropped silently: the words are what matter
        params["random_state"] = jsonable_random_state(params.get("random_state"), warn=False)
        return params

    def save(self, path: str | os.PathLike) -> Path:
        """Save the words (only) to an ``.npz`` file with a JSON header.

        Parameters
        ----------
        path : path-like
            ``.npz`` is appended if missing.

        Returns
        -------
        Path
            The file written (atomically).
        """
        self._check_fitted()
        params = {
            "metric": self.metric_,
            "descriptor_size": self.descriptor_size_,
            "n_words": self.n_words_,
            "descriptor_dtype": str(self.words_.dtype),
            "inertia": getattr(self, "inertia_", None),
            "n_iter": getattr(self, "n_iter_", None),
            "n_training_descriptors": getattr(self, "n_training_descriptors_", None),
            "estimator_params": self._json_params(),
        }
        return _io.save_npz(
            path, FORMAT_KIND, {"words": self.words_}, format_version=FORMAT_VERSION, params=params
        )

    @classmethod
    def from_words(cls, words, *, metric: str | None = None,
                   assignment: AssignmentRule | None = None) -> "Vocabulary":
        """A fitted vocabulary from its word centres (e.g. stored inside another model file).

        Parameters
        ----------
        words : ndarray of shape (n_words, D)
            float32 centres (euclidean) or packed uint8 bit centres (hamming).
        metric : {"euclidean", "hamming"}, optional
            Defaults to the one implied by the dtype.
        assignment : AssignmentRule, optional
            How descriptors set words (default: hard assignment).
        """
        words = np.asarray(words)
        if words.ndim != 2 or words.shape[0] < 1 or words.shape[1] < 1:
            raise ValueError(f"words must be a non-empty 2-D array, got shape {words.shape}")
        if metric is None:
            metric = _metric_for_dtype(words.dtype)
        if metric not in ("euclidean", "hamming"):
            raise ValueError(f"metric must be 'euclidean' or 'hamming', got {metric!r}")
        words = words.astype(np.uint8 if metric == "hamming" else np.float32, copy=False)
        if words.dtype.kind == "f" and not np.isfinite(words).all():
            raise ValueError("words contain NaN or infinite values")
        rule = AssignmentRule() if assignment is None else assignment
        voc = cls(int(words.shape[0]), metric=metric, assignment=rule.assignment,
                  assignment_k=rule.k, assignment_ratio=rule.ratio)
        voc.words_ = np.ascontiguousarray(words)
        voc.n_words_ = int(words.shape[0])
        voc.metric_ = metric
        voc.descriptor_size_ = int(words.shape[1])
        return voc

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Vocabulary":
        """Load a vocabulary written by :meth:`save`.

        Parameters
        ----------
        path : path-like

        Returns
        -------
        Vocabulary
            Fitted; :meth:`quantize` gives the same words as before saving.

        Raises
        ------
        FormatError
            Missing, truncated, corrupt, wrong-kind or inconsistent file.
        """
        arrays, header = _io.load_npz(
            path, FORMAT_KIND, max_version=FORMAT_VERSION, required=("words",)
        )
        p = _io.HeaderParams(header["params"], path)
        words = arrays["words"]
        metric = p.choice("metric", ("euclidean", "hamming"))
        if words.ndim != 2 or words.shape[0] < 1 or words.shape[1] < 1:
            raise FormatError(f"{path}: words array has invalid shape {words.shape}")
        expected_dtype = np.uint8 if metric == "hamming" else np.float32
        if words.dtype != expected_dtype:
            raise FormatError(
                f"{path}: {metric} vocabulary words must be {np.dtype(expected_dtype)}; "
                f"got {words.dtype}"
            )
        n_words = p.integer("n_words", low=1)
        size = p.integer("descriptor_size", low=1)
        if (n_words, size) != words.shape:
            raise FormatError(
                f"{path}: header says {n_words} words of size {size} "
                f"but the words array has shape {words.shape}"
            )
        if words.dtype.kind == "f" and not np.isfinite(words).all():
            raise FormatError(f"{path}: words contain NaN or infinite values")
        est = _saved_estimator_params(p.section("estimator_params", default={}),
                                      set(cls._get_param_names()))
        est.setdefault("n_words", words.shape[0])
        est.setdefault("metric", metric)
        voc = cls(**est)
        voc.words_ = np.ascontiguousarray(words)
        voc.n_words_ = int(words.shape[0])
        voc.metric_ = metric
        voc.descriptor_size_ = int(words.shape[1])
        inertia = p.real("inertia", low=0.0, default=None, none_ok=True)
        n_iter = p.integer("n_iter", low=0, default=None, none_ok=True)
        n_train = p.integer("n_training_descriptors", low=0, default=None, none_ok=True)
        for attr, value in (("inertia_", inertia), ("n_iter_", n_iter),
                            ("n_training_descriptors_", n_train)):
            if value is not None:
                setattr(voc, attr, value)
        return voc


def _saved_estimator_params(p, valid: set) -> dict:
    """The constructor parameters stored with a vocabulary, checked as ``fit`` would.

    Unknown names are dropped (older or newer files); a known one with a value ``fit``
    would refuse is a FormatError naming the file, so a refit of a loaded vocabulary
    cannot fail on a damaged header.
    """
    est = {}
    for key in ("n_words", "max_descriptors", "batch_size", "max_iter", "n_init"):
        if key in p:
            est[key] = p.integer(key, low=1)
    if "metric" in p:
        est["metric"] = p.choice("metric", _METRICS)
    if "algorithm" in p:
        est["algorithm"] = p.choice("algorithm", ALGORITHMS)
    if "branching" in p:
        est["branching"] = p.integer("branching", low=2, none_ok=True)
    # files written before multiple assignment existed lack these: hard assignment
    if "assignment" in p:
        est["assignment"] = p.choice("assignment", ASSIGNMENTS)
    if "assignment_k" in p:
        est["assignment_k"] = p.integer("assignment_k", low=1, high=MAX_K)
    if "assignment_ratio" in p:
        est["assignment_ratio"] = p.real("assignment_ratio", low=1.0, none_ok=True)
    if "random_state" in p:  # what numpy's RandomState accepts as a seed
        est["random_state"] = p.integer("random_state", low=0, high=2**32 - 1, none_ok=True)
    return {k: v for k, v in est.items() if k in valid}


def _euclidean_nearest(x: np.ndarray, words: np.ndarray) -> np.ndarray:
    """Exact nearest row of ``words`` (squared Euclidean, ties -> lowest index).

    Ranks words by h = |b|^2 / 2 - a.b with one float32 BLAS product per chunk (twice the
    float64 throughput, half the memory traffic), then recomputes exactly, from the float64
    differences, every row whose best and runner-up are closer than a rigorous bound on the
    float32 rounding error, so the result is exactly a brute-force float64 ``argmin``.
    Inputs too large for float32 go through :func:`_euclidean_nearest_f64`.
    """
    n, d = x.shape
    out = np.empty(n, dtype=np.int64)
    if n == 0:
        return out
    w64 = np.asarray(words, dtype=np.float64)
    k = w64.shape[0]
    xmax_abs = float(np.abs(x).max()) if x.size else 0.0
    if max(float(np.abs(w64).max()), xmax_abs) > _F32_SAFE_MAX:
        return _euclidean_nearest_f64(x, w64)
    w2h64 = 0.5 * np.einsum("ij,ij->i", w64, w64)
    w2h = w2h64.astype(np.float32)
    wneg = (-w64).astype(np.float32)
    wnorm_max = float(np.sqrt(2.0 * w2h64.max()))
    w2h_max = float(w2h64.max())
    u32 = float(np.finfo(np.float32).eps) / 2.0  # unit roundoff
    gamma = (d + 1) * u32 / (1.0 - (d + 1) * u32)
    chunk = max(1, _CHUNK_ELEMENTS_F32 // max(k, 1))
    for start in range(0, n, chunk):
        a = x[start:start + chunk]
        m = a.shape[0]
        rows = np.arange(m)
        h = np.asarray(a, dtype=np.float32) @ wneg.T  # (m, K)
        h += w2h
        best = np.argmin(h, axis=1)
        hmin = h[rows, best]
        h[rows, best] = np.inf
        runner_up = h.min(axis=1) if k > 1 else np.full(m, np.inf, dtype=np.float32)
        h[rows, best] = hmin
        anorm = np.sqrt(np.einsum("ij,ij->i", a, a, dtype=np.float64))
        # |h_computed - h| <= gamma_D |a| |b| (the float32 dot product, any summation order)
        #   + 2 u |a| |b| (rounding a and b to float32) + u |b|^2 / 2 (rounding the bias)
        #   + u |h| (the sum's rounding), plus an underflow term; the float64 reference
        # itself is off by up to ~D 2^-53 (|a|^2 + |b|^2), added too.
        ab = anorm * wnorm_max
        err = (gamma + 3.0 * u32) * (ab + w2h_max) + u32 * (ab + w2h_max)
        err += (d + 2) * 2.3e-16 * (anorm * anorm + 2.0 * w2h_max)
        err += _F32_TINY * (d + 1) * (1.0 + wnorm_max)
        tol = 4.0 * err  # twice the bound for each of the two compared values
        hmin64 = hmin.astype(np.float64)
        for r in np.flatnonzero(runner_up.astype(np.float64) - hmin64 <= tol):
            cand = np.flatnonzero(h[r].astype(np.float64) <= hmin64[r] + tol[r])  # ascending
            diff = np.asarray(a[r], dtype=np.float64)[None, :] - w64[cand]
            exact = np.sum(diff * diff, axis=1)
            best[r] = cand[int(np.argmin(exact))]
        out[start:start + m] = best
    return out


def _euclidean_nearest_f64(x: np.ndarray, words: np.ndarray) -> np.ndarray:
    """Float64 version of :func:`_euclidean_nearest` for values too large for float32.

    Uses ``|a|^2 - 2 a.b + |b|^2`` in float64 (one BLAS product per chunk), then
    recomputes rows whose best and runner-up are within rounding error directly from
    the differences, so near-ties resolve exactly like a brute-force ``argmin``.
    """
    w = np.asarray(words, dtype=np.float64)
    w2 = np.einsum("ij,ij->i", w, w)
    k = w.shape[0]
    n = x.shape[0]
    out = np.empty(n, dtype=np.int64)
    chunk = max(1, _CHUNK_ELEMENTS // max(k, 1))
    w2max = float(w2.max())
    for start in range(0, n, chunk):
        a = np.asarray(x[start:start + chunk], dtype=np.float64)
        a2 = np.einsum("ij,ij->i", a, a)
        dist = a @ w.T
        dist *= -2.0
        dist += a2[:, None]
        dist += w2[None, :]
        best = np.argmin(dist, axis=1)
        dmin = dist[np.arange(a.shape[0]), best]
        # Rounding error of the expansion is a few ulps of |a|^2 + |b|^2.
        tol = 1e-10 * (a2 + w2max) + 1e-300
        close = (dist <= (dmin + tol)[:, None]).sum(axis=1) > 1
        for r in np.flatnonzero(close):
            cand = np.flatnonzero(dist[r] <= dmin[r] + tol[r])  # ascending indices
            diff = a[r][None, :] - w[cand]
            exact = np.sum(diff * diff, axis=1)
            best[r] = cand[int(np.argmin(exact))]
        out[start:start + a.shape[0]] = best
    return out
