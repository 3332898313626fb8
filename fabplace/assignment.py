"""Multiple assignment of local descriptors to visual words (Jégou et al. 2010).

Hard assignment gives each descriptor its one nearest word, so a descriptor that falls near
the border between two cells sets one bit in one image and the neighbouring bit in another
image of the same place. Multiple assignment also sets the next nearest words: each
descriptor goes to its ``k`` nearest words, optionally only to those within a distance ratio
of the nearest one (``d_j <= ratio * d_1``, Euclidean distance for float descriptors,
Hamming distance for packed binary ones).

The search is exact, like :meth:`fabplace.vocabulary.Vocabulary.quantize`: the words are
ranked by exact distance (squared Euclidean in float64 from the differences, or integer
Hamming), ties to the lower word index, so ``k = 1`` gives exactly the hard assignment.

The settings live in :class:`AssignmentRule`; :class:`~fabplace.vocabulary.Vocabulary` holds one
and applies it in ``transform`` / ``transform_words``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validation import check_choice, check_float, check_int

__all__ = ["ASSIGNMENTS", "MAX_K", "AssignmentRule", "k_nearest_words", "words_of_assignment",
           "rule_from_config"]

#: ``"hard"``: the nearest word only; ``"multiple"``: the ``k`` nearest (within the ratio).
ASSIGNMENTS = ("hard", "multiple")
#: Largest ``k`` accepted: beyond a few words a descriptor's bits stop being specific.
MAX_K = 16
# (rows x words) elements of one chunk of the distance search (8 MB in float32 / 16 in int64)
_CHUNK_ELEMENTS = 1 << 21
# Above this magnitude float32 products could overflow: rank in float64 instead.
_F32_SAFE_MAX = 1e15


@dataclass(frozen=True)
class AssignmentRule:
    """How descriptors are assigned to words.

    Parameters
    ----------
    assignment : {"hard", "multiple"}, default "hard"
    k : int, default 2
        Words per descriptor for ``"multiple"`` (1 <= k <= 16; ignored for ``"hard"``).
    ratio : float or None, default None
        ``"multiple"`` only: keep the j-th nearest word only when ``d_j <= ratio * d_1``
        (``ratio >= 1``); None keeps all ``k``.

    Raises
    ------
    ValueError, TypeError
        An unknown assignment, ``k`` out of range or not an integer, ``ratio`` below 1 or
        not finite.
    """

    assignment: str = "hard"
    k: int = 2
    ratio: float | None = None

    def __post_init__(self):
        check_choice("assignment", self.assignment, ASSIGNMENTS)
        object.__setattr__(self, "k", check_int("assignment k", self.k, 1, MAX_K))
        if self.ratio is not None:
            object.__setattr__(self, "ratio", check_float("assignment ratio", self.ratio, 1.0))

    @property
    def is_hard(self) -> bool:
        """True when each descriptor sets only its nearest word."""
        return self.assignment == "hard" or self.k == 1

    def to_dict(self) -> dict:
        """JSON form (the header of a saved vocabulary or encoder)."""
        return {"assignment": self.assignment, "k": self.k, "ratio": self.ratio}

    @classmethod
    def from_dict(cls, d) -> "AssignmentRule":
        """Inverse of :meth:`to_dict`; a missing entry (older files) means hard assignment."""
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise TypeError(f"assignment settings must be a mapping, got {type(d).__name__}")
        unknown = set(d) - {"assignment", "k", "ratio"}
        if unknown:
            raise ValueError(f"unknown assignment settings {sorted(unknown)}")
        return cls(d.get("assignment", "hard"), d.get("k", 2), d.get("ratio"))

    def describe(self) -> str:
        """One line, e.g. ``multiple (k=2, ratio 1.2)``."""
        if self.assignment == "hard":
            return "hard"
        return f"multiple (k={self.k}" + (f", ratio {self.ratio:g})" if self.ratio is not None else ")")



def _pack_bits(x: np.ndarray) -> np.ndarray:
    """uint8 (N, B) packed bits -> uint64 (N, ceil(B/8)) rows (zero padding keeps distances)."""
    n, b = x.shape
    buf = np.zeros((n, ((b + 7) // 8) * 8), dtype=np.uint8)
    buf[:, :b] = x
    return buf.view(np.uint64)


def _smallest_k(d: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest entries of each row, ascending, ties to the lower column.

    ``k`` rounds of ``argmin`` (which returns the first minimum) on a copy: for the small ``k``
    of multiple assignment this is cheaper than a full sort and keeps the tie rule exact.

    Parameters
    ----------
    d : ndarray, shape (m, K)
    k : int, 1 <= k <= K

    Returns
    -------
    cols : ndarray of int64, shape (m, k)
    vals : ndarray, shape (m, k), dtype of ``d``
    """
    work = np.array(d, copy=True)
    m = work.shape[0]
    rows = np.arange(m)
    big = np.inf if work.dtype.kind == "f" else np.iinfo(work.dtype).max
    cols = np.empty((m, k), dtype=np.int64)
    vals = np.empty((m, k), dtype=work.dtype)
    for j in range(k):
        c = np.argmin(work, axis=1)
        cols[:, j] = c
        vals[:, j] = work[rows, c]
        work[rows, c] = big
    return cols, vals


