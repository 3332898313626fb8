"""Continuous global descriptors -> binary FAB-MAP observations (ALGORITHMS.md section 8).

FAB-MAP only sees binary "word present" bits. A continuous descriptor (colour histogram,
EHD, HOG, gist, Fourier signature) must therefore be binarised by an explicit, *trained*
binariser before it is appended to the bag-of-words bits:

``quantile_onehot`` (default)
    Per dimension, K equal-frequency bins with edges at the training quantiles j/K; one
    bit per bin, exactly one of which fires per dimension. Sparse (p = 1/K) like visual
    words, so agreement in any bin is positive evidence for FAB-MAP's asymmetric detector
    model.
``median``
    One bit per dimension, ``[x > training median]`` (p = 0.5, dense).
``nonzero``
    One bit per dimension, ``[x > 0]``: openFABMAP's rule, i.e. paper B as published. On a
    normalised histogram almost every bit is 1, so the bits carry no information; kept
    only to reproduce that pipeline literally.

The binariser is fitted on the training set only (the one the Chow-Liu tree is learnt
from), never on map or query images.
"""
from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .choices import BINARIZATION_MODES
from .estimator import TransformerBase
from .exceptions import FormatError, NotFittedError
from .io import load_npz, save_npz
from .validation import check_bool, check_choice, check_int

logger = logging.getLogger(__name__)

__all__ = ["DescriptorBinarizer", "repeatability", "estimate_detector_model"]

BINARIZER_KIND = "descriptor_binarizer"
BINARIZER_VERSION = 1
#: Binarisation modes (also :data:`fabplace.presets.BINARIZATION_MODES`).
MODES = BINARIZATION_MODES  # declared once in fabplace.choices
# Edges closer than this fraction of a dimension's training range are one edge: float
# noise in normalised histograms must not create bins of zero width (sklearn uses 1e-8).
_EDGE_RTOL = 1e-8
# A dimension whose training range is below this fraction of its magnitude is constant
# (float noise such as 0.25 vs 0.25 + 1e-17 is not signal).
_CONST_RTOL = 1e-12
_STATE_KEYS = ("n_features_in", "n_samples", "n_bins", "kept_dims", "edges", "edge_offsets")


# --------------------------------------------------------------------------------------
# validation
def _as_float_matrix(X, name: str = "X") -> np.ndarray:
    """Return ``X`` as a C-contiguous float64 (n, D) array, or raise a clear error."""
    if hasattr(X, "toarray") and not isinstance(X, np.ndarray):
        raise TypeError(f"{name} is a sparse matrix; pass a dense array (X.toarray())")
    arr = np.asarray(X)
    if arr.dtype == object or arr.dtype.kind not in "biuf":
        raise TypeError(f"{name} has dtype {arr.dtype}; expected a real numeric array")
    if arr.ndim != 2:
        hint = " (use X.reshape(1, -1) for a single descriptor)" if arr.ndim == 1 else ""
        raise ValueError(f"{name} must be 2-D (n_samples, n_dims), got shape {arr.shape}{hint}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} contains NaN or inf (first at row {bad[0]}, dimension "
                         f"{bad[1]}); clean the descriptors before binarising")
    return arr


def _as_bits(bits, name: str) -> np.ndarray:
    """Return a 2-D 0/1 array as bool, or raise."""
    arr = np.asarray(bits)
    if arr.dtype == object or arr.dtype.kind not in "biuf":
        raise TypeError(f"{name} has dtype {arr.dtype}; expected 0/1 bits")
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D (n_rows, n_bits), got shape {arr.shape}")
    if arr.dtype.kind != "b" and not np.all((arr == 0) | (arr == 1)):
        raise ValueError(f"{name} must hold only 0 and 1")
    return arr.astype(bool)


def _is_constant(lo: float, hi: float) -> bool:
    return hi - lo <= _CONST_RTOL * max(abs(lo), abs(hi))


