"""Self-organising map kernels (online Kohonen training, best-matching units).

Plain Python functions compiled with :func:`fabplace._kernels.jit`; ``kernel.py_func`` is
the same code run by the interpreter. Private: call through
:class:`fabplace.clustering.SelfOrganizingMap`.

Schedules (global step ``t = 0 .. n_total - 1``, ``f = t / max(n_total - 1, 1)``)::

    eta(t)   = lr0  * (lr_end  / lr0 ) ** f
    sigma(t) = sig0 * (sig_end / sig0) ** f
    h_cj(t)  = exp(-g_cj^2 / (2 sigma(t)^2))
    w_j     <- w_j + eta(t) * h_cj(t) * (x - w_j)

with ``c`` the best-matching unit of ``x`` (smallest squared Euclidean distance, ties to
the lowest neuron index) and ``g_cj^2`` the squared grid distance.
"""
import math

import numpy as np

from . import jit


def _nearest_unit(X, i, W):
    """(index, squared Euclidean distance) of the unit of ``W`` nearest to ``X[i]``; ties go
    to the lowest index."""
    best = -1
    best_d = np.inf
    for j in range(W.shape[0]):
        s = 0.0
        for a in range(X.shape[1]):
            diff = X[i, a] - W[j, a]
            s += diff * diff
        if s < best_d:
            best_d = s
            best = j
    return best, best_d


_nearest_unit = jit(_nearest_unit)


def _bmu(X, W, idx, dist):
    """Best-matching unit of every row of ``X``.

    X : (N, D) float64, W : (M, D) float64, idx : (N,) int64 out (ties -> lowest index),
    dist : (N,) float64 out, the Euclidean distance to that unit.
    """
    for i in range(X.shape[0]):
        best, best_d = _nearest_unit(X, i, W)
        idx[i] = best
        dist[i] = math.sqrt(best_d)


_bmu = jit(_bmu)


def _train_epoch(X, W, grid_d2, order, t0, n_total, lr0, lr_end, sig0, sig_end):
    """One pass of online Kohonen updates over ``X[order]``, updating ``W`` in place.

    X : (N, D) float64, W : (M, D) float64 in/out, grid_d2 : (M, M) float64 squared grid
    distances, order : (n,) int64 sample indices, t0 : global step of ``order[0]``,
    n_total : total steps of the whole training; schedules as in the module docstring.
    """
    d = X.shape[1]
    m = W.shape[0]
    denom = max(n_total - 1, 1)
    for step in range(order.shape[0]):
        i = order[step]
        f = (t0 + step) / denom
        lr = lr0 * (lr_end / lr0) ** f
        sig = sig0 * (sig_end / sig0) ** f
        best, _ = _nearest_unit(X, i, W)
        inv = 1.0 / (2.0 * sig * sig)
        for j in range(m):
            g = lr * math.exp(-grid_d2[best, j] * inv)
            for a in range(d):
                W[j, a] += g * (X[i, a] - W[j, a])


_train_epoch = jit(_train_epoch)
