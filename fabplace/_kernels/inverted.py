"""FAB-MAP 2.0 inverted-index kernels (ALGORITHMS.md section 12).

Postings live in one int32 pool: word q owns ``pool[start[q] : start[q] + count[q]]`` (the
place ids with Lz_q = 1). A query visits only the postings of its observed words and of the
tree children of those words, accumulating per-place corrections into a scratch array that
the caller resets afterwards (only the touched entries, so a query costs O(postings visited)
and not O(n_places)).
"""

import math

import numpy as np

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


# ------------------------------------------------------------------------------------------
# the fused online step of FabMap2 (compare one frame, its posterior, then add it): every
# step that numpy does not have to do (its exp, log and log1p give other bits than libm's)
# in a few kernel calls, with the same arithmetic in the same order as the array code
_PW_BLOCK = 128  # numpy's PW_BLOCKSIZE


def _block_sum(a, lo, n):
    """numpy's pairwise-sum leaf over ``a[lo:lo + n]`` (n <= 128): 8 accumulators."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        j = lo + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


def _pairwise_sum(a, lo, n):
    """``a[lo:lo + n].sum()`` with numpy's bits (float64, contiguous): its pairwise summation.

    numpy reduces ``0.0 + pairwise(a)``: blocks of at most 128 summed by
    :func:`_block_sum`, larger ranges split at ``n // 2`` rounded down to a multiple of 8,
    the halves added left + right. The recursion runs on an explicit stack (depth < 64).
    """
    if n <= _PW_BLOCK:
        return 0.0 + _block_sum_jit(a, lo, n)
    los = np.empty(64, dtype=np.int64)
    ns = np.empty(64, dtype=np.int64)
    phase = np.zeros(64, dtype=np.int64)  # 1: left half pending, 2: right half pending
    left = np.empty(64, dtype=np.float64)
    d = 0
    los[0] = lo
    ns[0] = n
    while True:
        nn = ns[d]
        if nn > _PW_BLOCK:
            n2 = nn // 2
            n2 -= n2 % 8
            phase[d] = 1
            los[d + 1] = los[d]
            ns[d + 1] = n2
            d += 1
            continue
        val = _block_sum_jit(a, los[d], nn)
        while True:  # hand the value up until a right half is still to do
            d -= 1
            if d < 0:
                return 0.0 + val
            if phase[d] == 1:
                left[d] = val
                phase[d] = 2
                n2 = ns[d] // 2
                n2 -= n2 % 8
                los[d + 1] = los[d] + n2
                ns[d + 1] = ns[d] - n2
                d += 1
                break
            val = left[d] + val


def _online_scores(z, words, kparent, child_indptr, child_indices, d2, d3, d4, qs, ws, start,
                   count, pool, defaults, acc, n, dense_min, lmf, mode, row, t_start, t_count,
                   t_pool, t_defaults, t_acc, t_mark, t_touched, t_n, tbuf, ubuf):
    """One query's place scores into ``row[1 : 1 + n]`` and, by ``mode``, the new place's.

    The places' scores are those of ``_InvertedIndex.dense_into`` bit for bit (its dense
    branch, :func:`_dense_scores`, when ``n >= dense_min`` and the query visits at least
    ``n // 2`` postings, else :func:`_query_dense`). ``mode`` 1 (mean field) writes
    ``row[0]`` = the sum of ``lmf[q, z[q], z[kparent[q]]]`` over q as numpy sums it
    (:func:`_pairwise_sum`); mode 2 (sampled) gathers the training index's samples
    (``t_*``, ``t_n`` of them) with :func:`_online_train_gather`; mode 0 does neither.
    ``row[0]`` is left to the caller in modes 0 and 2.

    Returns
    -------
    m : int
        (word, delta) pairs in ``qs`` / ``ws`` (the same for every index of the map).
    gathered : tuple
        Mode 2: what :func:`_online_train_gather` returns; else (0, -inf, -inf, 0, -inf).
    """
    nw = _observed_words_jit(z, words)
    m = _query_terms_jit(words[:nw], z, kparent, child_indptr, child_indices, d2, d3, d4, qs,
                         ws)
    dense = False
    if n >= dense_min:
        visited = 0
        for t in range(m):
            visited += count[qs[t]]
        dense = visited >= n // 2
    if dense:
        for i in range(n):
            row[1 + i] = defaults[i]
        for t in range(m):
            q = qs[t]
            w = ws[t]
            for j in range(start[q], start[q] + count[q]):
                row[1 + pool[j]] += w
    else:
        for i in range(n):
            acc[i] = 0.0
        for t in range(m):
            q = qs[t]
            w = ws[t]
            for j in range(start[q], start[q] + count[q]):
                acc[pool[j]] += w
        for i in range(n):
            row[1 + i] = defaults[i] + acc[i]
    if mode == 1:
        # the V terms go to ws's tail: m <= V (a word is a pair at most once, as an observed
        # word or as the unobserved child of its parent) and ws holds 2 V + 1
        V = z.size
        for q in range(V):
            ws[m + q] = lmf[q, z[q], z[kparent[q]]]
        row[0] = _pairwise_sum_jit(ws, m, V)
    if mode == 2:
        return m, _online_train_gather_jit(qs, ws, m, t_start, t_count, t_pool, t_defaults,
                                           t_acc, t_mark, t_touched, t_n, tbuf, ubuf)
    return m, (0, -math.inf, -math.inf, 0, -math.inf)


def _online_train_gather(qs, ws, m, start, count, pool, defaults, acc, mark, touched, n, tbuf,
                         ubuf):
    """The sampled new place's touched training samples, as ``_query_gather`` gives them.

    Accumulates the query's pairs over the training index (:func:`_accumulate`), writes the
    touched samples' defaults to ``tbuf[:n_t]`` and their scores to ``tbuf[n_t : 2 n_t]``
    (touch order, each part shifted by its maximum), and the untouched samples' defaults to
    ``ubuf[:n_u]`` (shifted by their maximum); the marks are cleared.

    Returns
    -------
    (n_touched, max touched default, max touched score, n_untouched, max untouched default)
        Maxima are -inf over nothing.
    """
    n_t, _ = _accumulate_jit(qs, ws, m, start, count, pool, acc, mark, touched)
    md = -math.inf
    ms = -math.inf
    if n_t > 0:
        for t in range(n_t):
            i = touched[t]
            tbuf[t] = defaults[i]
            tbuf[n_t + t] = defaults[i] + acc[i]
        md = _shift_by_max_jit(tbuf[:n_t], n_t)
        ms = _shift_by_max_jit(tbuf[n_t: 2 * n_t], n_t)
    n_u = 0
    mu = -math.inf
    if n_t < n:
        n_u, mu = _gather_untouched_shifted_jit(defaults, mark, n, ubuf)
    for t in range(n_t):
        mark[touched[t]] = 0
    return n_t, md, ms, n_u, mu


def _pair_sums(tbuf, n_t, out2):
    """``out2 = [tbuf[:n_t].sum(), tbuf[n_t : 2 n_t].sum()]`` with numpy's bits."""
    out2[0] = _pairwise_sum_jit(tbuf, 0, n_t)
    out2[1] = _pairwise_sum_jit(tbuf, n_t, n_t)


