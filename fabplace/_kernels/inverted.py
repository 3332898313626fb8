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


# ------------------------------------------------------------------------------------------
# one-observation kernels of the online loop (compare one frame, then add it): the same
# arithmetic as the array code of fabplace.fabmap2, fused so a frame costs a few calls
def _query_accumulate(words, z, kparent, child_indptr, child_indices, d2, d3, d4, qs, ws,
                      start, count, pool, acc, mark, touched):
    """:func:`_query_terms` then :func:`_accumulate` in one call.

    Returns (n_touched, visited, m): as :func:`_accumulate`, and the number of (word, delta)
    pairs left in ``qs`` / ``ws``.
    """
    m = _query_terms_jit(words, z, kparent, child_indptr, child_indices, d2, d3, d4, qs, ws)
    n_t, visited = _accumulate_jit(qs, ws, m, start, count, pool, acc, mark, touched)
    return n_t, visited, m


def _touched_into_dense(defaults, acc, mark, touched, n_t, n, out):
    """``out[:n]`` = every place's score (defaults, plus the correction where touched); the
    touched marks are cleared. Equal bit for bit to ``defaults[ids] + acc[ids]`` scattered
    into a copy of the defaults."""
    for i in range(n):
        out[i] = defaults[i]
    for t in range(n_t):
        i = touched[t]
        out[i] = defaults[i] + acc[i]
        mark[i] = 0


def _gather_touched(defaults, acc, touched, n_t, dbuf, sbuf):
    """Defaults and scores of the touched places, in touch order (marks are left set)."""
    for t in range(n_t):
        i = touched[t]
        dbuf[t] = defaults[i]
        sbuf[t] = defaults[i] + acc[i]


def _clear_marks(mark, touched, n_t):
    """Reset the scratch marks of the touched places."""
    for t in range(n_t):
        mark[touched[t]] = 0


def _append_place(z, place, start, cap, count, pool, pool_used, d1, fwd, fwd_used):
    """Append one place's postings, moving full segments to the end of the pool.

    Its words (ascending) are first written to ``fwd[fwd_used:]`` (the forward index; the
    caller leaves room for V of them). A full segment gets capacity
    max(count + 1, 2 * cap, 4) at ``pool_used`` (its postings copied in order), as the array
    code of ``fabplace.fabmap2`` grows them.

    Parameters
    ----------
    z : ndarray of uint8, shape (V,)
        The place's observation.
    place : int
        Its id.
    start, cap, count : ndarray of int64, shape (V,)
        Segment table (updated in place).
    pool : ndarray of int32
        Postings pool (updated in place).
    pool_used : int
        Used prefix of ``pool``.
    d1 : ndarray of float64, shape (V,)
    fwd : ndarray of int32, shape (>= fwd_used + V,)
        Forward index (updated in place).
    fwd_used : int

    Returns
    -------
    appended : bool
        False (no posting written) when the moved segments would not fit in ``pool``: the
        caller grows the pool and uses its general path.
    default : float
        Sum of d1 over the words in order from 0.0 (the sums ``np.bincount`` forms).
    pool_used : int
        The new used prefix.
    abandoned : int
        Capacity of the segments moved away (the pool's new waste).
    n_words : int
        Words written to ``fwd``.
    """
    nw = 0
    dflt = 0.0
    for q in range(z.size):
        if z[q] != 0:
            fwd[fwd_used + nw] = q
            nw += 1
            dflt += d1[q]
    extra = 0
    for t in range(fwd_used, fwd_used + nw):
        q = fwd[t]
        if count[q] >= cap[q]:
            extra += max(count[q] + 1, 2 * cap[q], 4)
    if pool_used + extra > pool.size:
        return False, dflt, pool_used, 0, nw
    abandoned = 0
    for t in range(fwd_used, fwd_used + nw):
        q = fwd[t]
        c = count[q]
        if c >= cap[q]:
            nc = max(c + 1, 2 * cap[q], 4)
            s = start[q]
            for j in range(c):
                pool[pool_used + j] = pool[s + j]
            abandoned += cap[q]
            start[q] = pool_used
            cap[q] = nc
            pool_used += nc
        pool[start[q] + c] = place
        count[q] = c + 1
    return True, dflt, pool_used, abandoned, nw


def _observed_words(z, words):
    """``words[:n] = np.flatnonzero(z)``; returns n."""
    n = 0
    for q in range(z.size):
        if z[q] != 0:
            words[n] = q
            n += 1
    return n


