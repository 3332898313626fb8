"""openFABMAP's approximate FAB-MAP 1.0 likelihoods: the integer look-up table (LUT) and the
fast bail-out (FBO, ALGORITHMS.md section 13).

Both kernels work on *state codes* of the location models: ``codes[i, q]`` is 1 where
pi_iq equals the one-image value after seeing word q (``pi1[q]``), 0 where it equals the
value after not seeing it (``pi0[q]``) and 2 otherwise; ``binary[i]`` is 1 when a place has
no code 2. openFABMAP only knows one-image places (every code 0 or 1); rows with code 2
(places updated with more observations) are evaluated from ``models`` directly, with the
same approximation applied term by term.

Shared inputs: ``Z`` uint8 (n_query, V) queries; ``parent`` int64 (V,) with a root pointing
at itself; ``tables`` float64 (V, 2, 2, 2) with ``tables[q, a, b, s] = p(z_q = a | e_q = s,
z_parent = b)`` (fabplace.fabmap._term_tables); ``models`` float64 (n_places, V).
"""
import math

import numpy as np
from numba import prange

from . import jit


def _qlog(f, scale):
    """openFABMAP's LUT entry ``-(int)(log(f) * 10^precision)``: truncation toward zero."""
    return -np.int64(math.log(f) * scale)


def _safe_log(f):
    if f > 0.0:
        return math.log(f)
    return -np.inf


_qlog = jit(_qlog)
_safe_log = jit(_safe_log)


def _lut_log_likelihood(Z, parent, tables, itable, impossible, codes, binary, models, scale,
                        inv_scale):
    """LUT log-likelihood: ``-10^-precision * sum_q table[q, z_q, z_pq, Lz_iq]``.

    Parameters
    ----------
    Z, parent, tables, models
        See the module docstring.
    itable : ndarray of int64, shape (V, 2, 2, 2)
        ``itable[q, a, b, c] = -(int)(10^precision * log p(z_q = a | z_parent = b, Lz = c))``
        for the one-image states c (0 where the probability is 0).
    impossible : ndarray of uint8, shape (V, 2, 2, 2)
        1 where that probability is 0 (the place then gets -inf).
    codes : ndarray of uint8, shape (n_places, V)
        State codes (place-major); only read for binary rows.
    binary : ndarray of uint8, shape (n_places,)
    scale, inv_scale : float
        10^precision and 10^-precision (openFABMAP multiplies by the latter at the end).

    Returns
    -------
    ndarray of float64, shape (n_query, n_places)
    """
    n_query, V = Z.shape
    n = codes.shape[0]
    out = np.empty((n_query, n), dtype=np.float64)
    dl = np.empty(V, dtype=np.int64)
    ta = np.empty(V, dtype=np.float64)
    tb = np.empty(V, dtype=np.float64)
    imp0 = np.empty(V, dtype=np.int64)
    imp1 = np.empty(V, dtype=np.int64)
    for k in range(n_query):
        # the query fixes (z_q, z_pq): a binary place's sum is base + sum_q Lz_iq * dl_q,
        # exactly openFABMAP's integer sum (integer addition is associative)
        base = np.int64(0)
        n0 = 0
        n1 = 0
        for q in range(V):
            a = Z[k, q]
            b = Z[k, parent[q]]
            e0 = itable[q, a, b, 0]
            base += e0
            dl[q] = itable[q, a, b, 1] - e0
            ta[q] = tables[q, a, b, 0]
            tb[q] = tables[q, a, b, 1]
            if impossible[q, a, b, 0]:
                imp0[n0] = q
                n0 += 1
            if impossible[q, a, b, 1]:
                imp1[n1] = q
                n1 += 1
        for i in prange(n):
            if binary[i]:
                s = base
                for q in range(V):
                    # AND with the 0 / all-ones mask: an integer reduction LLVM vectorises
                    # (2x faster than multiplying by the code)
                    s += dl[q] & -np.int64(codes[i, q])
                val = -inv_scale * np.float64(s)
                for t in range(n0):
                    if codes[i, imp0[t]] == 0:
                        val = -np.inf
                for t in range(n1):
                    if codes[i, imp1[t]] == 1:
                        val = -np.inf
            else:
                s = np.int64(0)
                dead = False
                for q in range(V):
                    pi = models[i, q]
                    f = ta[q] * (1.0 - pi) + tb[q] * pi
                    if f > 0.0:
                        s += _qlog(f, scale)
                    else:
                        dead = True
                val = -np.inf if dead else -inv_scale * np.float64(s)
            out[k, i] = val
    return out