def _posterior_shift(row, n1, lpost, ebuf, combine, a, b, c):
    """First steps of ``log_posterior(row[:n1])``: ``lpost = row - max``, and ``ebuf`` =
    ``lpost`` with the maxima set to -inf (``logsumexp_rows`` takes them out of its sum:
    exp(-inf) = 0 exactly).

    With ``combine`` 1, ``row[0] = logaddexp(a, b) - c`` first (the sampled new place from
    its two parts, :func:`_logaddexp`); with 2, ``row[0] = b - c``.

    Returns (max, how many entries equal it).
    """
    if combine == 1:
        row[0] = _logaddexp_jit(a, b) - c
    elif combine == 2:
        row[0] = b - c
    top = row[0]
    for i in range(1, n1):
        if row[i] > top:
            top = row[i]
    cnt = 0
    for i in range(n1):
        s = row[i] - top
        lpost[i] = s
        if s == 0.0:
            ebuf[i] = -math.inf
            cnt += 1
        else:
            ebuf[i] = s
    return top, cnt


def _subtract_into(x, n1, c):
    """``x[:n1] -= c`` in place."""
    for i in range(n1):
        x[i] = x[i] - c


def _smooth_into(p, n1, factor, c):
    """``p[:n1] = p * factor + c`` in place (two roundings, as numpy's two operations)."""
    for i in range(n1):
        p[i] = p[i] * factor + c


_block_sum_jit = jit(_block_sum)
_pairwise_sum_jit = jit(_pairwise_sum)
_online_train_gather_jit = jit(_online_train_gather)
_online_scores_jit = jit(_online_scores)
_pair_sums_jit = jit(_pair_sums)
_posterior_shift_jit = jit(_posterior_shift)
_subtract_into_jit = jit(_subtract_into)
_smooth_into_jit = jit(_smooth_into)


_LOGE2 = 0.693147180559945309417232121458176568  # numpy's NPY_LOGE2


