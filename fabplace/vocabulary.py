"""Visual vocabulary: cluster local descriptors into words, quantise images into words.

Two metrics:

- ``"euclidean"`` for real-valued descriptors (SIFT): words are the centres of
  scikit-learn's ``MiniBatchKMeans``.
- ``"hamming"`` for packed binary descriptors (ORB, ``uint8``): k-majority clustering
  (Grana et al. 2013; the DBoW2 approach for binary features): points are assigned by
  Hamming distance and each centre becomes the bitwise majority of its members.

Quantisation is always the *exact* nearest word (ties go to the lowest word index), so a
fitted vocabulary needs nothing but its ``words_`` array; that is all :meth:`Vocabulary.save`
stores, and loading takes milliseconds.
"""
from __future__ import annotations

import logging
import numbers
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.utils import check_random_state

from . import io as _io
from .exceptions import FormatError, NotFittedError

logger = logging.getLogger(__name__)

__all__ = ["Vocabulary"]

FORMAT_KIND = "vocabulary"
FORMAT_VERSION = 1
_METRICS = ("auto", "euclidean", "hamming")
# Above this many (descriptor, word) pairs the parallel Hamming kernel is worth its threads.
_PARALLEL_MIN_PAIRS = 2_000_000
# Rows per chunk in Euclidean quantisation: keeps the (chunk, K) float64 block near 32 MB.
_CHUNK_ELEMENTS = 1 << 22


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


def _check_int_param(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer; got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}; got {value}")
    return int(value)


# ----------------------------------------------------------------------------- estimator
class Vocabulary(BaseEstimator):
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
        Mini-batch size of ``MiniBatchKMeans`` (euclidean only).
    max_iter : int, default 100
        Maximum iterations (epochs for ``MiniBatchKMeans``, assign/update rounds for
        k-majority).
    n_init : int, default 3
        Number of seeded initialisations; the one with the lowest inertia is kept.
    random_state : int, RandomState or None, default None
        Seed for subsampling and initialisation; the same seed and data give the same
        words.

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
        random_state=None,
    ):
        self.n_words = n_words
        self.metric = metric
        self.max_descriptors = max_descriptors
        self.batch_size = batch_size
        self.max_iter = max_iter
        self.n_init = n_init
        self.random_state = random_state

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
        k = _check_int_param("n_words", self.n_words, 1)
        max_desc = _check_int_param("max_descriptors", self.max_descriptors, 1)
        batch_size = _check_int_param("batch_size", self.batch_size, 1)
        max_iter = _check_int_param("max_iter", self.max_iter, 1)
        n_init = _check_int_param("n_init", self.n_init, 1)
        if self.metric not in _METRICS:
            raise ValueError(f"metric must be one of {_METRICS}; got {self.metric!r}")
        if max_desc < k:
            raise ValueError(
                f"max_descriptors ({max_desc}) must be >= n_words ({k}): cannot fit more "
                "words than training descriptors"
            )
        rng = check_random_state(self.random_state)

        arrays = self._training_arrays(descriptors)
        dtype = arrays[0].dtype
        metric = _metric_for_dtype(dtype) if self.metric == "auto" else self.metric
        _check_dtype_for_metric(dtype, metric)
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
        if metric == "euclidean":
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
        x = self._validate(descriptors)
        if x.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        if self.metric_ == "hamming":
            labels, _ = _hamming_nearest(_pack_words(np.ascontiguousarray(x)), self._packed_words())
            return labels
        return _euclidean_nearest(x, self.words_)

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
            Sorted, unique word indices (empty if ``N == 0``).
        """
        return np.unique(self.quantize(descriptors))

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
            ``1`` where the image contains at least one descriptor quantised to that word.
        """
        self._check_fitted()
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
        labels = self.quantize(np.concatenate(nonempty, axis=0))
        rows = np.repeat(np.arange(len(items)), sizes)
        out[rows, labels] = 1
        return out

    # ------------------------------------------------------------------ persistence
    def _json_params(self) -> dict[str, Any]:
        params = self.get_params()
        rs = params.get("random_state")
        if not (rs is None or (isinstance(rs, numbers.Integral) and not isinstance(rs, bool))):
            params["random_state"] = None  # an RNG object is not JSON; the words are what matter
        elif rs is not None:
            params["random_state"] = int(rs)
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
    def from_words(cls, words, *, metric: str | None = None) -> "Vocabulary":
        """A fitted vocabulary from its word centres (e.g. stored inside another model file).

        Parameters
        ----------
        words : ndarray of shape (n_words, D)
            float32 centres (euclidean) or packed uint8 bit centres (hamming).
        metric : {"euclidean", "hamming"}, optional
            Defaults to the one implied by the dtype.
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
        voc = cls(int(words.shape[0]), metric=metric)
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
        p = header.get("params", {})
        words = arrays["words"]
        metric = p.get("metric")
        if metric not in ("euclidean", "hamming"):
            raise FormatError(f"{path}: vocabulary header has invalid metric {metric!r}")
        if words.ndim != 2 or words.shape[0] < 1:
            raise FormatError(f"{path}: words array has invalid shape {words.shape}")
        expected_dtype = np.uint8 if metric == "hamming" else np.float32
        if words.dtype != expected_dtype:
            raise FormatError(
                f"{path}: {metric} vocabulary words must be {np.dtype(expected_dtype)}; "
                f"got {words.dtype}"
            )
        if p.get("descriptor_size") != words.shape[1] or p.get("n_words") != words.shape[0]:
            raise FormatError(
                f"{path}: header says {p.get('n_words')} words of size {p.get('descriptor_size')} "
                f"but the words array has shape {words.shape}"
            )
        if words.dtype.kind == "f" and not np.isfinite(words).all():
            raise FormatError(f"{path}: words contain NaN or infinite values")
        est = dict(p.get("estimator_params") or {})
        valid = set(cls._get_param_names())
        est = {k: v for k, v in est.items() if k in valid}
        est.setdefault("n_words", words.shape[0])
        est.setdefault("metric", metric)
        voc = cls(**est)
        voc.words_ = np.ascontiguousarray(words)
        voc.n_words_ = int(words.shape[0])
        voc.metric_ = metric
        voc.descriptor_size_ = int(words.shape[1])
        for attr, key, typ in (
            ("inertia_", "inertia", float),
            ("n_iter_", "n_iter", int),
            ("n_training_descriptors_", "n_training_descriptors", int),
        ):
            if p.get(key) is not None:
                setattr(voc, attr, typ(p[key]))
        return voc


def _euclidean_nearest(x: np.ndarray, words: np.ndarray) -> np.ndarray:
    """Exact nearest row of ``words`` (squared Euclidean, ties -> lowest index).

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
