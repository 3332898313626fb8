"""Posterior over place hypotheses (ALGORITHMS.md section 11) and the match record.

Layout everywhere: the last axis indexes hypotheses; in FAB-MAP results column 0 is the new
place and column j + 1 is place j (openFABMAP's layout).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from ._kernels.inverted import _pairwise_sum_jit, _shift_except_jit

__all__ = ["log_posterior", "smooth", "posterior", "smoothed_posterior", "log_odds", "top_k", "PlaceMatch",
           "logsumexp_rows", "logsumexp_except"]


def logsumexp_rows(a, *, keepdims=False):
    """``scipy.special.logsumexp(a, axis=-1, keepdims=keepdims)``, bit for bit, for float64.

    scipy's own call costs ~100 us whatever the size (array-API dispatch), more than a whole
    FAB-MAP 2.0 frame; this runs scipy's algorithm (scipy >= 1.15: the maxima are taken out of
    the sum, ``log1p(sum / n_max) + log(n_max) + max``) with the same numpy operations, so the
    results are the same bits. Other dtypes, empty arrays and rows whose maximum is not
    finite go to scipy itself.

    Parameters
    ----------
    a : array-like, shape (..., n)

    Returns
    -------
    ndarray of float64, shape (..., 1) if ``keepdims`` else (...) (a float for 1-D input)
    """
    a = np.asarray(a)
    if a.dtype != np.float64 or a.size == 0:
        return logsumexp(a, axis=-1, keepdims=keepdims)
    if a.ndim == 1:  # one row (the per-frame case): the same steps on scalars
        a_max = a.max()
        if not math.isfinite(a_max):
            return logsumexp(a, axis=-1, keepdims=keepdims)
        mask = a == a_max
        m = np.float64(np.count_nonzero(mask))
        e = np.subtract(a, a_max)
        np.exp(e, out=e)
        e[mask] = 0.0
        s = e.sum()
        if s != 0:
            s = s / m
        out = np.log1p(s) + np.log(m) + a_max
        return np.array([out]) if keepdims else out
    a_max = a.max(axis=-1, keepdims=True)
    if not np.isfinite(a_max).all():
        return logsumexp(a, axis=-1, keepdims=keepdims)
    mask = a == a_max
    m = mask.sum(axis=-1, keepdims=True, dtype=a.dtype)
    e = np.subtract(a, a_max)
    np.exp(e, out=e)
    e[mask] = 0.0  # scipy takes the maxima out of the sum: exp(-inf)
    s = e.sum(axis=-1, keepdims=True)
    s = np.where(s == 0, s, s / m)  # s >= 0: scipy's sign handling changes nothing
    out = np.log1p(s) + np.log(m) + a_max
    if keepdims:
        return out
    out = out[..., 0]
    return out[()] if out.ndim == 0 else out


def logsumexp_except(a, index):
    """``logsumexp_rows`` of a row without one entry, bit for bit, without building that row.

    The per-frame log-odds of a place against every other hypothesis
    (:class:`~fabplace.loop_closure.LoopClosureDetector`): the same steps as
    ``logsumexp_rows(np.concatenate((a[:index], a[index + 1:])))`` (maximum, the maxima out
    of the sum, numpy's exp and pairwise sum), in two kernel calls and three numpy ones.

    Parameters
    ----------
    a : ndarray of float64, shape (n,)
    index : int in [0, n)

    Returns
    -------
    float
        -inf when ``a`` has no other entry.
    """
    a = np.asarray(a)
    if a.ndim != 1 or a.dtype != np.float64:
        raise ValueError(f"a must be a 1-D float64 array, got {a.dtype} of shape {a.shape}")
    n = a.size
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < n:
        raise ValueError(f"index must be an integer in [0, {n}), got {index!r}")
    if n == 1:
        return -np.inf
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    e = np.empty(n - 1)
    top, cnt = _shift_except_jit(a, n, int(index), e)
    if not math.isfinite(top):  # nan, +inf or only -inf: scipy's handling
        return logsumexp_rows(np.concatenate((a[:index], a[index + 1:])))
    np.exp(e, out=e)
    s = _pairwise_sum_jit(e, 0, n - 1)
    m = np.float64(cnt)
    if s != 0:
        s = s / m
    log_m = _LOG_COUNTS.get(cnt)
    if log_m is None:
        log_m = np.log(m)
        if len(_LOG_COUNTS) < 64:
            _LOG_COUNTS[cnt] = log_m
    return np.log1p(s) + log_m + np.float64(top)


# np.log of small counts of maxima (numpy's bits), remembered: almost always 1
_LOG_COUNTS: dict = {}


def top_k(values: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest values, largest first, ties by lower index.

    Parameters
    ----------
    values : ndarray, shape (n,)
    k : int
        At least 0; all ``n`` when ``k >= n``.

    Returns
    -------
    ndarray of int64, shape (min(k, n),)
        The same answer as ``np.argsort(-values, kind="stable")[:k]``, in O(n + k log k)
        instead of O(n log n): a map grows by one place per frame, so a full sort per frame
        would dominate long runs.
    """
    values = np.asarray(values)
    if values.ndim != 1:
        raise ValueError(f"values must be 1-D, got shape {values.shape}")
    k = int(k)
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    n = values.size
    if n <= k:
        return np.argsort(-values, kind="stable")
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    kth = np.partition(values, n - k)[n - k]  # the k-th largest value
    cand = np.flatnonzero(values >= kth)  # ascending indices: ties stay in index order
    return cand[np.argsort(-values[cand], kind="stable")][:k]


def _as_log_array(x, name):
    a = np.asarray(x)
    if a.dtype == object or a.dtype.kind not in "biuf":
        raise TypeError(f"{name} has dtype {a.dtype}; expected floats")
    a = np.asarray(a, dtype=np.float64)
    if a.ndim not in (1, 2):
        raise ValueError(f"{name} must be 1-D (n_hyp,) or 2-D (n_query, n_hyp), got {a.shape}")
    if a.size and not a.max() < np.inf:  # one pass: the maximum is NaN or +inf if any is
        if np.any(np.isnan(a)):
            raise ValueError(f"{name} contains NaN")
        raise ValueError(f"{name} contains +inf; log-probabilities must be < +inf")
    return a


def _joint(log_likelihood, log_prior):
    ll = _as_log_array(log_likelihood, "log_likelihood")
    if log_prior is None:
        return ll, None
    lp = _as_log_array(log_prior, "log_prior")
    try:
        joint = ll + lp
    except ValueError:
        raise ValueError(f"log_prior of shape {lp.shape} does not match log_likelihood of "
                         f"shape {ll.shape}") from None
    if joint.shape != ll.shape:
        raise ValueError(f"log_prior of shape {lp.shape} does not match log_likelihood of "
                         f"shape {ll.shape}")
    return joint, np.broadcast_to(lp, ll.shape)


def log_posterior(log_likelihood, log_prior=None) -> np.ndarray:
    """Normalise log-likelihoods (plus log-priors) into log-posteriors.

    Parameters
    ----------
    log_likelihood : array-like of float, shape (n_hyp,) or (n_query, n_hyp)
        log p(Z | hypothesis); -inf allowed, NaN and +inf are not.
    log_prior : array-like of float, broadcastable to ``log_likelihood``, optional
        Unnormalised log prior per hypothesis; None = uniform. -inf = impossible.

    Returns
    -------
    ndarray of float64, same shape
        log p(hypothesis | Z), each row normalised with ``logsumexp``.

    Raises
    ------
    ValueError
        If a row has no possible hypothesis (every entry -inf, or no entries).
    """
    joint, _ = _joint(log_likelihood, log_prior)
    if joint.shape[-1] == 0 and (joint.ndim == 1 or joint.shape[0] > 0):
        raise ValueError("log_likelihood has no hypotheses (last axis has length 0)")
    if joint.size == 0:
        return joint.copy()
    top = np.max(joint, axis=-1, keepdims=True)
    if np.any(top == -np.inf):
        rows = np.flatnonzero(np.ravel(top) == -np.inf)[:5].tolist()
        raise ValueError(f"row(s) {rows} give every hypothesis probability 0 (all log-likelihoods "
                         "+ log-priors are -inf); the posterior is undefined")
    # shift by the row maximum first: subtracting logsumexp (~ -1e5) directly would cost
    # ~1e-11 of precision in each log-probability
    shifted = joint - top
    return shifted - logsumexp_rows(shifted, keepdims=True)


def _check_factor(factor):
    if isinstance(factor, bool) or not np.isscalar(factor) or not np.isfinite(factor) \
            or not 0.0 <= float(factor) <= 1.0:
        raise ValueError(f"smoothing factor must be a float in [0, 1], got {factor!r}")
    return float(factor)


def smooth(p, factor=0.99) -> np.ndarray:
    """openFABMAP's posterior smoothing: p * factor + (1 - factor) / n_hyp, per row.

    Parameters
    ----------
    p : array-like of float, shape (n_hyp,) or (n_query, n_hyp)
        Probabilities (rows sum to 1).
    factor : float in [0, 1], default=0.99
        openFABMAP's ``sFactor``; 1 = no smoothing.

    Returns
    -------
    ndarray of float64, same shape
    """
    factor = _check_factor(factor)
    p = np.asarray(p, dtype=np.float64)
    if p.ndim not in (1, 2):
        raise ValueError(f"p must be 1-D or 2-D, got shape {p.shape}")
    n_hyp = p.shape[-1]
    if n_hyp == 0:
        return p.copy()
    return p * factor + (1.0 - factor) / n_hyp


def posterior(log_likelihood, log_prior=None, *, smoothing=0.99) -> np.ndarray:
    """Smoothed posterior probabilities: ``smooth(exp(log_posterior(...)), smoothing)``.

    Parameters
    ----------
    log_likelihood : array-like of float, shape (n_hyp,) or (n_query, n_hyp)
    log_prior : array-like of float, optional
        As in :func:`log_posterior`. Hypotheses with log prior -inf are impossible: they keep
        probability 0 and do not count in n_hyp for the smoothing.
    smoothing : float in [0, 1], default=0.99
        openFABMAP's ``sFactor``.

    Returns
    -------
    ndarray of float64, same shape; rows sum to 1.
    """
    factor = _check_factor(smoothing)
    return smoothed_posterior(log_posterior(log_likelihood, log_prior), log_prior,
                              smoothing=factor)


def smoothed_posterior(log_post, log_prior=None, *, smoothing=0.99) -> np.ndarray:
    """:func:`posterior` from an already computed :func:`log_posterior` (no second pass).

    Parameters
    ----------
    log_post : ndarray of float64, shape (n_hyp,) or (n_query, n_hyp)
        ``log_posterior(log_likelihood, log_prior)``.
    log_prior : array-like of float, optional
        The prior given to :func:`log_posterior` (it marks the impossible hypotheses).
    smoothing : float in [0, 1], default=0.99

    Returns
    -------
    ndarray of float64, same shape; equal bit for bit to ``posterior(log_likelihood,
    log_prior, smoothing=smoothing)``.
    """
    factor = _check_factor(smoothing)
    p = np.exp(log_post)
    if log_prior is None or p.size == 0:
        return smooth(p, factor)
    prior = np.broadcast_to(np.asarray(log_prior, dtype=np.float64), p.shape)
    live = prior > -np.inf
    n_live = live.sum(axis=-1, keepdims=True)
    return np.where(live, p * factor + (1.0 - factor) / np.maximum(n_live, 1), 0.0)


def log_odds(log_likelihood_row, index, *, log_prior=None) -> float:
    """Stable log(p_i / (1 - p_i)) of hypothesis ``index`` under a uniform (or given) prior.

    Parameters
    ----------
    log_likelihood_row : array-like of float, shape (n_hyp,)
        Log-likelihoods (or log-posteriors: the normaliser cancels).
    index : int
        Hypothesis (negative indices count from the end).
    log_prior : array-like of float, shape (n_hyp,), optional

    Returns
    -------
    float
        l_i - logsumexp(l_j, j != i); +inf if every other hypothesis is impossible.
        Unlike the smoothed posterior (capped near 0.99) this keeps ranking confident matches.
    """
    joint, _ = _joint(log_likelihood_row, log_prior)
    if joint.ndim != 1:
        raise ValueError(f"log_likelihood_row must be 1-D, got shape {joint.shape}")
    n = joint.size
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool) or not -n <= index < n:
        raise ValueError(f"index must be an integer in [-{n}, {n}), got {index!r}")
    index = int(index) % n
    li = joint[index]
    others = np.delete(joint, index)
    rest = logsumexp_rows(others) if others.size else -np.inf
    if li == -np.inf and rest == -np.inf:
        raise ValueError("every hypothesis has probability 0 (all entries -inf); log-odds undefined")
    if rest == -np.inf:
        return np.inf
    return float(li - rest)


