"""Distances between global descriptors (paper A; ALGORITHMS.md section 7).

Conventions follow ``scipy.spatial.distance.cdist`` (and MATLAB ``pdist``):

- ``"euclidean"``: ``||a - b||_2``
- ``"cosine"``: ``1 - a.b / (||a|| ||b||)``
- ``"correlation"``: ``1 - (a - mean a).(b - mean b) / (||a - mean a|| ||b - mean b||)``

Result matrices are ``(n_query, n_database)``: one row per query, as everywhere in
fabplace. Fourier Signature matrices must be flattened first (``compute`` already
returns them flat).
"""
from __future__ import annotations

import logging

import numpy as np

from ..choices import METRICS  # the metric names, declared once there
from ..validation import check_choice, check_matrix

logger = logging.getLogger(__name__)

__all__ = ["METRICS", "check_metric", "pairwise_distances", "nearest"]


#: Distance given to a pair whose cosine / correlation is undefined (ALGORITHMS.md
#: section 7: "the maximum distance (1 for cosine and correlation)"; 1 is also the
#: distance of orthogonal / uncorrelated vectors).
UNDEFINED_DISTANCE = 1.0


def check_metric(metric) -> str:
    """Validate a distance name: one of :data:`METRICS`.

    Returns
    -------
    str

    Raises
    ------
    ValueError
        Any other value.
    """
    return check_choice("metric", metric, METRICS)


def _unit_rows(x: np.ndarray, centre: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rows scaled to unit norm (after centring) and a mask of degenerate rows.

    Degenerate means exactly zero (cosine) or exactly constant (correlation); those
    tests are exact, so tiny but genuine vectors keep their (scale-invariant) distance.
    """
    if x.shape[1] == 0:
        return x.copy(), np.ones(x.shape[0], dtype=bool)
    if centre:
        bad = np.ptp(x, axis=1) == 0
        x = x - x.mean(axis=1, keepdims=True)
    else:
        bad = ~np.any(x != 0, axis=1)
    # scale by the max first so the norm cannot underflow/overflow
    peak = np.max(np.abs(x), axis=1, keepdims=True)
    peak[bad] = 1.0
    y = x / peak
    norm = np.sqrt(np.einsum("ij,ij->i", y, y))[:, None]
    norm[bad] = 1.0
    y = y / norm
    y[bad] = 0.0
    return y, bad


def pairwise_distances(A, B, metric: str = "euclidean") -> np.ndarray:
    """All distances between the rows of ``A`` (queries) and of ``B`` (database).

    Parameters
    ----------
    A : array-like, shape (n, D)
        Query descriptors.
    B : array-like, shape (m, D)
        Database descriptors.
    metric : {"euclidean", "cosine", "correlation"}, default "euclidean"

    Returns
    -------
    ndarray of float64, shape (n, m)
        ``out[i, j] = d(A[i], B[j])``, equal to ``scipy.spatial.distance.cdist(A, B,
        metric)`` wherever that is defined. Cosine and correlation distances are clipped
        to ``[0, 2]``. Empty ``A`` or ``B`` give an empty ``(n, m)`` matrix.

    Raises
    ------
    ValueError
        Unknown metric, non-2-D inputs, different ``D``, NaN/inf values.
    TypeError
        Non-numeric (or boolean) inputs.

    Notes
    -----
    A cosine distance involving an all-zero vector, or a correlation distance involving
    a constant vector, is undefined (``cdist`` gives NaN). It is set to
    ``UNDEFINED_DISTANCE = 1.0`` and one warning per call is logged.
    """
    check_metric(metric)
    a = check_matrix(A, "A")
    b = check_matrix(B, "B")
    if a.shape[1] != b.shape[1]:
        raise ValueError(
            f"A and B must have the same number of columns D; got A {a.shape}, B {b.shape}"
        )
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        return np.zeros((n, m), dtype=np.float64)
    if metric == "euclidean":
        # direct differences (not the |a|^2+|b|^2-2ab expansion): identical rows give 0.
        # Imported here: scipy.spatial (with scipy.linalg) costs ~0.2 s at start-up, and the
        # descriptor package is loaded by every encoder, which never calls this.
        from scipy.spatial.distance import cdist

        return cdist(a, b, "euclidean")

    ua, bad_a = _unit_rows(a, centre=metric == "correlation")
    ub, bad_b = _unit_rows(b, centre=metric == "correlation")
    out = 1.0 - ua @ ub.T
    np.clip(out, 0.0, 2.0, out=out)
    if bad_a.any() or bad_b.any():
        out[bad_a, :] = UNDEFINED_DISTANCE
        out[:, bad_b] = UNDEFINED_DISTANCE
        what = "all-zero" if metric == "cosine" else "constant"
        logger.warning(
            "%s distance undefined for %s vectors (%d of %d query rows, %d of %d database "
            "rows); those distances set to %g",
            metric, what, int(bad_a.sum()), n, int(bad_b.sum()), m, UNDEFINED_DISTANCE,
        )
    return out


def nearest(query, database, metric: str = "euclidean"):
    """Nearest database entry of each query.

    Parameters
    ----------
    query : array-like, shape (D,) or (n, D)
    database : array-like, shape (m, D), m >= 1
    metric : {"euclidean", "cosine", "correlation"}, default "euclidean"

    Returns
    -------
    indices : int or ndarray of int64, shape (n,)
        Row of ``database`` with the smallest distance (ties: the smallest index).
        A scalar when ``query`` is 1-D.
    distances : float or ndarray of float64, shape (n,)
        The corresponding distances.

    Raises
    ------
    ValueError
        Empty database, mismatched ``D``, NaN/inf, unknown metric.
    """
    q = np.asarray(query)
    single = q.ndim == 1
    if single:
        q = q[None, :]
    db = np.asarray(database)
    if db.ndim == 2 and db.shape[0] == 0:
        raise ValueError(f"database is empty (shape {db.shape}); there is no nearest entry")
    dist = pairwise_distances(q, db, metric)
    if dist.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
    idx = np.argmin(dist, axis=1).astype(np.int64)
    best = dist[np.arange(dist.shape[0]), idx]
    if single:
        return int(idx[0]), float(best[0])
    return idx, best