def _logaddexp(x, y):
    """``np.logaddexp`` of two floats with numpy's bits (numpy's scalar loop: libm's exp
    and log1p, which numba calls too)."""
    if x == y:
        return x + _LOGE2
    tmp = x - y
    if tmp > 0:
        return x + math.log1p(math.exp(-tmp))
    if tmp <= 0:
        return y + math.log1p(math.exp(tmp))
    return x + y  # nan


def _online_append(z, place, start, cap, count, pool, pool_used, d1, fwd, fwd_indptr,
                   defaults, dcode, dq_lo, dq_step, blockmax, block, valid, in_recent, absmax,
                   s_all, has_s_all):
    """``_InvertedIndex.add_one``'s kernel work: :func:`_append_place`, then the new place's
    per-place entries (default, its one-byte bound, block maximum, flags, forward-index end)
    and the running maxima / normaliser, with the bits of the Python code it replaces.

    The caller leaves room for the place in every per-place array and for V words in
    ``fwd``; ``fwd_indptr[place]`` is the used prefix of ``fwd``.

    Returns
    -------
    appended : bool
        As :func:`_append_place` (False: the caller appends the postings itself).
    pool_used, abandoned, n_words
        As :func:`_append_place`.
    absmax : float
        max(absmax, |default|).
    s_all : float
        ``logaddexp(s_all, default)`` when ``has_s_all``, else ``s_all``.
    """
    used = fwd_indptr[place]
    ok, dflt, pool_used, abandoned, nw = _append_place_jit(z, place, start, cap, count, pool,
                                                            pool_used, d1, fwd, used)
    defaults[place] = dflt
    x = np.ceil((dflt - dq_lo) / dq_step)
    dcode[place] = 255 if x > 254 else (0 if x < 0 else np.uint8(x))
    b = place // block
    if dflt > blockmax[b]:
        blockmax[b] = dflt
    if abs(dflt) > absmax:
        absmax = abs(dflt)
    fwd_indptr[place + 1] = used + nw
    valid[place] = 0
    in_recent[place] = 1
    if has_s_all:
        s_all = _logaddexp_jit(s_all, dflt)
    return ok, pool_used, abandoned, nw, absmax, s_all


_logaddexp_jit = jit(_logaddexp)
_online_append_jit = jit(_online_append)


def _shift_except(a, n, skip, ebuf):
    """First steps of ``logsumexp_rows`` over ``a[:n]`` without entry ``skip``: ``ebuf[:n-1]``
    = the other entries minus their maximum, the maxima set to -inf (taken out of the sum).

    Returns (maximum of the others, how many equal it); -inf, 0 when there are none, and
    nan (nothing written) when one of them is nan.
    """
    top = -math.inf
    for i in range(n):
        if i != skip:
            if a[i] != a[i]:
                return math.nan, 0
            if a[i] > top:
                top = a[i]
    cnt = 0
    j = 0
    for i in range(n):
        if i == skip:
            continue
        if a[i] == top:
            ebuf[j] = -math.inf
            cnt += 1
        else:
            ebuf[j] = a[i] - top
        j += 1
    return top, cnt


_shift_except_jit = jit(_shift_except)


def _online_scores_append(z, words, kparent, child_indptr, child_indices, d2, d3, d4, qs, ws,
                          start, count, pool, defaults, acc, n, dense_min, lmf, mode, row,
                          t_start, t_count, t_pool, t_defaults, t_acc, t_mark, t_touched, t_n,
                          tbuf, ubuf, cap, pool_used, d1, fwd, fwd_indptr, dcode, dq_lo,
                          dq_step, blockmax, block, valid, in_recent, absmax, s_all,
                          has_s_all):
    """:func:`_online_scores` over the ``n`` places, then :func:`_online_append` of ``z`` as
    place ``n``: compare one frame and add it in one call.

    Returns
    -------
    (m, gathered) of :func:`_online_scores`, then what :func:`_online_append` returns.
    """
    m, gathered = _online_scores_jit(z, words, kparent, child_indptr, child_indices, d2, d3,
                                     d4, qs, ws, start, count, pool, defaults, acc, n,
                                     dense_min, lmf, mode, row, t_start, t_count, t_pool,
                                     t_defaults, t_acc, t_mark, t_touched, t_n, tbuf, ubuf)
    appended = _online_append_jit(z, n, start, cap, count, pool, pool_used, d1, fwd,
                                  fwd_indptr, defaults, dcode, dq_lo, dq_step, blockmax, block,
                                  valid, in_recent, absmax, s_all, has_s_all)
    return m, gathered, appended


_online_scores_append_jit = jit(_online_scores_append)
