"""FAB-MAP 2.0 inverted-index kernels (ALGORITHMS.md section 12).

Postings live in one int32 pool: word q owns ``pool[start[q] : start[q] + count[q]]`` (the
place ids with Lz_q = 1). A query visits only the postings of its observed words and of the
tree children of those words, accumulating per-place corrections into a scratch array that
the caller resets afterwards (only the touched entries, so a query costs O(postings visited)
and not O(n_places)).
"""

import math

from . import jit


def _query_terms(words, z, kparent, child_indptr, child_indices, d2, d3, d4, qs, ws):
    """The (word, delta) pairs of one query: every place in word ``qs[t]``'s postings gains
    ``ws[t]``.

    Parameters
    ----------
    words : ndarray of int64, shape (n_obs,)
        Observed words (z_q = 1).
    z : ndarray of uint8, shape (V,)
        The query.
    kparent : ndarray of int64, shape (V,)
        Parent word, the word itself for a root (then d3 == d4, so the choice is moot).
    child_indptr : ndarray of int64, shape (V + 1,); child_indices : ndarray of int64
        Tree children of each word (CSR); empty under naive Bayes (d2 = 0 there).
    d2, d3, d4 : ndarray of float64, shape (V,)
        Per-word deltas.
    qs : ndarray of int64, shape (>= n_obs + V,); ws : ndarray of float64, same shape
        Output: the pairs (an observed word's d4 or d3, then d2 of each unobserved child).

    Returns
    -------
    m : int
        Number of pairs written.
    """
    m = 0
    for t in range(words.size):
        q = words[t]
        qs[m] = q
        ws[m] = d4[q] if z[kparent[q]] != 0 else d3[q]
        m += 1
        for cc in range(child_indptr[q], child_indptr[q + 1]):
            c = child_indices[cc]
            if z[c] == 0:
                qs[m] = c
                ws[m] = d2[c]
                m += 1
    return m


def _accumulate(qs, ws, m, start, count, pool, acc, mark, touched):
    """Corrections of every place touched by one query's (word, delta) pairs.

    Parameters
    ----------
    qs, ws, m
        The pairs from :func:`_query_terms`.
    start, count : ndarray of int64, shape (V,)
        Posting segment of each word in ``pool``.
    pool : ndarray of int32
        Place ids.
    acc : ndarray of float64, shape (>= n_places,)
        Scratch: on return acc[i] holds the correction of each touched place i.
    mark : ndarray of uint8, shape (>= n_places,)
        Scratch, all 0 on entry; on return 1 exactly at the touched places.
    touched : ndarray of int32, shape (>= n_places,)
        On return ``touched[:n_touched]`` lists the touched places (first-touch order).

    Returns
    -------
    n_touched : int
    visited : int
        Postings visited (the cost of the query).
    """
    n_t = 0
    visited = 0
    for t in range(m):
        q = qs[t]
        w = ws[t]
        s = start[q]
        visited += count[q]
        for j in range(s, s + count[q]):
            i = pool[j]
            if mark[i] == 0:
                mark[i] = 1
                touched[n_t] = i
                n_t += 1
                acc[i] = w
            else:
                acc[i] += w
    return n_t, visited


def _top_untouched(order, valid, mark, k, out):
    """First ``k`` places of ``order`` that are valid and untouched; returns how many."""
    n = 0
    if k <= 0:
        return 0
    for j in range(order.size):
        i = order[j]
        if valid[i] != 0 and mark[i] == 0:
            out[n] = i
            n += 1
            if n == k:
                break
    return n


_query_terms_jit = jit(_query_terms)
_accumulate_jit = jit(_accumulate)
_top_untouched_jit = jit(_top_untouched)


def _dense_scores(qs, ws, m, start, count, pool, defaults, n, out):
    """Scores of all ``n`` places into ``out[:n]``: defaults plus the query's corrections.

    The sums of :func:`_accumulate` without first-touch bookkeeping: the cheaper path when
    a query touches most places (common words).
    """
    for i in range(n):
        out[i] = defaults[i]
    for t in range(m):
        q = qs[t]
        w = ws[t]
        for j in range(start[q], start[q] + count[q]):
            out[pool[j]] += w


def _top_k_lse(scores, n, k, top_ids, top_scores):
    """Top ``k`` of ``scores[:n]`` (best first, ties: lower index first) and their logsumexp.

    Returns (number of top entries filled, logsumexp of scores[:n]).
    """
    m = 0
    mx = -math.inf
    for i in range(n):
        s = scores[i]
        if s > mx:
            mx = s
        if k > 0 and (m < k or s > top_scores[m - 1]):
            # insert after every entry >= s (earlier indices win ties)
            pos = m if m < k else k - 1
            while pos > 0 and top_scores[pos - 1] < s:
                if pos < k:
                    top_scores[pos] = top_scores[pos - 1]
                    top_ids[pos] = top_ids[pos - 1]
                pos -= 1
            top_scores[pos] = s
            top_ids[pos] = i
            if m < k:
                m += 1
    if n == 0 or not math.isfinite(mx):
        return m, mx
    acc = 0.0
    for i in range(n):
        acc += math.exp(scores[i] - mx)
    return m, mx + math.log(acc)


_dense_scores_jit = jit(_dense_scores)
_top_k_lse_jit = jit(_top_k_lse)