def _bennett(v, m, delta):
    """openFABMAP's bail-out bound B(delta) for variance sum v and maximum term m.

    NaN when v or m is 0, which is what openFABMAP's 0/0 gives (its bisection then returns
    bisection_start / 2^(iterations + 1)).
    """
    if v == 0.0 or m == 0.0:
        return np.nan
    dmonv = delta * m / v
    f = math.log(dmonv + math.sqrt(dmonv * dmonv + 1.0))  # asinh, written as openFABMAP does
    return math.exp((v / (m * m)) * (math.cosh(f) - 1.0 - dmonv * f))


def _bisection_bracket(v, m, psgd, start, iterations):
    """Final bracket (left, right) of openFABMAP's bisection for B(delta) = psgd on
    [0, start]; B(left) > psgd throughout (B decreases in delta)."""
    left = 0.0
    right = start
    left_val = _bennett(v, m, left) - psgd
    for _ in range(iterations):
        mid = (left + right) * 0.5
        mid_val = _bennett(v, m, mid) - psgd
        if left_val * mid_val > 0.0:
            left = mid
            left_val = mid_val
        else:
            right = mid
    return left, right


def _limit_bisection(v, m, psgd, start, iterations):
    """delta with B(delta) = psgd, by bisection over [0, start] (openFABMAP's limitbisection)."""
    left, right = _bisection_bracket(v, m, psgd, start, iterations)
    return (right + left) * 0.5


_bennett = jit(_bennett)
_bisection_bracket = jit(_bisection_bracket)
_limit_bisection = jit(_limit_bisection)


