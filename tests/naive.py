"""Slow, literal reference implementations used to check fabplace's fast code.

Everything here is written from the formulas in ALGORITHMS.md sections 9-11 with plain Python
loops or plain NumPy, independently of the library's code paths.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np


# ----------------------------------------------------------------------------- Chow-Liu
def mutual_information_bruteforce(X):
    """MI (nats) of every pair of columns, one pair at a time, raw frequencies, 0 ln 0 = 0."""
    X = np.asarray(X).astype(bool)
    N, V = X.shape
    out = np.zeros((V, V))
    for a in range(V):
        for b in range(V):
            if a == b:
                continue
            mi = 0.0
            for s in (False, True):
                for t in (False, True):
                    pst = np.count_nonzero((X[:, a] == s) & (X[:, b] == t)) / N
                    ps = np.count_nonzero(X[:, a] == s) / N
                    pt = np.count_nonzero(X[:, b] == t) / N
                    if pst > 0:
                        mi += pst * math.log(pst / (ps * pt))
            out[a, b] = mi
    return out


def mutual_information_openfabmap(X):
    """openFABMAP's ``calcMutInfo``: raw joint frequencies with *smoothed* marginals
    (0.98 n / N + 0.01), so values can differ from the textbook MI."""
    X = np.asarray(X).astype(np.float64)
    N, V = X.shape
    n1 = X.sum(0)
    n11 = X.T @ X
    P = {1: 0.98 * n1 / N + 0.01}
    P[0] = 1.0 - P[1]
    joint = {(1, 1): n11 / N, (1, 0): (n1[:, None] - n11) / N, (0, 1): (n1[None, :] - n11) / N}
    joint[(0, 0)] = (N - n1[:, None] - n1[None, :] + n11) / N
    mi = np.zeros((V, V))
    for (s, t), j in joint.items():
        with np.errstate(divide="ignore", invalid="ignore"):
            mi += np.where(j > 0, j * np.log(j / (P[s][:, None] * P[t][None, :])), 0.0)
    np.fill_diagonal(mi, 0.0)
    return mi


def log_joint_bruteforce(z, parent, p, c1, c0):
    """log p(z) under a tree, word by word (parent -1 = root)."""
    total = 0.0
    for q in range(len(z)):
        if parent[q] < 0:
            pq1 = p[q]
        else:
            pq1 = c1[q] if z[parent[q]] else c0[q]
        f = pq1 if z[q] else 1.0 - pq1
        total += math.log(f) if f > 0 else -math.inf
    return total


def random_tree_parents(V, rng):
    """Random tree over 0..V-1 rooted at a random node, as a parent array (-1 = root)."""
    perm = rng.permutation(V)
    parent = np.full(V, -1, dtype=np.int64)
    for k in range(1, V):
        parent[perm[k]] = perm[rng.integers(0, k)]
    return parent


def sample_tree_data(parent, n, rng, *, p_root=0.5, flip=0.1):
    """Binary data from a tree: the root is Bernoulli(p_root), each child copies its parent
    and flips it with probability ``flip`` (strong dependencies for small flip)."""
    V = parent.size
    order = bfs_order(parent)
    X = np.zeros((n, V), dtype=np.uint8)
    for q in order:
        if parent[q] < 0:
            X[:, q] = rng.random(n) < p_root
        else:
            X[:, q] = X[:, parent[q]] ^ (rng.random(n) < flip)
    return X


def bfs_order(parent):
    children = [[] for _ in range(parent.size)]
    roots = []
    for q, pq in enumerate(parent):
        (roots if pq < 0 else children[pq]).append(q)
    order, queue = [], deque(roots)
    while queue:
        u = queue.popleft()
        order.append(u)
        queue.extend(children[u])
    return order


def undirected_edges(parent):
    return {tuple(sorted((int(q), int(pq)))) for q, pq in enumerate(parent) if pq >= 0}


# ----------------------------------------------------------------------------- FAB-MAP
def p_z_given_e(a, s, pzge, pzgne):
    """p(z = a | e = s) of the detector model."""
    p1 = pzge if s == 1 else pzgne
    return p1 if a == 1 else 1.0 - p1


def term_bruteforce(q, a, b, s, *, parent, p, c1, c0, pzge, pzgne, model):
    """p(z_q = a | e_q = s, z_parent = b) from ALGORITHMS.md section 10 (scalars)."""
    if model == "naive_bayes" or parent[q] < 0:
        return p_z_given_e(a, s, pzge[q], pzgne[q])
    pa = p[q] if a == 1 else 1.0 - p[q]
    pna = 1.0 - pa
    cond1 = c1[q] if b == 1 else c0[q]  # p(z_q = 1 | z_p = b)
    cond_a = cond1 if a == 1 else 1.0 - cond1
    cond_na = 1.0 - cond_a
    alpha = pa * p_z_given_e(1 - a, s, pzge[q], pzgne[q]) * cond_na
    beta = pna * p_z_given_e(a, s, pzge[q], pzgne[q]) * cond_a
    return beta / (alpha + beta)


def fabmap_loglik_bruteforce(z, pi, *, parent, p, c1, c0, pzge, pzgne, model):
    """log p(z | L) = sum_q log sum_s p(z_q | e_q = s, z_pq) p(e_q = s | L), word by word."""
    total = 0.0
    for q in range(len(z)):
        b = int(z[parent[q]]) if parent[q] >= 0 else 0
        f = 0.0
        for s in (0, 1):
            pe = pi[q] if s == 1 else 1.0 - pi[q]
            f += term_bruteforce(q, int(z[q]), b, s, parent=parent, p=p, c1=c1, c0=c0,
                                 pzge=pzge, pzgne=pzgne, model=model) * pe
        total += math.log(f) if f > 0 else -math.inf
    return total


def location_model_bruteforce(prior, observations, pzge, pzgne):
    """Recursive naive update pi <- p(z|e=1) pi / (p(z|e=1) pi + p(z|e=0) (1 - pi)), word by word."""
    pi = [float(x) for x in prior]
    for z in observations:
        for q in range(len(pi)):
            a = p_z_given_e(int(z[q]), 1, pzge[q], pzgne[q])
            b = p_z_given_e(int(z[q]), 0, pzge[q], pzgne[q])
            pi[q] = a * pi[q] / (a * pi[q] + b * (1.0 - pi[q]))
    return np.array(pi)


def fabmap_loglik_numpy(Z, parent_self, tables, models):
    """Vectorised reference: l[k, i] = sum_q log(T0 (1 - pi) + T1 pi) with a gather per query."""
    Z = np.asarray(Z, dtype=np.intp)
    q = np.arange(Z.shape[1])
    out = np.empty((Z.shape[0], models.shape[0]))
    for k in range(Z.shape[0]):
        t0 = tables[q, Z[k], Z[k, parent_self], 0]
        t1 = tables[q, Z[k], Z[k, parent_self], 1]
        with np.errstate(divide="ignore"):
            out[k] = np.log(t0 * (1.0 - models) + t1 * models).sum(axis=1)
    return out


def place_loglik_bruteforce(z, place_obs, tree, *, pzge, pzgne, model="chow_liu"):
    """log p(z | L) for a place seen once as ``place_obs`` (None = mean-field new place).

    The place's location model is :func:`location_model_bruteforce` from the tree's
    marginals; the mean-field new place uses the marginals themselves (ALGORITHMS.md 11).
    """
    V = len(z)
    pzge, pzgne = [pzge] * V, [pzgne] * V
    prior = tree.p_
    pi = prior if place_obs is None else location_model_bruteforce(prior, [place_obs], pzge, pzgne)
    return fabmap_loglik_bruteforce(z, pi, parent=tree.parent_, p=tree.p_,
                                    c1=tree.p_given_parent_present_, c0=tree.p_given_parent_absent_,
                                    pzge=pzge, pzgne=pzgne, model=model)


def fabmap_posteriors_bruteforce(Z, tree, *, places=None, training=None, pzge=0.39, pzgne=0.005,
                                 model="chow_liu", smoothing=0.99):
    """Smoothed posteriors over [new place, places] for each row of Z, one term at a time.

    ``places=None`` is openFABMAP's "all" mode: row i is compared with rows 0..i-1 of Z (the
    rest of its row is 0; n_places = n_query, as in openFABMAP's outputs). ``training`` rows give the sampled new place (the mean over all
    of them, in probability); None gives the mean-field new place. Smoothing as openFABMAP:
    p = smoothing * softmax(loglik) + (1 - smoothing) / n_hypotheses.

    Returns
    -------
    ndarray of float64, shape (n_query, 1 + n_places)
    """
    Z = np.asarray(Z)
    n = Z.shape[0]
    out = np.zeros((n, 1 + (n if places is None else len(places))))
    for i, z in enumerate(Z):
        refs = Z[:i] if places is None else places
        if training is None:
            new = place_loglik_bruteforce(z, None, tree, pzge=pzge, pzgne=pzgne, model=model)
        else:
            terms = [place_loglik_bruteforce(z, t, tree, pzge=pzge, pzgne=pzgne, model=model)
                     for t in training]
            top = max(terms)
            new = top + math.log(sum(math.exp(t - top) for t in terms) / len(terms))
        ll = [new] + [place_loglik_bruteforce(z, r, tree, pzge=pzge, pzgne=pzgne, model=model)
                      for r in refs]
        top = max(ll)
        w = [math.exp(v - top) for v in ll]
        out[i, : len(ll)] = [smoothing * x / sum(w) + (1.0 - smoothing) / len(ll) for x in w]
    return out