def _query_dense(z, words, kparent, child_indptr, child_indices, d2, d3, d4, qs, ws, start,
                 count, pool, defaults, acc, mark, touched, n, out):
    """Every place's score for one query into ``out[:n]``; returns the postings visited.

    The sums of :func:`_accumulate` + :func:`_touched_into_dense` without their first-touch
    bookkeeping: every correction starts at 0.0 instead of at its first term, and
    0.0 + w == w; an untouched place gets defaults[i] + 0.0 == defaults[i] (a default is a
    sum started at 0.0, never -0.0). ``mark`` and ``touched`` are not used.
    """
    nw = _observed_words_jit(z, words)
    m = _query_terms_jit(words[:nw], z, kparent, child_indptr, child_indices, d2, d3, d4, qs,
                         ws)
    for i in range(n):
        acc[i] = 0.0
    visited = 0
    for t in range(m):
        q = qs[t]
        w = ws[t]
        s = start[q]
        visited += count[q]
        for j in range(s, s + count[q]):
            acc[pool[j]] += w
    for i in range(n):
        out[i] = defaults[i] + acc[i]
    return visited


def _query_gather(z, words, kparent, child_indptr, child_indices, d2, d3, d4, qs, ws, start,
                  count, pool, defaults, acc, mark, touched, dbuf, sbuf):
    """The touched places' defaults and scores of one query, in touch order, into ``dbuf`` /
    ``sbuf``, each shifted by its maximum (marks left set: clear them with
    :func:`_clear_marks`).

    Returns (n_touched, max of the touched defaults, max of the touched scores); the maxima
    are -inf when nothing is touched.
    """
    nw = _observed_words_jit(z, words)
    n_t, _, _ = _query_accumulate_jit(words[:nw], z, kparent, child_indptr, child_indices,
                                      d2, d3, d4, qs, ws, start, count, pool, acc, mark,
                                      touched)
    if n_t == 0:
        return 0, -math.inf, -math.inf
    md, ms = _gather_touched_shifted_jit(defaults, acc, touched, n_t, dbuf, sbuf)
    return n_t, md, ms


def _gather_terms(table, z, kparent, out):
    """``out[q] = table[q, z[q], z[kparent[q]]]``: one query's per-word terms (V,)."""
    for q in range(z.size):
        out[q] = table[q, z[q], z[kparent[q]]]


def _shift_by_max(x, n):
    """``m = max(x[:n])`` and ``x[:n] -= m`` in place (n >= 1); returns m.

    The first steps of ``m + log(sum(exp(x - m)))``: the maximum and the subtractions are
    exact, so numpy's exp and sum of the shifted values give the bits of the array code.
    """
    m = x[0]
    for i in range(1, n):
        if x[i] > m:
            m = x[i]
    if math.isfinite(m):
        for i in range(n):
            x[i] = x[i] - m
    return m


def _gather_touched_shifted(defaults, acc, touched, n_t, dbuf, sbuf):
    """:func:`_gather_touched`, each buffer then shifted by its maximum (n_t >= 1).

    Returns (max of the touched defaults, max of the touched scores).
    """
    _gather_touched_jit(defaults, acc, touched, n_t, dbuf, sbuf)
    return _shift_by_max_jit(dbuf, n_t), _shift_by_max_jit(sbuf, n_t)


def _gather_untouched_shifted(defaults, mark, n, out):
    """``defaults[:n][mark[:n] == 0]`` into ``out``, shifted by its maximum.

    Returns (how many, their maximum); the maximum is -inf when there are none.
    """
    m = 0
    for i in range(n):
        if mark[i] == 0:
            out[m] = defaults[i]
            m += 1
    if m == 0:
        return 0, -math.inf
    return m, _shift_by_max_jit(out, m)


_query_accumulate_jit = jit(_query_accumulate)
_touched_into_dense_jit = jit(_touched_into_dense)
_gather_touched_jit = jit(_gather_touched)
_clear_marks_jit = jit(_clear_marks)
_append_place_jit = jit(_append_place)
_observed_words_jit = jit(_observed_words)
_query_dense_jit = jit(_query_dense)
_query_gather_jit = jit(_query_gather)
_shift_by_max_jit = jit(_shift_by_max)
_gather_touched_shifted_jit = jit(_gather_touched_shifted)
_gather_untouched_shifted_jit = jit(_gather_untouched_shifted)
_gather_terms_jit = jit(_gather_terms)