def _fbo_log_likelihood(Z, parent, tables, ltab, dtab, cand_q, cand_s, pvar, codes_t, binary,
                        models, log_rt, psgd, start, iterations):
    """Fast bail-out log-likelihoods (openFABMAP ``FabMapFBO::getLikelihoods``).

    Parameters
    ----------
    Z, parent, tables, models
        See the module docstring.
    ltab : ndarray of float64, shape (V, 2, 2, 2)
        ``log p(z_q = a | z_parent = b, Lz = c)`` at ``[q, a, b, c]`` for the one-image
        states c.
    dtab : ndarray of float64, shape (V, 2, 2)
        Spread d_q = ltab[..., 1] - ltab[..., 0] (0 where a state cannot occur).
    cand_q, cand_s : ndarray of int64, shape (4 V,)
        Every (word, 2 z_q + z_pq) pair sorted by p(z_q | z_pq) then word: keeping the pairs
        that match the query gives openFABMAP's word order (a stable sort by
        informativeness) in O(V).
    pvar : ndarray of float64, shape (V,)
        p_q - p_q^2 with p_q = p(z_q = 1), for the variance term.
    codes_t : ndarray of uint8, shape (V, >= n_places)
        State codes, word-major (the word loop then reads contiguous memory).
    binary : ndarray of uint8, shape (n_places,)
    log_rt : float
        ln(rejection threshold) < 0.
    psgd, start : float; iterations : int
        Bisection target P_sGd, search interval [0, start] and number of halvings.

    Returns
    -------
    ndarray of float64, shape (n_query, n_places)
        Surviving places get their log-likelihood (summed in bail-out order), bailed-out
        places get best + ln(rejection threshold).
    """
    n_query, V = Z.shape
    n = binary.shape[0]
    n_cand = cand_q.shape[0]
    out = np.empty((n_query, n), dtype=np.float64)
    floor = -log_rt
    for k in prange(n_query):
        ta = np.empty(V, dtype=np.float64)
        tb = np.empty(V, dtype=np.float64)
        lt0 = np.empty(V, dtype=np.float64)
        lt1 = np.empty(V, dtype=np.float64)
        dq = np.empty(V, dtype=np.float64)
        state = np.empty(V, dtype=np.int64)
        for q in range(V):
            a = Z[k, q]
            b = Z[k, parent[q]]
            state[q] = 2 * a + b
            ta[q] = tables[q, a, b, 0]
            tb[q] = tables[q, a, b, 1]
            lt0[q] = ltab[q, a, b, 0]
            lt1[q] = ltab[q, a, b, 1]
            dq[q] = dtab[q, a, b]
        # most informative (least probable given the parent) first; ties in word order
        order = np.empty(V, dtype=np.int64)
        j = 0
        for t in range(n_cand):
            q = cand_q[t]
            if cand_s[t] == state[q]:
                order[j] = q
                j += 1
        vs = np.empty(V, dtype=np.float64)
        ms = np.empty(V, dtype=np.float64)
        vacc = 0.0
        macc = 0.0
        for j in range(V - 1, -1, -1):
            # statistics of the words from j to the end (word j included, as in openFABMAP)
            q = order[j]
            d = dq[q]
            vacc += d * d * 2.0 * pvar[q]
            macc = max(macc, abs(d))
            vs[j] = vacc
            ms[j] = macc
        all_binary = True
        for i in range(n):
            if not binary[i]:
                all_binary = False
        # survivors and their running sums, kept compacted (contiguous reads)
        surv = np.arange(n)
        lik = np.zeros(n, dtype=np.float64)
        ns = n
        best = -np.inf
        at_floor = False
        have_bracket = False
        left = 0.0
        delta_b = 0.0
        for j in range(V):
            q = order[j]
            best = -np.inf
            worst = np.inf
            l0 = lt0[q]
            l1 = lt1[q]
            if all_binary:  # the usual case: no per-place branch, a select per term
                for t in range(ns):
                    x = lik[t] + (l1 if codes_t[q, surv[t]] == 1 else l0)
                    lik[t] = x
                    best = max(best, x)
                    worst = min(worst, x)
            else:
                for t in range(ns):
                    i = surv[t]
                    if binary[i]:
                        term = l1 if codes_t[q, i] == 1 else l0
                    else:
                        pi = models[i, q]
                        term = _safe_log(ta[q] * (1.0 - pi) + tb[q] * pi)
                    x = lik[t] + term
                    lik[t] = x
                    best = max(best, x)
                    worst = min(worst, x)
            if ns <= 1:
                continue
            if at_floor:
                delta = floor
            else:
                # vs and ms only shrink along the order and B grows with both (and falls
                # with delta), so every bisection decision that sent `right` down stays
                # the same; if B still exceeds psgd at the previous final `left`, so do the
                # others and the bisection would end in the same bracket: one evaluation
                # instead of iterations + 1
                if not (have_bracket and _bennett(vs[j], ms[j], left) - psgd > 0.0):
                    left, right = _bisection_bracket(vs[j], ms[j], psgd, start, iterations)
                    delta_b = (right + left) * 0.5
                    have_bracket = True
                delta = delta_b
                if delta <= floor:
                    # for the same reason the bisection cannot rise above the floor again
                    at_floor = True
                    delta = floor
            if not (best - worst > delta):
                continue  # nobody to drop
            w = 0
            for t in range(ns):
                if not (best - lik[t] > delta):
                    surv[w] = surv[t]
                    lik[w] = lik[t]
                    w += 1
            ns = w
        bailed = best + log_rt
        for i in range(n):
            out[k, i] = bailed
        for t in range(ns):
            out[k, surv[t]] = lik[t]
    return out


_lut_log_likelihood_serial = jit(_lut_log_likelihood)
_lut_log_likelihood_parallel = jit(_lut_log_likelihood, parallel=True)
_fbo_log_likelihood_serial = jit(_fbo_log_likelihood)
_fbo_log_likelihood_parallel = jit(_fbo_log_likelihood, parallel=True)