def _quantile_edges(col_sorted: np.ndarray, k: int) -> np.ndarray:
    """Inner bin edges of one sorted training column (see DescriptorBinarizer Notes).

    Edges are the order statistics at ranks round(n j / k), j = 1..k-1, so with distinct
    values bin j holds exactly round(n (j+1) / k) - round(n j / k) training rows. Edges at
    the training minimum (they would leave bin 0 empty under side="right") and edges within
    1e-8 of the range of the previous one are merged away, so every bin holds at least one
    training row.
    """
    n = col_sorted.size
    lo, hi = float(col_sorted[0]), float(col_sorted[-1])
    tol = _EDGE_RTOL * (hi - lo)
    ranks = np.floor(n * np.arange(1, k) / k + 0.5).astype(np.int64)
    ranks = np.clip(ranks, 1, n - 1)
    kept: list[float] = []
    last = lo
    for e in col_sorted[ranks].tolist():
        if e - last > tol:
            kept.append(e)
            last = e
    if not kept:
        # every quantile sits on the minimum (e.g. 90 % zeros): split "at the minimum" vs
        # "above it" rather than losing a dimension that does vary
        above = col_sorted[col_sorted - lo > tol]
        kept.append(float(above[0]))
    return np.asarray(kept, dtype=np.float64)


