"""FAB-MAP 1.0 log-likelihood kernels (Chow-Liu and naive Bayes share one kernel).

The caller precomputes, per word q, the 8-entry table
``tables[q, z_q, z_parent, s] = p(z_q | e_q = s, z_parent)`` (ALGORITHMS.md section 10; a root
or a naive-Bayes word ignores ``z_parent``), and a parent index array where a root points at
itself. Then for place i::

    l_i = sum_q log(T[q, z_q, z_pq, 0] * (1 - pi_iq) + T[q, z_q, z_pq, 1] * pi_iq)

with pi_iq = p(e_q = 1 | L_i). The kernel accumulates the sum of logs as the log of running
products (see the comment in :func:`_log_likelihood`).
"""
import numpy as np
from numba import prange

from . import jit

_TINY = 1e-150


def _log_likelihood(Z, parent, tables, models):
    """Log-likelihood of each query under each place model.

    Parameters
    ----------
    Z : ndarray of uint8, shape (n_query, V)
        Binary queries.
    parent : ndarray of int64, shape (V,)
        Parent word of each word, the word itself for a root.
    tables : ndarray of float64, shape (V, 2, 2, 2)
        p(z_q = a | e_q = s, z_parent = b) at ``[q, a, b, s]``.
    models : ndarray of float64, shape (n_places, V)
        p(e_q = 1 | L_i).

    Returns
    -------
    ndarray of float64, shape (n_query, n_places)
    """
    n_query, V = Z.shape
    n_places = models.shape[0]
    out = np.empty((n_query, n_places), dtype=np.float64)
    t0 = np.empty(V, dtype=np.float64)
    t1 = np.empty(V, dtype=np.float64)
    for k in range(n_query):
        # the query fixes (z_q, z_parent) per word: 2 of the 8 table entries matter
        for q in range(V):
            a = Z[k, q]
            b = Z[k, parent[q]]
            t0[q] = tables[q, a, b, 0]
            t1[q] = tables[q, a, b, 1]
        for i in prange(n_places):
            # Multiply factors (each in [0, 1]) and take one log per run instead of one per
            # word: ~10x faster, same value up to rounding (~1e-15 relative). Runs are cut
            # before the product can underflow: it never goes below 1e-150 * 1e-150.
            acc = 0.0
            prod = 1.0
            for q in range(V):
                pi = models[i, q]
                f = t0[q] * (1.0 - pi) + t1[q] * pi
                if f < _TINY:
                    acc += np.log(f)
                else:
                    prod *= f
                    if prod < _TINY:
                        acc += np.log(prod)
                        prod = 1.0
            out[k, i] = acc + np.log(prod)
    return out


_log_likelihood_serial = jit(_log_likelihood)
_log_likelihood_parallel = jit(_log_likelihood, parallel=True)