@dataclass(frozen=True, eq=False)
class PlaceMatch:
    """Result of localising one query against the map.

    Attributes
    ----------
    log_likelihood : ndarray of float64, shape (1 + n_places,)
        Column 0 = new place, column j + 1 = place j.
    log_posterior : ndarray of float64, shape (1 + n_places,)
        Unsmoothed log posterior.
    posterior : ndarray of float64, shape (1 + n_places,)
        Smoothed posterior (openFABMAP's ``sFactor``).
    """

    log_likelihood: np.ndarray
    log_posterior: np.ndarray
    posterior: np.ndarray

    def __post_init__(self):
        shapes = {np.shape(self.log_likelihood), np.shape(self.log_posterior),
                  np.shape(self.posterior)}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1 or next(iter(shapes))[0] < 1:
            raise ValueError(f"PlaceMatch arrays must share one shape (1 + n_places,), got {shapes}")

    @property
    def n_places(self) -> int:
        """Number of places compared (the new-place column excluded)."""
        return self.posterior.shape[0] - 1

    @property
    def best_place(self) -> int:
        """Index of the most probable place (new place excluded); -1 if there are no places."""
        if self.n_places == 0:
            return -1
        return int(np.argmax(self.log_posterior[1:]))

    @property
    def best_probability(self) -> float:
        """Smoothed posterior of :attr:`best_place` (0.0 if there are no places)."""
        b = self.best_place
        return 0.0 if b < 0 else float(self.posterior[1 + b])

    @property
    def new_place_probability(self) -> float:
        """Smoothed posterior of the new-place hypothesis."""
        return float(self.posterior[0])

    @property
    def best_log_odds(self) -> float:
        """Unsmoothed log(p / (1 - p)) of :attr:`best_place` vs all other hypotheses
        (-inf if there are no places)."""
        b = self.best_place
        if b < 0:
            return -np.inf
        return log_odds(self.log_posterior, 1 + b)
