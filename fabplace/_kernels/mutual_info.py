"""Pairwise mutual information of binary variables and the Chow-Liu forest (private kernels).

Counts are integers: ``C[a, b]`` = number of rows where both ``a`` and ``b`` are 1. Every MI value
is computed by :func:`_pair_mi` (the same floating-point operations in every kernel), so the
spanning forest built on the fly agrees bit for bit with the dense MI matrix.
"""
import math

import numpy as np

from . import jit


def _pair_mi(n11, na1, nb1, N):
    """MI (nats) of one pair a < b from counts (the formula of _mutual_information_inplace)."""
    na0 = N - na1
    nb0 = N - nb1
    n10 = na1 - n11
    n01 = nb1 - n11
    n00 = N - na1 - nb1 + n11
    mi = 0.0
    # a cell count > 0 implies both of its marginals are > 0, so no division by zero
    if n11 > 0.0:
        mi += n11 * math.log(n11 * N / (na1 * nb1))
    if n10 > 0.0:
        mi += n10 * math.log(n10 * N / (na1 * nb0))
    if n01 > 0.0:
        mi += n01 * math.log(n01 * N / (na0 * nb1))
    if n00 > 0.0:
        mi += n00 * math.log(n00 * N / (na0 * nb0))
    mi /= N
    if mi < 0.0:
        mi = 0.0
    return mi


_pair_mi_jit = jit(_pair_mi)


def _mutual_information_inplace(C, n1, n_samples):
    """Overwrite the co-occurrence matrix ``C`` with the pairwise mutual information.

    Parameters
    ----------
    C : ndarray of float64, shape (V, V)
        ``C[a, b]`` = number of rows where both ``a`` and ``b`` are 1 (only the strict upper
        triangle is read). Overwritten, symmetric, with a zero diagonal.
    n1 : ndarray of float64, shape (V,)
        Number of rows where each variable is 1.
    n_samples : float
        Number of rows N.

    Notes
    -----
    MI_ab = sum_{s,t} p_st ln(p_st / (p_s p_t)) with raw frequencies and 0 ln 0 = 0, written
    with counts as (n_st / N) ln(n_st N / (n_s n_t)). Rounding can leave a tiny negative value
    for independent pairs, so the result is clipped at 0. Working in place saves one V x V array.
    """
    V = C.shape[0]
    N = n_samples
    for a in range(V):
        C[a, a] = 0.0
        na1 = n1[a]
        for b in range(a + 1, V):
            mi = _pair_mi_jit(C[a, b], na1, n1[b], N)
            C[a, b] = mi
            C[b, a] = mi
    return C


_mutual_information_inplace_jit = jit(_mutual_information_inplace)


def _sparse_cooccurrence(indptr, indices, C):
    """Add the pair counts of CSR rows to the upper triangle of ``C`` (a < b), in place.

    ``indices`` must be sorted within each row (canonical CSR). Cost: sum over rows of
    nnz_row * (nnz_row - 1) / 2 increments, far below the N V^2 of a dense product at the
    few-percent densities of bag-of-words data.
    """
    n = indptr.shape[0] - 1
    for r in range(n):
        lo = indptr[r]
        hi = indptr[r + 1]
        for i in range(lo, hi):
            a = indices[i]
            for j in range(i + 1, hi):
                C[a, indices[j]] += 1
    return C


_sparse_cooccurrence_jit = jit(_sparse_cooccurrence)


def _mirror_upper(C):
    """Copy the strict upper triangle of square ``C`` onto the lower one, in place (tiled)."""
    V = C.shape[0]
    T = 64
    for i0 in range(0, V, T):
        i1 = min(i0 + T, V)
        for j0 in range(i0, V, T):
            j1 = min(j0 + T, V)
            for i in range(i0, i1):
                for j in range(max(j0, i + 1), j1):
                    C[j, i] = C[i, j]
    return C


_mirror_upper_jit = jit(_mirror_upper)


def _edge_before(a1, b1, a2, b2):
    """Edge (a1, b1) precedes (a2, b2) lexicographically (each given as min, max)."""
    return a1 < a2 or (a1 == a2 and b1 < b2)


_edge_before_jit = jit(_edge_before)


def _prim_max_forest(C, n1, n_samples, threshold, link, link_mi):
    """Maximum-MI spanning forest by Prim's algorithm, MI computed on the fly from counts.

    Parameters
    ----------
    C : ndarray of integers, shape (V, V)
        Symmetric co-occurrence counts (diagonal ignored). Row ``u`` is read once, when ``u``
        joins the forest, so every pair's MI is computed exactly once.
    n1 : ndarray of float64, shape (V,)
        Number of rows where each word is 1.
    n_samples : float
        N.
    threshold : float
        Pairs with MI < threshold are not edges (then the result may be a forest).
    link : ndarray of int64, shape (V,)
        Output: the forest neighbour through which each word joined, -1 for the first word of
        each component.
    link_mi : ndarray of float64, shape (V,)
        Output: MI of the edge (word, link[word]); 0 where link is -1.

    Notes
    -----
    Edges are ordered strictly by (MI descending, then (min, max) endpoint pair ascending),
    the order in which networkx's Kruskal considers them (stable sort of the edges listed
    row by row). Under a strict total order the maximum spanning forest is unique, so Prim's
    algorithm returns exactly networkx's forest, ties included. A component is started at its
    lowest-index word. O(V^2) time, O(V) memory besides ``C``.
    """
    V = C.shape[0]
    N = n_samples
    done = np.zeros(V, dtype=np.bool_)
    for v in range(V):
        link[v] = -1
        link_mi[v] = 0.0
    start = 0
    u = -1
    for _ in range(V):
        if u < 0:
            # no candidate edge to the current component: a new one starts
            while done[start]:
                start += 1
            u = start
        done[u] = True
        nu = n1[u]
        nxt = -1
        nxt_w = 0.0
        nxt_a = 0
        nxt_b = 0
        for v in range(V):
            if done[v]:
                continue
            if u < v:
                w = _pair_mi_jit(float(C[u, v]), nu, n1[v], N)
                a = u
                b = v
            else:
                w = _pair_mi_jit(float(C[u, v]), n1[v], nu, N)
                a = v
                b = u
            lv = link[v]
            if w >= threshold:
                if lv < 0:
                    better = True
                elif w > link_mi[v]:
                    better = True
                elif w == link_mi[v]:
                    la = min(lv, v)
                    lb = max(lv, v)
                    better = _edge_before_jit(a, b, la, lb)
                else:
                    better = False
                if better:
                    link[v] = u
                    link_mi[v] = w
                    lv = u
            if lv < 0:
                continue
            # best candidate edge of the whole frontier, same strict order
            wv = link_mi[v]
            ea = min(lv, v)
            eb = max(lv, v)
            if nxt < 0 or wv > nxt_w or (wv == nxt_w and _edge_before_jit(ea, eb, nxt_a, nxt_b)):
                nxt = v
                nxt_w = wv
                nxt_a = ea
                nxt_b = eb
        u = nxt
    return link, link_mi


_prim_max_forest_jit = jit(_prim_max_forest)
