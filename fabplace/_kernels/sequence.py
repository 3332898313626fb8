"""Causal sequence alignment (SeqSLAM; ALGORITHMS.md section 18): numba loops only.

The public, validating entry points live in :mod:`fabplace.sequence`.
"""
from __future__ import annotations

import numba
import numpy as np

from . import jit


@jit
def _align_row(Z, last, length, velocities, out_score, out_velocity):
    """Best-aligned mean of ``Z`` along straight paths ending at row ``last``.

    ``Z`` (n_rows, n_map) holds contrast-normalised scores, 0 where a term does not exist.
    For every map column j and velocity v the path visits (last - k, round(j - v k)),
    k = 0..K-1 with K = min(length, last + 1); terms that fall off the map count 0 and the
    sum is divided by K (the same K for every j, so no column gains from a shorter path).
    """
    n_map = Z.shape[1]
    n_k = min(length, last + 1)
    for j in range(n_map):
        best = -np.inf
        best_v = 0.0
        for iv in range(velocities.shape[0]):
            v = velocities[iv]
            total = 0.0
            for k in range(n_k):
                jj = int(np.floor(j - v * k + 0.5))
                if 0 <= jj < n_map:
                    total += Z[last - k, jj]
            if total > best:
                best = total
                best_v = v
        out_score[j] = best / n_k
        out_velocity[j] = best_v


@jit(parallel=True)
def _align_all(Z, length, velocities, out_score, out_velocity):
    for i in numba.prange(Z.shape[0]):
        _align_row(Z, i, length, velocities, out_score[i], out_velocity[i])


@jit
def _abs_sums(X):
    """sum |X_i| per row, summed in the same order as :func:`_sad_row` sums differences (so a
    zero place against any query gives exactly -2)."""
    out = np.empty(X.shape[0])
    for i in range(X.shape[0]):
        t = 0.0
        for d in range(X.shape[1]):
            t += abs(X[i, d])
        out[i] = t
    return out


@jit
def _sad_row(q, mq, P, mp, out_row):
    """out_row[j] = -sum|q - P_j| / (0.5 (sum|q| + sum|P_j|)), in [-2, 0]; -2 if both are 0."""
    for j in range(P.shape[0]):
        t = 0.0
        for d in range(q.shape[0]):
            t += abs(q[d] - P[j, d])
        den = 0.5 * (mq + mp[j])
        out_row[j] = -t / den if den > 0.0 else -2.0


@jit(parallel=True)
def _neg_normalized_sad(Q, P, q_abs, p_abs, out):
    """Normalised SAD of every query row against every place row (parallel over queries);
    ``q_abs``, ``p_abs``: the rows' sums of absolute values."""
    for i in numba.prange(Q.shape[0]):
        _sad_row(Q[i], q_abs[i], P, p_abs, out[i])


@jit
def _neg_normalized_sad_serial(Q, P, q_abs, p_abs, out):
    """The same, on one thread: a single online query is not worth waking a thread pool
    (on a loaded machine the pool's start-up cost 100x the work)."""
    for i in range(Q.shape[0]):
        _sad_row(Q[i], q_abs[i], P, p_abs, out[i])


_CIRCULAR_BLOCK = 256  # places per block of running sums


@jit
def _sad_row_circular(q, mq, P, mp, width, out_row):
    """:func:`_sad_row` at the best circular shift of ``q``'s columns: ``q`` and the rows of
    ``P`` are images of ``width`` columns flattened row by row, and for each place the
    smallest SAD over the ``width`` shifts counts (a 360-degree panorama turned by a yaw is
    the same panorama with its columns rolled).

    Shift s compares column (c + s) mod width of ``q`` with column c of the place. Each image
    row of ``q`` is written out twice in a row (``q2``), so column c of the place meets
    ``q2[c : c + width]`` for all shifts at once: the innermost loop runs over the shifts,
    with one running sum per shift (independent, so it vectorises), and each sum adds its
    terms in the order of :func:`_sad_row` (shift 0 is its sum, bit for bit).
    """
    n_rows = q.shape[0] // width
    q2 = np.empty((n_rows, 2 * width))
    for r in range(n_rows):
        for c in range(width):
            q2[r, c] = q[r * width + c]
            q2[r, width + c] = q[r * width + c]
    # the places in blocks: the running sums take block x width floats, whatever the map size
    acc = np.empty((_CIRCULAR_BLOCK, width))
    for j0 in range(0, P.shape[0], _CIRCULAR_BLOCK):
        j1 = min(j0 + _CIRCULAR_BLOCK, P.shape[0])
        acc[:] = 0.0
        for r in range(n_rows):
            base = r * width
            qr = q2[r]
            for j in range(j0, j1):
                a = acc[j - j0]
                for c in range(width):
                    pc = P[j, base + c]
                    for sh in range(width):
                        a[sh] += abs(qr[c + sh] - pc)
        for j in range(j0, j1):
            best = np.inf
            for sh in range(width):
                if acc[j - j0, sh] < best:
                    best = acc[j - j0, sh]
            den = 0.5 * (mq + mp[j])
            out_row[j] = -best / den if den > 0.0 else -2.0


@jit(parallel=True)
def _neg_normalized_sad_circular(Q, P, q_abs, p_abs, width, out):
    """:func:`_neg_normalized_sad` at the best circular column shift of each pair."""
    for i in numba.prange(Q.shape[0]):
        _sad_row_circular(Q[i], q_abs[i], P, p_abs, width, out[i])


@jit
def _neg_normalized_sad_circular_serial(Q, P, q_abs, p_abs, width, out):
    for i in range(Q.shape[0]):
        _sad_row_circular(Q[i], q_abs[i], P, p_abs, width, out[i])