# --------------------------------------------------------------------------------------
class DescriptorBinarizer(TransformerBase):
    """Turn continuous global descriptors into binary FAB-MAP observation bits.

    Parameters
    ----------
    mode : {"quantile_onehot", "median", "nonzero"}, default "quantile_onehot"
        Encoding (module docstring, ALGORITHMS.md section 8).
    n_bins : int, default 4
        Bins per dimension K for ``quantile_onehot`` (recommended 3-8; at least 2).
        Ignored by the other modes.
    max_bins_per_sqrt_n : bool, default True
        Cap K at ``floor(sqrt(n_train))`` (but never below 2), so every bin holds about
        sqrt(n_train) training rows or more. The K actually used is ``n_bins_``.
    drop_constant : bool, default True
        Drop dimensions that are constant on the training set (their bits would never
        change and only add a dead or always-on bit). In ``median`` mode a dimension
        whose median equals its maximum (bit never fires in training) is dropped too.
        ``nonzero`` mode ignores this and keeps every dimension (literal paper-B mode).

    Attributes
    ----------
    n_features_in_ : int
        Descriptor length D seen by ``fit``.
    n_samples_ : int
        Number of training rows.
    n_bins_ : int
        K used (after the sqrt cap); 2 for the one-bit modes.
    kept_dims_ : ndarray of int64, shape (n_kept,)
        Source dimensions that produce bits, increasing.
    edges_ : list of ndarray of float64, length n_kept
        ``quantile_onehot``: the increasing inner bin edges of each kept dimension
        (``len(edges_[i]) + 1`` bins; fewer than K after merging duplicates).
        ``median``: ``[median]``; ``nonzero``: ``[0.0]`` (the bit is ``x > edge``).
    n_bins_per_dim_ : ndarray of int64, shape (n_kept,)
        Bits per kept dimension (1 in the one-bit modes).
    bit_offsets_ : ndarray of int64, shape (n_kept + 1,)
        Bits of kept dimension i are ``bit_offsets_[i]:bit_offsets_[i + 1]``.
    n_bits_ : int
        Output length.
    bit_dims_ : ndarray of int64, shape (n_bits_,)
        Source dimension of each output bit.
    bit_bins_ : ndarray of int64, shape (n_bits_,)
        Bin index of each output bit within its dimension (0 = lowest values). In the
        one-bit modes every bit is bin 1, "above the threshold".

    Notes
    -----
    ``quantile_onehot`` edges are data values: the sorted training column at ranks
    ``round(n j / K)``, j = 1..K-1 (an equal-frequency quantile). Values are assigned with
    ``np.searchsorted(edges, x, side="right")``: bin b is ``[edges[b-1], edges[b])``, a
    value equal to an edge goes to the upper bin, values below/above the training range
    go to the first/last bin. Duplicate edges (histograms with many zeros) are merged and
    edges at the training minimum removed, so a dimension may get fewer than K bins but
    every bin holds at least one training row (no dead bits). A varying dimension whose
    quantiles all equal its minimum is split "minimum" vs "above the minimum" (2 bins).
    Constant means a training range below 1e-12 of the magnitude (float noise).

    Examples
    --------
    >>> import numpy as np
    >>> X = np.random.default_rng(0).random((100, 3))
    >>> b = DescriptorBinarizer(n_bins=4).fit(X)
    >>> b.transform(X).shape, int(b.transform(X).sum(axis=1).max())
    ((100, 12), 3)
    """

    def __init__(
        self,
        *,
        mode: str = "quantile_onehot",
        n_bins: int = 4,
        max_bins_per_sqrt_n: bool = True,
        drop_constant: bool = True,
    ):
        self.mode = mode
        self.n_bins = n_bins
        self.max_bins_per_sqrt_n = max_bins_per_sqrt_n
        self.drop_constant = drop_constant

    # ------------------------------------------------------------------ parameters
    def _validate_params(self) -> None:
        check_choice("mode", self.mode, MODES)
        check_int("n_bins", self.n_bins, 2)
        check_bool("max_bins_per_sqrt_n", self.max_bins_per_sqrt_n)
        check_bool("drop_constant", self.drop_constant)

    def _check_fitted(self) -> None:
        if not hasattr(self, "edges_"):
            raise NotFittedError(
                "This DescriptorBinarizer instance is not fitted yet. Call 'fit' with the "
                "training descriptors, or rebuild one with from_state/load.")

    # ------------------------------------------------------------------ fitting
    def fit(self, X, y=None) -> "DescriptorBinarizer":
        """Learn the bin edges / thresholds from training descriptors.

        Parameters
        ----------
        X : array-like of float, shape (n_train, D)
            Training descriptors (finite, n_train >= 2).
        y : ignored

        Returns
        -------
        self
        """
        self._validate_params()
        X = _as_float_matrix(X)
        n, D = X.shape
        if n < 2:
            raise ValueError(f"DescriptorBinarizer needs at least 2 training rows, got {n}")
        if self.mode == "quantile_onehot":
            k = int(self.n_bins)
            if self.max_bins_per_sqrt_n:
                k = max(2, min(k, math.isqrt(n)))
        else:
            k = 2
        kept: list[int] = []
        edges: list[np.ndarray] = []
        if self.mode == "nonzero":
            kept = list(range(D))
            edges = [np.zeros(1) for _ in range(D)]
        else:
            Xs = np.sort(X, axis=0)
            for d in range(D):
                col = Xs[:, d]
                const = _is_constant(float(col[0]), float(col[-1]))
                if self.mode == "quantile_onehot":
                    if const:
                        if self.drop_constant:
                            continue
                        e = np.empty(0)  # one bin, always on
                    else:
                        e = _quantile_edges(col, k)
                else:  # median
                    m = float(np.median(col))
                    if self.drop_constant and (const or m >= col[-1]):
                        continue
                    e = np.array([m])
                kept.append(d)
                edges.append(e)
        self._set_fitted(D, n, k, np.asarray(kept, dtype=np.int64), edges)
        dropped = D - len(kept)
        logger.debug("DescriptorBinarizer(%s): %d dims -> %d kept (%d dropped) -> %d bits",
                     self.mode, D, len(kept), dropped, self.n_bits_)
        if self.n_bits_ == 0 and D > 0:
            logger.warning("DescriptorBinarizer: every one of the %d dimensions is constant on "
                           "the training set; the output has no bits", D)
        return self

    def _set_fitted(self, D: int, n: int, k: int, kept: np.ndarray, edges: list) -> None:
        self.n_features_in_ = int(D)
        self.n_samples_ = int(n)
        self.n_bins_ = int(k)
        self.kept_dims_ = kept
        self.edges_ = edges
        if self.mode == "quantile_onehot":
            per_dim = np.array([e.size + 1 for e in edges], dtype=np.int64)
        else:
            per_dim = np.ones(len(edges), dtype=np.int64)
        self.n_bins_per_dim_ = per_dim
        self.bit_offsets_ = np.concatenate([[0], np.cumsum(per_dim)]).astype(np.int64)
        self.n_bits_ = int(self.bit_offsets_[-1])
        self.bit_dims_ = np.repeat(kept, per_dim).astype(np.int64)
        if self.mode == "quantile_onehot":
            self.bit_bins_ = (np.arange(self.n_bits_, dtype=np.int64)
                              - np.repeat(self.bit_offsets_[:-1], per_dim))
        else:
            self.bit_bins_ = np.ones(self.n_bits_, dtype=np.int64)

    # ------------------------------------------------------------------ transforming
    def transform(self, X) -> np.ndarray:
        """Binarise descriptors with the fitted edges.

        Parameters
        ----------
        X : array-like of float, shape (n, D)
            Same D as in ``fit``; n may be 0.

        Returns
        -------
        ndarray of uint8, shape (n, n_bits_)
            ``quantile_onehot``: exactly one 1 per kept dimension. One-bit modes:
            ``x > threshold`` per kept dimension. A pandas or polars DataFrame of these
            bits instead when :meth:`set_output` asked for one.
        """
        self._check_fitted()
        source = X  # a pandas input lends its index to a pandas output
        X = _as_float_matrix(X)
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"DescriptorBinarizer was fitted on {self.n_features_in_} "
                             f"dimensions, got {X.shape[1]}")
        n = X.shape[0]
        out = np.zeros((n, self.n_bits_), dtype=np.uint8)
        if n == 0 or self.n_bits_ == 0:
            return self._wrap_output(out, source)
        Xk = X[:, self.kept_dims_]
        if self.mode == "quantile_onehot":
            rows = np.arange(n)
            for i, e in enumerate(self.edges_):
                b = np.searchsorted(e, Xk[:, i], side="right")
                out[rows, self.bit_offsets_[i] + b] = 1
        else:
            thr = np.array([e[0] for e in self.edges_])
            out[:] = Xk > thr
        return self._wrap_output(out, source)

    def fit_transform(self, X, y=None) -> np.ndarray:
        """``fit(X).transform(X)``; returns uint8 of shape (n_train, n_bits_)."""
        return self.fit(X).transform(X)

    def get_feature_names_out(self, input_features=None) -> np.ndarray:
        """Names of the output bits, ``"<dim>_bin<b>"`` (``"x3_bin1"`` by default).

        Parameters
        ----------
        input_features : sequence of str of length D, optional
            Names of the descriptor dimensions.

        Returns
        -------
        ndarray of str, shape (n_bits_,)
        """
        self._check_fitted()
        if input_features is None:
            names = [f"x{d}" for d in range(self.n_features_in_)]
        else:
            names = [str(s) for s in input_features]
            if len(names) != self.n_features_in_:
                raise ValueError(f"input_features has {len(names)} names, expected "
                                 f"{self.n_features_in_}")
        return np.asarray([f"{names[d]}_bin{b}" for d, b in
                           zip(self.bit_dims_.tolist(), self.bit_bins_.tolist())], dtype=str)

    # ------------------------------------------------------------------ state
    def get_state(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Fitted state as numeric arrays (no pickle), to embed in another ``.npz``.

        Parameters
        ----------
        prefix : str
            Prepended to every key (e.g. ``"colour_"``), so several binarisers can share a file.

        Returns
        -------
        dict of str to ndarray
            ``n_features_in``, ``n_samples``, ``n_bins`` (int64 scalars), ``kept_dims``
            (int64, (n_kept,)), ``edges`` (float64, all edges concatenated) and
            ``edge_offsets`` (int64, (n_kept + 1,)): edges of kept dimension i are
            ``edges[edge_offsets[i]:edge_offsets[i + 1]]``. Pair it with
            ``get_params()`` (JSON) to rebuild with :meth:`from_state`.
        """
        self._check_fitted()
        sizes = np.array([e.size for e in self.edges_], dtype=np.int64)
        flat = (np.concatenate(self.edges_) if self.edges_ else np.empty(0)).astype(np.float64)
        state = {
            "n_features_in": np.int64(self.n_features_in_),
            "n_samples": np.int64(self.n_samples_),
            "n_bins": np.int64(self.n_bins_),
            "kept_dims": self.kept_dims_.astype(np.int64),
            "edges": flat,
            "edge_offsets": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        }
        return {prefix + k: np.asarray(v) for k, v in state.items()}

    @classmethod
    def from_state(cls, params: Mapping[str, Any], arrays: Mapping[str, np.ndarray], *,
                   prefix: str = "") -> "DescriptorBinarizer":
        """Rebuild a fitted binariser from ``get_params()`` and :meth:`get_state` arrays.

        Parameters
        ----------
        params : mapping
            Constructor parameters (``get_params()``).
        arrays : mapping of str to ndarray
            As returned by :meth:`get_state` (extra keys are ignored).
        prefix : str
            The prefix given to :meth:`get_state`.

        Returns
        -------
        DescriptorBinarizer

        Raises
        ------
        FormatError
            Missing keys or inconsistent arrays (a ValueError subclass).
        """
        try:
            obj = cls(**dict(params))
            obj._validate_params()
        except (TypeError, ValueError) as exc:
            raise FormatError(f"invalid descriptor binarizer parameters: {exc}") from exc
        missing = [prefix + k for k in _STATE_KEYS if prefix + k not in arrays]
        if missing:
            raise FormatError(f"descriptor binarizer state lacks arrays {missing}")
        a = {k: np.asarray(arrays[prefix + k]) for k in _STATE_KEYS}
        try:
            for k in ("n_features_in", "n_samples", "n_bins", "kept_dims", "edge_offsets"):
                if a[k].dtype.kind not in "iu":
                    raise ValueError(f"{k} must be integers, got dtype {a[k].dtype}")
            D, n, k = int(a["n_features_in"]), int(a["n_samples"]), int(a["n_bins"])
            kept, offs = a["kept_dims"].astype(np.int64), a["edge_offsets"].astype(np.int64)
            flat = np.asarray(a["edges"], dtype=np.float64)
            if D < 0 or n < 2 or k < 2:
                raise ValueError(f"bad sizes D={D}, n_samples={n}, n_bins={k}")
            if kept.ndim != 1 or np.any(kept < 0) or np.any(kept >= D) or np.any(np.diff(kept) <= 0):
                raise ValueError(f"kept_dims must be increasing indices in [0, {D})")
            if (offs.shape != (kept.size + 1,) or offs[0] != 0 or np.any(np.diff(offs) < 0)
                    or offs[-1] != flat.size or flat.ndim != 1):
                raise ValueError("edge_offsets do not match kept_dims/edges")
            if not np.all(np.isfinite(flat)):
                raise ValueError("edges contain NaN or inf")
            edges = [flat[offs[i]:offs[i + 1]].copy() for i in range(kept.size)]
            if obj.mode == "quantile_onehot":
                if any(e.size > k - 1 or np.any(np.diff(e) <= 0) for e in edges):
                    raise ValueError(f"edges must be strictly increasing, at most {k - 1} per dim")
            else:
                if any(e.size != 1 for e in edges):
                    raise ValueError(f"{obj.mode} mode needs exactly one threshold per dim")
                if obj.mode == "nonzero" and (kept.size != D or np.any(flat != 0)):
                    raise ValueError("nonzero mode keeps every dimension with threshold 0")
        except (ValueError, TypeError) as exc:
            raise FormatError(f"invalid descriptor binarizer state: {exc}") from exc
        obj._set_fitted(D, n, k, kept, edges)
        return obj

    def save(self, path: str | os.PathLike) -> Path:
        """Save to ``path`` (.npz, kind "descriptor_binarizer", format version 1)."""
        self._check_fitted()
        return save_npz(path, BINARIZER_KIND, self.get_state(),
                        format_version=BINARIZER_VERSION, params=self.get_params())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "DescriptorBinarizer":
        """Load a binariser written by :meth:`save`.

        Raises
        ------
        FormatError
            Missing, corrupt, wrong-kind, newer-version or inconsistent file.
        """
        arrays, header = load_npz(path, BINARIZER_KIND, max_version=BINARIZER_VERSION,
                                  required=_STATE_KEYS)
        try:
            return cls.from_state(header["params"], arrays)
        except FormatError as exc:
            raise FormatError(f"{path}: {exc}") from exc


# --------------------------------------------------------------------------------------
# detector model from consecutive frames
def repeatability(bits_a, bits_b) -> float:
    """Fraction of the bits fired in a row of ``bits_a`` that fire again in ``bits_b``.

    Parameters
    ----------
    bits_a, bits_b : array-like of {0, 1}, shape (n, B)
        Paired observations, e.g. frames t and t+1 of a sequence.

    Returns
    -------
    float
        Mean over rows of ``|a AND b| / |a|``; rows where ``a`` has no bit set are
        skipped. NaN if no row has any bit set (including n = 0).
    """
    a, b = _as_bits(bits_a, "bits_a"), _as_bits(bits_b, "bits_b")
    if a.shape != b.shape:
        raise ValueError(f"bits_a and bits_b must have the same shape, got {a.shape} and {b.shape}")
    na = a.sum(axis=1)
    ok = na > 0
    if not np.any(ok):
        return float("nan")
    both = (a & b).sum(axis=1)
    return float(np.mean(both[ok] / na[ok]))


def estimate_detector_model(
    bits_a,
    bits_b,
    *,
    clip_exists: tuple[float, float] = (0.39, 0.95),
    clip_absent: tuple[float, float] = (0.001, 0.1),
) -> tuple[float, float]:
    """Heuristic per-group detector model (p(z=1|e=1), p(z=1|e=0)) from paired frames.

    Consecutive frames are treated as two looks at the same place: a bit that fired in one
    stands for a feature that exists there, a bit that did not fire for one that does not.
    Then

    - ``p_obs_given_exists`` = symmetric repeatability, the mean of
      ``repeatability(a, b)`` and ``repeatability(b, a)``, clipped to ``clip_exists``;
    - ``p_obs_given_absent`` = the rate at which a bit fires in one frame when it did not
      fire in the other, ``(|b AND NOT a| + |a AND NOT b|) / (|NOT a| + |NOT b|)``
      (pooled over both directions), clipped to ``clip_absent``.

    This is a heuristic, not a fitted model: a false detection in the reference frame
    lowers the first number, a real change of view between the frames raises the second,
    and the clipping keeps the result in FAB-MAP's usable range (the lower bound 0.39 is
    the FAB-MAP paper's default for words; ALGORITHMS.md suggests 0.7-0.9 for global
    descriptors). For a one-hot group with K bins per dimension and repeatability r, the
    second number is (1 - r) / (K - 1) before clipping. Tune the result.

    Parameters
    ----------
    bits_a, bits_b : array-like of {0, 1}, shape (n, B)
        One group's bits for paired frames (e.g. rows t and t+1).
    clip_exists, clip_absent : (float, float)
        Closed clipping ranges in [0, 1].

    Returns
    -------
    p_obs_given_exists, p_obs_given_absent : float
        NaN estimates (no bit ever set / never unset) are replaced by the clip bound
        nearest to the FAB-MAP defaults: the lower bound of ``clip_exists`` and the
        lower bound of ``clip_absent``.
    """
    for name, (lo, hi) in (("clip_exists", clip_exists), ("clip_absent", clip_absent)):
        if not (0.0 <= lo <= hi <= 1.0):
            raise ValueError(f"{name} must satisfy 0 <= low <= high <= 1, got {(lo, hi)}")
    a, b = _as_bits(bits_a, "bits_a"), _as_bits(bits_b, "bits_b")
    if a.shape != b.shape:
        raise ValueError(f"bits_a and bits_b must have the same shape, got {a.shape} and {b.shape}")
    r_ab, r_ba = repeatability(a, b), repeatability(b, a)
    r = float(np.nanmean([r_ab, r_ba])) if not (np.isnan(r_ab) and np.isnan(r_ba)) else float("nan")
    n_off = int((~a).sum() + (~b).sum())
    fp = float((b & ~a).sum() + (a & ~b).sum()) / n_off if n_off else float("nan")
    pe = clip_exists[0] if np.isnan(r) else float(np.clip(r, *clip_exists))
    pa = clip_absent[0] if np.isnan(fp) else float(np.clip(fp, *clip_absent))
    logger.debug("detector model: repeatability %.3f -> %.3f, false rate %.4f -> %.4f",
                 r, pe, fp, pa)
    return pe, pa