def _hamming_k_nearest(x: np.ndarray, words: np.ndarray, k: int):
    from ._kernels import hamming as _hk  # numba only when binary descriptors are quantised

    x64 = _pack_bits(np.ascontiguousarray(x))
    c64 = _pack_bits(np.ascontiguousarray(words))
    n, n_words = x64.shape[0], c64.shape[0]
    labels = np.empty((n, k), dtype=np.int64)
    dists = np.empty((n, k), dtype=np.float64)
    chunk = max(1, _CHUNK_ELEMENTS // n_words)
    for s in range(0, n, chunk):
        block = x64[s:s + chunk]
        d = np.empty((block.shape[0], n_words), dtype=np.int64)
        _hk._hamming_distances(block, c64, d)  # exact integer distances
        cols, vals = _smallest_k(d, k)
        labels[s:s + chunk] = cols
        dists[s:s + chunk] = vals
    return labels, dists


def _euclidean_k_nearest(x: np.ndarray, words: np.ndarray, k: int):
    """Exact k nearest words by squared Euclidean distance (float64 from the differences).

    Words are ranked first by ``h = |b|^2 / 2 - a.b`` from one BLAS product per chunk; every
    word whose ``h`` is within a rounding tolerance of the k-th smallest is a candidate (this
    contains the true k nearest: see the note in the body), and only the candidates' distances
    are computed exactly, from the float64 differences, as a brute-force search would.
    """
    n, dim = x.shape
    w64 = np.asarray(words, dtype=np.float64)
    n_words = w64.shape[0]
    w2h64 = 0.5 * np.einsum("ij,ij->i", w64, w64)
    big = max(float(np.abs(w64).max()), float(np.abs(x).max()) if x.size else 0.0)
    f32 = big <= _F32_SAFE_MAX
    work_dtype = np.float32 if f32 else np.float64
    wneg = (-w64).astype(work_dtype)
    w2h = w2h64.astype(work_dtype)
    # Rounding bound of h per row, generous (x16 the float32 or float64 unit roundoff times
    # the dot product's length and magnitudes). If e bounds |h_computed - h| for every word,
    # the true k-th smallest h is <= the computed k-th smallest + e, so each of the true k
    # nearest words has a computed h <= computed k-th smallest + 2e: the candidates below.
    unit = float(np.finfo(work_dtype).eps)
    wnorm_max = float(np.sqrt(2.0 * w2h64.max()))
    labels = np.empty((n, k), dtype=np.int64)
    dists = np.empty((n, k), dtype=np.float64)
    chunk = max(1, _CHUNK_ELEMENTS // n_words)
    for s in range(0, n, chunk):
        a64 = np.asarray(x[s:s + chunk], dtype=np.float64)
        m = a64.shape[0]
        h = a64.astype(work_dtype) @ wneg.T
        h += w2h
        anorm = np.sqrt(np.einsum("ij,ij->i", a64, a64))
        err = 16.0 * (dim + 2) * unit * (anorm * wnorm_max + float(w2h64.max()) + anorm * anorm)
        err += 1e-30  # underflowed products
        # the k + 1 smallest: when the (k+1)-th is beyond the tolerance (nearly every row),
        # the candidates are exactly the k found, and the (m, K) matrix is not scanned again
        kk = min(k + 1, n_words)
        cols, hk = _smallest_k(h, kk)
        thr = hk[:, k - 1].astype(np.float64) + 2.0 * err
        wide = np.flatnonzero(hk[:, kk - 1].astype(np.float64) <= thr) if kk > k else np.zeros(0, np.int64)
        width = k
        if wide.size:
            cand = h[wide].astype(np.float64) <= thr[wide, None]
            width = int(cand.sum(axis=1).max())
        # candidates of every row in a padded (m, width) table: usually width == k
        idx = np.zeros((m, width), dtype=np.int64)
        idx[:, :k] = cols[:, :k]
        valid = np.zeros((m, width), dtype=bool)
        valid[:, :k] = True
        if wide.size:
            r, c = np.nonzero(cand)  # row-major: columns ascending within a row
            n_cand = np.bincount(r, minlength=wide.size)
            starts = np.concatenate(([0], np.cumsum(n_cand)[:-1]))
            pos = np.arange(r.shape[0]) - starts[r]
            idx[wide] = 0
            valid[wide] = False
            idx[wide[r], pos] = c
            valid[wide[r], pos] = True
        exact = np.empty((m, width), dtype=np.float64)
        for j in range(width):  # one (m, D) difference block at a time: memory stays (m, D)
            diff = a64 - w64[idx[:, j]]
            exact[:, j] = np.sum(diff * diff, axis=1)
        exact[~valid] = np.inf
        # sort candidates by (exact distance, word index): lexsort's last key is the primary
        tie_idx = np.where(valid, idx, n_words)
        pos = np.lexsort((tie_idx, exact), axis=1)[:, :k]
        labels[s:s + m] = np.take_along_axis(tie_idx, pos, axis=1)
        dists[s:s + m] = np.take_along_axis(exact, pos, axis=1)
    return labels, dists


def k_nearest_words(descriptors: np.ndarray, words: np.ndarray, metric: str, k: int,
                    ratio: float | None = None) -> np.ndarray:
    """The ``k`` nearest words of every descriptor, exact, nearest first.

    Parameters
    ----------
    descriptors : ndarray, shape (N, D)
        float (``metric="euclidean"``) or uint8 packed bits (``"hamming"``), already
        validated (finite, right ``D``).
    words : ndarray, shape (K, D)
        The vocabulary's words, same dtype family.
    metric : {"euclidean", "hamming"}
    k : int
        1 <= k <= K.
    ratio : float or None
        Drop the j-th word (j >= 2) unless ``d_j <= ratio * d_1``; for the euclidean metric
        the test is made on squared distances, ``d2_j <= ratio**2 * d2_1``.

    Returns
    -------
    ndarray of int64, shape (N, k)
        Word indices ordered by (distance, index); ``-1`` where the ratio rule dropped a
        word. Column 0 is exactly :meth:`~fabplace.vocabulary.Vocabulary.quantize`.

    Raises
    ------
    ValueError
        ``k`` outside ``[1, K]``, ``ratio < 1``, or an unknown metric.
    """
    check_choice("metric", metric, ("euclidean", "hamming"))
    n_words = int(np.shape(words)[0])
    k = check_int("assignment k", k, 1)
    if k > n_words:
        raise ValueError(f"assignment k={k} exceeds the vocabulary's {n_words} words")
    if ratio is not None:
        ratio = check_float("assignment ratio", ratio, 1.0)
    x = np.asarray(descriptors)
    if x.shape[0] == 0:
        return np.zeros((0, k), dtype=np.int64)
    if metric == "hamming":
        labels, dists = _hamming_k_nearest(x, words, k)
        limit = None if ratio is None else ratio * dists[:, :1]
    else:
        labels, dists = _euclidean_k_nearest(x, words, k)
        limit = None if ratio is None else (ratio * ratio) * dists[:, :1]
    if limit is not None:
        drop = dists > limit
        drop[:, 0] = False
        labels[drop] = -1
    return labels


def words_of_assignment(labels: np.ndarray) -> np.ndarray:
    """Sorted unique word ids set by a :func:`k_nearest_words` result (``-1`` entries ignored)."""
    flat = np.asarray(labels).ravel()
    return np.unique(flat[flat >= 0])


def rule_from_config(config, current: AssignmentRule) -> AssignmentRule:
    """The assignment rule a configuration asks for (its ``words`` section).

    Parameters
    ----------
    config : dict
        A resolved configuration (:mod:`fabplace.config`); ``words.assignment`` /
        ``words.k`` / ``words.ratio`` set to None (or absent) keep ``current``'s value.
    current : AssignmentRule
        The encoder's own rule.

    Returns
    -------
    AssignmentRule
    """
    section = (config or {}).get("words") or {}
    # a ratio cannot be "unset back to none" from the command line: ratio 1e308 is no rule
    return AssignmentRule(
        current.assignment if section.get("assignment") is None else section["assignment"],
        current.k if section.get("k") is None else section["k"],
        current.ratio if section.get("ratio") is None else section["ratio"],
    )
