"""Exact top-k FAB-MAP 2.0 with dynamic pruning (ALGORITHMS.md section 19).

A place's score is ``default_i + sum_t w_t [i in list t]`` over the query's (word, delta)
pairs (:func:`fabplace._kernels.inverted._query_terms`): every posting of list t contributes
the same ``w_t``, so a list's only useful upper bound is ``u_t = max(w_t, 0)``. What varies
per place is the default, bounded per block of ``bsize`` consecutive place ids and, per
place, by a one-byte code (``default_i <= dq_lo + dcode[i] * dq_step``).

MaxScore over windows of place ids. Posting lists are sorted by place id, so a forward-only
cursor cuts each list into one segment per window. The lists are ranked by ``u_t``,
ascending, with prefix sums ``P``; with ``theta`` the k-th best exact score so far, the lists
``asc[:e]`` add at most ``P[e]`` to any place. Per window:

1. choose ``e``: at most the largest one with ``D + P[e] < theta`` (``D`` the window's largest
   default: the places in none of the other, "essential", lists then cannot reach theta),
   and at most what the previous window's cost model chose (below);
2. accumulate the essential segments into a window-sized float32 accumulator, a branch-free
   scatter that stays in cache however scattered a rare word's postings are over the map
   (the point of the windows: one such list visited over the whole map costs a cache miss
   a posting);
3. scan the window for candidates, the places whose bound ``default + acc + P[e]`` reaches
   theta, reading the one-byte default codes (block by block: most blocks have none);
4. tighten the candidates' bounds with the other lists, largest ``u`` first: a list with a
   membership bitmap (the common ones, which the split leaves non-essential) by one bit a
   candidate; another by its segment while that costs less than scoring the candidates
   exactly (``exact_cost`` postings a place), else its ``u`` stays in the bound;
5. score the survivors exactly from the forward index, in the exhaustive path's summation
   order, so the scores have the same bits, and raise theta.

The next window's ``e`` comes from a cost model (windows are alike): the candidates, each
``cand_cost`` plus one probe (``probe_cost``) per non-essential list, against the postings
of the essential segment one more or one fewer list would add or save (one list fewer
multiplies the candidates by a few). Any ``e`` is correct (step 3 bounds every place of the
window with its own default); ``e`` only trades postings against candidates. Theta is seeded
before the first window by scoring a few places of the highest-``u`` lists (rare words,
which the best places share), and the windows grow from ``first_window``: the first ones,
with theta still low, have many candidates.

Bounds carry a tolerance ``tol`` for rounding (partial sums are formed in another order than
the exact scores, and in float32 of increments rounded up), so a place is pruned only when its
bound is below ``theta - tol``; ties with the k-th score are always scored, and they break to
the lower place id as in the exhaustive path. Every pruned place scores below the final theta,
which bounds the normaliser.
"""

import math

import numpy as np

from . import jit

# index of each counter in the ``stats`` output (kept in step with fabplace.fabmap2)
ST_SCORED = 0  # places scored exactly (seeds included)
ST_SEEDED = 1  # places scored before the first window, to seed theta
ST_CANDIDATES = 2  # places whose bound reached theta after their window's lists
ST_WINDOWS_DENSE = 3  # a default alone may reach theta: every list is essential
ST_WINDOWS = 4
ST_WINDOWS_SKIPPED = 5  # max default + every list's bound below theta: pruned unseen
ST_SEGMENTS_VISITED = 6  # (list, window) segments accumulated
ST_POSTINGS_VISITED = 7
ST_POSTINGS_TOTAL = 8  # of the query's lists (the exhaustive path visits them all)
ST_BITS_PROBED = 9  # (candidate, list) membership bits read instead of a segment's postings
N_STATS = 10
# ``fstats`` output: exact-score logsumexp parts and the final theta
FS_EX_MAX = 0  # max of the exact scores (-inf if none)
FS_EX_SUM = 1  # sum of exp(score - max) over the exact scores
FS_THETA = 2  # the k-th best score (every pruned place scores below it)
FS_TOL = 3  # the exact scores' rounding tolerance
FS_TOL_BOUND = 4  # the bounds' (with the float32 partial sums')
N_FSTATS = 5


def _better(s1, i1, s2, i2):
    """Does (score s1, place i1) rank before (s2, i2)? Higher score; ties: lower id."""
    return s1 > s2 or (s1 == s2 and i1 < i2)


def _heap_insert(top_ids, top_scores, nh, k, s, i):
    """Insert (s, i) into the best-first array ``top_*[:nh]`` of capacity k; returns the new
    fill. Insertion sort: k is small next to the places scored."""
    if nh == k and not _better_jit(s, i, top_scores[k - 1], top_ids[k - 1]):
        return nh
    pos = nh if nh < k else k - 1
    while pos > 0 and _better_jit(s, i, top_scores[pos - 1], top_ids[pos - 1]):
        top_scores[pos] = top_scores[pos - 1]
        top_ids[pos] = top_ids[pos - 1]
        pos -= 1
    top_scores[pos] = s
    top_ids[pos] = i
    return nh + 1 if nh < k else k


def _exact_score(i, ws, defaults, fwd_indptr, fwd_indices, ext_head, ext_pool, tpos, tbuf,
                 dense_order):
    """Place i's exact score, with the bits of the exhaustive path.

    Its words are looked up in ``tpos`` (word -> position of its pair in the query's
    (word, delta) list, -1 if none); the matching deltas are summed in pair order, as
    :func:`fabplace._kernels.inverted._accumulate` sums them (``defaults + (w1 + w2 + ...)``)
    or, with ``dense_order``, as ``_dense_scores`` does (``((defaults + w1) + w2) + ...``).
    """
    c = 0
    for jj in range(fwd_indptr[i], fwd_indptr[i + 1]):
        t = tpos[fwd_indices[jj]]
        if t >= 0:
            tbuf[c] = t
            c += 1
    h = ext_head[i]
    if h >= 0:
        for jj in range(h + 1, h + 1 + ext_pool[h]):
            t = tpos[ext_pool[jj]]
            if t >= 0:
                tbuf[c] = t
                c += 1
    for a in range(1, c):  # insertion sort: a place matches few of the query's words
        v = tbuf[a]
        b = a - 1
        while b >= 0 and tbuf[b] > v:
            tbuf[b + 1] = tbuf[b]
            b -= 1
        tbuf[b + 1] = v
    if dense_order:
        s = defaults[i]
        for a in range(c):
            s += ws[tbuf[a]]
        return s
    if c == 0:
        return defaults[i]
    acc = ws[tbuf[0]]
    for a in range(1, c):
        acc += ws[tbuf[a]]
    return defaults[i] + acc


def _first_at_least(pool, a, end, x):
    """First position p in ``[a, end]`` with ``p == end or pool[p] >= x``, for ``pool[a:end]``
    increasing: galloping from a (cost O(log of the distance moved))."""
    if a >= end or pool[a] >= x:
        return a
    lo = a  # pool[lo] < x
    step = 1
    while lo + step < end and pool[lo + step] < x:
        lo += step
        step *= 2
    hi = min(lo + step, end)  # hi == end or pool[hi] >= x
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if pool[mid] < x:
            lo = mid
        else:
            hi = mid
    return hi


def _window_segment(pool, qs, start, count, cur, t, lo, hi):
    """Pair ``t``'s postings inside the window [lo, hi): (word, first, end) positions in
    ``pool``, searched from the list's cursor, which moves to the end (lists are visited
    window after window, in increasing place order)."""
    q = qs[t]
    end = start[q] + count[q]
    a0 = _first_at_least_jit(pool, cur[t], end, lo)
    b0 = _first_at_least_jit(pool, a0, end, hi)
    cur[t] = b0
    return q, a0, b0


def _accumulate_segment(pool, a0, b0, lo, accw, w, stats):
    """Add ``w`` to the window accumulator of every place in ``pool[a0:b0]``, counted."""
    _scatter_jit(pool, a0, b0, lo, accw, w)
    stats[ST_POSTINGS_VISITED] += b0 - a0
    stats[ST_SEGMENTS_VISITED] += 1


def _pruned_top_k(qs, ws, m, start, count, pool, defaults, n, fwd_indptr, fwd_indices,
                  ext_head, ext_pool, by_default, valid, blockmax, bsize, dcode, dq_lo, dq_step,
                  window, first_window, seed_budget,
                  tpos, tbuf, mark, accw, candw, cur, exbuf, exids, k, dense_min, rel_tol,
                  default_absmax, exact_cost, bm_slot, bm, probe_cost, cand_cost, neg_div, top_ids,
                  top_scores, stats, fstats):
    """Exact top-k of one query by MaxScore over windows of place ids (module docstring).

    Parameters
    ----------
    qs : ndarray of int64, shape (>= m,); ws : ndarray of float64, shape (>= m,)
        The query's (word, delta) pairs, in the exhaustive path's order; each word once.
    m : int
    start, count : ndarray of int64, shape (V,); pool : ndarray of int32
        Posting lists, each sorted by place id (increasing).
    defaults : ndarray of float64, shape (>= n,)
    n : int
        Number of places (>= 1).
    fwd_indptr : ndarray of int64, shape (>= n + 1,); fwd_indices : ndarray of int32
        Forward index: the words each place had when it was added.
    ext_head : ndarray of int64, shape (>= n,); ext_pool : ndarray of int32
        Words ORed in later: ``ext_pool[h]`` words follow ``h = ext_head[i]`` (-1: none).
    by_default : ndarray of int64; valid : ndarray of uint8, shape (>= n,)
        Places by decreasing default at some earlier time, and whether each one's default
        is still the one it was sorted by: fills the top k before the first window when the
        seed lists hold fewer than k places (any order is correct).
    blockmax : ndarray of float64, shape (>= ceil(n / bsize),)
        An upper bound of the defaults of each block of ``bsize`` place ids.
    bsize : int
    dcode : ndarray of uint8, shape (>= n,); dq_lo, dq_step : float
        Coarse upper bounds of the defaults: ``default_i <= dq_lo + dcode[i] * dq_step``
        (up to rounding), 255 meaning none; the candidate scan reads them (one byte a
        place) instead of the defaults (eight).
    window, first_window : int
        Place ids per window (>= 1; a few thousand keep the accumulator in cache), and in
        the first window (the sizes double from it up to ``window``).
    seed_budget : int
        Places scored exactly before the first window (at least k are).
    tpos : ndarray of int64, shape (V,)
        Scratch, all -1 on entry and on return.
    tbuf : ndarray of int64, shape (>= m,)
        Scratch.
    mark : ndarray of uint8, shape (>= n,)
        Scratch, all 0 on entry and on return (2 marks the seeds while the kernel runs).
    accw : ndarray of float32, shape (>= window,)
        Scratch, all 0.0 on entry and on return (partial scores in the window: float32
        sums of the increments rounded up, half the cache of float64; the bounds' tolerance
        covers their rounding).
    candw : ndarray of int32, shape (>= window,)
        Scratch (the window's candidates).
    cur : ndarray of int64, shape (>= m,)
        Scratch (the lists' cursors).
    exbuf : ndarray of float64, shape (>= n,); exids : ndarray of int64, shape (>= n,)
        Output: the exact scores and their places, ``stats[ST_SCORED]`` of them (seeds
        included).
    k : int
        1 <= k <= n.
    dense_min : int
        The exhaustive path scores every place directly (its dense branch, which sums in
        another order) when ``n >= dense_min`` and the query's lists hold >= n // 2
        postings; exact scores here are summed the same way.
    rel_tol, default_absmax : float
        The bounds' rounding tolerance is ``rel_tol * (1 + sum |w| + default_absmax)``
        (``default_absmax`` >= every |default|).
    exact_cost : float
        What scoring one place exactly costs, in postings visited: when tightening the
        candidates' bounds with one more list stops paying.
    bm_slot : ndarray of int64, shape (V,); bm : ndarray of uint64, shape (rows, >= ceil(n / 64))
        Membership bitmaps of some lists: place i is in list q iff bit ``i % 64`` of
        ``bm[bm_slot[q], i // 64]`` is set, for every q with ``bm_slot[q] >= 0`` (-1: none,
        the list is only read as postings). Tightening reads one bit per candidate there
        instead of the list's segment.
    probe_cost : float
        What reading one such bit costs, in postings visited (a bitmap list is probed when
        ``n_candidates * probe_cost`` is below its segment's postings, else accumulated).
    cand_cost : float
        What a candidate of the scan costs besides its probes (finding it, scoring it when
        it survives), in postings visited: the split's cost model (module docstring).
    neg_div : int
        The negative lists tighten the candidates' bounds only when more than
        ``1 / neg_div`` of the window's places are still candidates.
    top_ids : ndarray of int64, shape (k,); top_scores : ndarray of float64, shape (k,)
        Output, best first (ties: lower id first).
    stats : ndarray of int64, shape (N_STATS,); fstats : ndarray of float64, shape (N_FSTATS,)
        Output counters and normaliser parts (see the ``ST_*`` and ``FS_*`` names).

    Returns
    -------
    int
        Number of top entries filled (k).
    """
    for a in range(N_STATS):
        stats[a] = 0
    u = np.empty(m)
    total = 0
    wabs = 0.0
    for t in range(m):
        u[t] = max(ws[t], 0.0)
        tpos[qs[t]] = t
        total += count[qs[t]]
        wabs += abs(ws[t])
    stats[ST_POSTINGS_TOTAL] = total
    dense_order = n >= dense_min and total >= n // 2
    tol = rel_tol * (1.0 + wabs + default_absmax)
    fstats[FS_TOL] = tol
    # the partial scores are float32 sums of the increments rounded up to float32 (w32 >= w,
    # |w32| <= |w| for w < 0): each of a place's at most m additions rounds by <= 2**-24 of
    # a partial sum <= sum |w|, so the bounds also allow m * sum|w| * 2**-23
    w32 = np.empty(m, dtype=np.float32)
    for t in range(m):
        w32[t] = np.float32(ws[t] * ((1.0 + 2.0 ** -22) if ws[t] > 0.0 else (1.0 - 2.0 ** -22)))
    tol = tol + m * (wabs + 1.0) * 2.0 ** -23
    # the lists that lower a score, most negative first: they tighten the bounds of many
    # candidates (queries of many words, whose common words' children weigh)
    by_w = np.argsort(ws[:m], kind="mergesort")
    n_neg = 0
    while n_neg < m and ws[by_w[n_neg]] < 0.0:
        n_neg += 1
    fstats[FS_TOL_BOUND] = tol
    asc = np.argsort(u, kind="mergesort")  # lists by increasing upper bound
    pref = np.empty(m + 1)  # pref[e] = sum of the e smallest upper bounds
    pref[0] = 0.0
    for j in range(m):
        pref[j + 1] = pref[j] + u[asc[j]]
    e_min = 0  # lists that cannot raise a score (w <= 0) are never visited
    while e_min < m and u[asc[e_min]] == 0.0:
        e_min += 1
    nh = 0
    n_ex = 0
    # seed theta: the places of the highest-bound lists first (rare words, shared by the best
    # places), then the best defaults, until k places and the budget are scored
    seeds = np.empty(max(seed_budget, 0) + 2 * k, dtype=np.int64)
    n_seed = 0
    for j in range(m - 1, e_min - 1, -1):
        if n_seed >= seed_budget and nh == k:
            break
        q = qs[asc[j]]
        for jj in range(start[q], start[q] + count[q]):
            if n_seed >= seed_budget and nh == k:
                break
            i = pool[jj]
            if mark[i] != 0:
                continue
            s = _exact_score_jit(i, ws, defaults, fwd_indptr, fwd_indices, ext_head, ext_pool,
                                 tpos, tbuf, dense_order)
            mark[i] = 2
            seeds[n_seed] = i
            n_seed += 1
            exbuf[n_ex] = s
            exids[n_ex] = i
            n_ex += 1
            nh = _heap_insert_jit(top_ids, top_scores, nh, k, s, i)
    if nh < k:
        for a in range(by_default.size):
            i = by_default[a]
            if valid[i] == 0 or mark[i] != 0:
                continue
            s = _exact_score_jit(i, ws, defaults, fwd_indptr, fwd_indices, ext_head, ext_pool,
                                 tpos, tbuf, dense_order)
            mark[i] = 2
            seeds[n_seed] = i
            n_seed += 1
            exbuf[n_ex] = s
            exids[n_ex] = i
            n_ex += 1
            nh = _heap_insert_jit(top_ids, top_scores, nh, k, s, i)
            if nh == k:
                break
    stats[ST_SEEDED] = n_seed
    stats[ST_WINDOWS] = 0
    for t in range(m):
        cur[t] = start[qs[t]]
    # windows grow from first_window to window: the first ones, with theta still low,
    # have many candidates
    wsize = max(1, min(window, first_window))
    e_target = m
    hi = 0
    while hi < n:
        lo = hi
        hi = min(n, lo + wsize)
        wsize = min(window, 2 * wsize)
        stats[ST_WINDOWS] += 1
        dmax = -math.inf
        for b in range(lo // bsize, (hi - 1) // bsize + 1):
            if blockmax[b] > dmax:
                dmax = blockmax[b]
        lim = top_scores[k - 1] - tol if nh == k else -math.inf
        if dmax + pref[m] < lim:  # no place of the window can reach theta
            stats[ST_WINDOWS_SKIPPED] += 1
            continue
        # the split: the largest e with dmax + pref[e] < lim (pref[e_min] = 0); none when a
        # default alone may reach theta, then e = e_min
        e = e_min
        split = dmax < lim
        if split:
            while e < m and dmax + pref[e + 1] < lim:
                e += 1
            # and at most the previous window's choice (below)
            e = min(e, e_target)
        else:
            stats[ST_WINDOWS_DENSE] += 1
        e0 = e
        # accumulate the essential segments into the window (in cache)
        for j in range(e, m):
            t = asc[j]
            q, a0, b0 = _window_segment_jit(pool, qs, start, count, cur, t, lo, hi)
            _accumulate_segment_jit(pool, a0, b0, lo, accw, w32[t], stats)
        base = pref[e]
        # candidates: the places whose bound default + acc + pref[e] reaches theta, by the
        # defaults' coarse bounds (exact ones at the end)
        n_c = _scan_window_jit(accw, dcode, dq_lo, dq_step, lo, hi, bsize, lim - base, candw)
        if split:
            # the next window's split, by cost (windows are alike): the candidates (each
            # ``cand_cost``, plus a probe per non-essential list) against the essential
            # postings. One list fewer (asc[e0] non-essential) multiplies the candidates by
            # a few and saves that list's segment; one more (asc[e0 - 1]) costs its segment.
            probes = n_c * (cand_cost + probe_cost * (e0 - e_min + 1))
            frac = (hi - lo) / n
            if e0 < m and 4.0 * probes < count[qs[asc[e0]]] * frac:
                e_target = e0 + 1
            elif e0 > e_min and probes > count[qs[asc[e0 - 1]]] * frac:
                e_target = e0 - 1
            else:
                e_target = e0
        # tighten the candidates' bounds with the other lists, largest bound first: a list
        # with a bitmap by one bit a candidate (when that is cheaper than its segment), the
        # others by their segment while it costs less than scoring the candidates exactly;
        # a list passed over keeps its bound in ``skipped``
        skipped = 0.0
        j = e
        while n_c > 0 and j > e_min:
            j -= 1
            t = asc[j]
            q, a0, b0 = _window_segment_jit(pool, qs, start, count, cur, t, lo, hi)
            s_bm = bm_slot[q]
            if s_bm >= 0 and n_c * probe_cost < b0 - a0:
                stats[ST_BITS_PROBED] += n_c
                n_c = _probe_filter_jit(bm, s_bm, candw, n_c, accw, w32[t], dcode, dq_lo,
                                        dq_step, lo, lim - (pref[j] + skipped))
                continue
            if n_c * exact_cost <= b0 - a0:
                skipped += u[t]
                continue
            _accumulate_segment_jit(pool, a0, b0, lo, accw, w32[t], stats)
            n_c = _filter_coarse_jit(candw, n_c, accw, dcode, dq_lo, dq_step, lo,
                                     lim - (pref[j] + skipped))
        base = pref[j] + skipped
        # still many candidates (more than 1 / neg_div of the window): lower their bounds with
        # the negative lists (never above the true score: an unvisited one adds <= 0) while
        # that costs less than scoring them
        budget = n_c * exact_cost
        jn = 0 if n_c * neg_div > hi - lo else n_neg
        while n_c > 0 and jn < n_neg:
            t = by_w[jn]
            jn += 1
            q, a0, b0 = _window_segment_jit(pool, qs, start, count, cur, t, lo, hi)
            s_bm = bm_slot[q]
            if s_bm >= 0 and n_c * probe_cost < b0 - a0:
                stats[ST_BITS_PROBED] += n_c
                budget -= n_c * probe_cost
                n_c = _probe_filter_jit(bm, s_bm, candw, n_c, accw, w32[t], dcode, dq_lo,
                                        dq_step, lo, lim - base)
            elif b0 - a0 < min(budget, n_c * exact_cost):
                _accumulate_segment_jit(pool, a0, b0, lo, accw, w32[t], stats)
                budget -= b0 - a0
                n_c = _filter_coarse_jit(candw, n_c, accw, dcode, dq_lo, dq_step, lo,
                                         lim - base)
            if budget <= 0.0:
                break
        stats[ST_CANDIDATES] += n_c
        for a in range(n_c):
            li = candw[a]
            i = lo + li
            if mark[i] != 0:  # a seed: scored already
                continue
            if nh == k and defaults[i] + accw[li] + base < top_scores[k - 1] - tol:
                continue  # theta rose since the candidate was taken
            s = _exact_score_jit(i, ws, defaults, fwd_indptr, fwd_indices, ext_head, ext_pool,
                                 tpos, tbuf, dense_order)
            exbuf[n_ex] = s
            exids[n_ex] = i
            n_ex += 1
            nh = _heap_insert_jit(top_ids, top_scores, nh, k, s, i)
        accw[: hi - lo] = np.float32(0.0)
    stats[ST_SCORED] = n_ex
    for a in range(n_seed):
        mark[seeds[a]] = 0
    for t in range(m):
        tpos[qs[t]] = -1
    mx = -math.inf
    for a in range(n_ex):
        if exbuf[a] > mx:
            mx = exbuf[a]
    tot = 0.0
    if math.isfinite(mx):
        for a in range(n_ex):
            tot += math.exp(exbuf[a] - mx)
    fstats[FS_EX_MAX] = mx
    fstats[FS_EX_SUM] = tot
    fstats[FS_THETA] = top_scores[k - 1]
    return nh


def _pruned_mass(qs, ws, m, start, count, pool, defaults, n, mark, accw, window, theta, tol,
                 hist):
    """Histogram of upper bounds of the scores of the unmarked places of ``[0, n)``, for a
    tighter normaliser bound than ``n_pruned * exp(theta)``.

    A place's bound is ``min(theta, default + sum of the positive increments of its lists +
    tol)``: every place the pruned top-k skipped scores below its final ``theta``, and no
    increment of the other lists is positive. Windows of ``window`` place ids as the pruned
    top-k (every positive list's postings, float32 increments rounded up; ``tol`` must cover
    their rounding, as ``FS_TOL_BOUND``). ``hist[l]`` counts the places whose bound is
    ``<= theta - l / 8`` (and above ``theta - (l + 1) / 8`` for ``l < 255``), so the skipped
    mass is at most ``sum_l hist[l] * exp(theta - l / 8)``.

    Parameters
    ----------
    qs, ws, m, start, count, pool, defaults, n
        As :func:`_pruned_top_k` (lists sorted by place id).
    mark : ndarray of uint8, shape (>= n,)
        Nonzero for the places left out (those scored exactly); not changed.
    accw : ndarray of float32, shape (>= min(window, n),)
        Scratch, all 0.0 on entry and on return.
    window : int
    theta, tol : float
    hist : ndarray of int64, shape (256,)
        Output.
    """
    for a in range(256):
        hist[a] = 0
    w32 = np.empty(m, dtype=np.float32)
    cur = np.empty(m, dtype=np.int64)
    for t in range(m):
        w32[t] = np.float32(ws[t] * (1.0 + 2.0 ** -22)) if ws[t] > 0.0 else np.float32(0.0)
        cur[t] = start[qs[t]]
    hi = 0
    while hi < n:
        lo = hi
        hi = min(n, lo + window)
        for t in range(m):
            if ws[t] <= 0.0:
                continue
            q = qs[t]
            end = start[q] + count[q]
            b0 = _first_at_least_jit(pool, cur[t], end, hi)
            _scatter_jit(pool, cur[t], b0, lo, accw, w32[t])
            cur[t] = b0
        for li in range(hi - lo):
            i = lo + li
            x = (theta - (defaults[i] + accw[li] + tol)) * 8.0
            accw[li] = np.float32(0.0)
            if mark[i] != 0:
                continue
            lv = 0 if x <= 0.0 else (255 if x >= 255.0 else int(x))
            hist[lv] += 1


def _scatter(pool, a0, b0, lo, accw, w):
    """``accw[pool[j] - lo] += w`` for j in [a0, b0) (every ``pool[j] - lo`` in range).

    Unsigned indices: numba then drops its negative-index wraparound, a third of the
    loop's instructions."""
    ulo = np.uint64(lo)
    for jj in range(np.uint64(a0), np.uint64(b0)):
        accw[np.uint64(pool[jj]) - ulo] += w


def _scan_window(accw, dcode, dq_lo, dq_step, lo, hi, bsize, lim2, candw):
    """The places i in [lo, hi) whose coarse bound ``dq_lo + dcode[i] * dq_step + accw[i - lo]``
    reaches ``lim2`` (or without a coarse bound, ``dcode[i] == 255``) into ``candw`` (as
    ``i - lo``, increasing); returns how many.

    One byte a place instead of the eight of the defaults. Block by block (``bsize`` ids): a
    count first (vectorised: no stores), then, in the few blocks with a hit, the
    compaction. Unsigned indices: numba then drops its negative-index wraparound code.
    """
    qlim = lim2 - dq_lo
    ulo = np.uint64(lo)
    n_c = 0
    for b in range(lo // bsize, (hi - 1) // bsize + 1):
        l0 = np.uint64(max(lo, b * bsize) - lo)
        l1 = np.uint64(min(hi, (b + 1) * bsize) - lo)
        hit = 0
        for li in range(l0, l1):
            c = dcode[ulo + li]
            hit += (accw[li] + c * dq_step >= qlim) | (c == 255)
        if hit == 0:
            continue
        for li in range(l0, l1):  # few hits a block: a branch is cheaper than a store each
            c = dcode[ulo + li]
            if (accw[li] + c * dq_step >= qlim) | (c == 255):
                candw[n_c] = li
                n_c += 1
    return n_c


def _filter_coarse(candw, n_c, accw, dcode, dq_lo, dq_step, lo, lim2):
    """Keep the candidates of ``candw[:n_c]`` whose coarse bound still reaches ``lim2``
    (as :func:`_scan_window`), in order; returns how many."""
    qlim = lim2 - dq_lo
    ulo = np.uint64(lo)
    kept = 0
    for a in range(n_c):
        li = np.uint64(candw[a])
        c = dcode[ulo + li]
        candw[kept] = li
        kept += (accw[li] + c * dq_step >= qlim) | (c == 255)
    return kept


def _probe_filter(bm, s, candw, n_c, accw, w, dcode, dq_lo, dq_step, lo, lim2):
    """Add ``w`` to the partial score of each candidate of ``candw[:n_c]`` whose bit is set
    in bitmap row ``s`` (the place is in that list), then keep the candidates whose coarse
    bound still reaches ``lim2`` (as :func:`_filter_coarse`), in order; returns how many."""
    qlim = lim2 - dq_lo
    ulo = np.uint64(lo)
    six = np.uint64(6)
    low = np.uint64(63)
    one = np.uint64(1)
    kept = 0
    for a in range(n_c):
        li = np.uint64(candw[a])
        i = ulo + li
        bit = (bm[s, i >> six] >> (i & low)) & one
        v = accw[li] + w * np.float32(bit)
        accw[li] = v
        c = dcode[ulo + li]
        candw[kept] = li
        kept += (v + c * dq_step >= qlim) | (c == 255)
    return kept


def _set_bits(qs, ws, m, start, count, pool, n, div, slot, synced, bm, rows):
    """Bring up to date the bitmaps of the query's lists that can raise a score (``ws > 0``)
    and hold at least ``n / div`` places, giving a row of ``bm`` to those without one.

    A list's row holds the bits of its first ``synced[q]`` postings (lists only grow at their
    end between resets): the bits of the postings after them are set, then
    ``synced[q] = count[q]``. ``bm`` must have room for bit ``n - 1``. Returns the rows in
    use, or ``-(rows in use) - 1`` when a list needs a row and ``bm`` has none left (then
    call again with more rows; what is done stays done).
    """
    six = np.uint64(6)
    low = np.uint64(63)
    one = np.uint64(1)
    for t in range(m):
        q = qs[t]
        s = slot[q]
        if s < 0:
            if ws[t] <= 0.0 or count[q] * div < n:
                continue
            if rows >= bm.shape[0]:
                return -rows - 1
            s = rows
            slot[q] = s
            synced[q] = 0
            rows += 1
        if synced[q] == count[q]:
            continue
        for jj in range(start[q] + synced[q], start[q] + count[q]):
            i = np.uint64(pool[jj])
            bm[s, i >> six] |= one << (i & low)
        synced[q] = count[q]
    return rows


def _block_maxima(defaults, n, bsize, out):
    """``out[b] = max(defaults[b * bsize : (b + 1) * bsize])`` over the blocks of ``[0, n)``."""
    n_blocks = (n + bsize - 1) // bsize
    for b in range(n_blocks):
        lo = b * bsize
        mx = defaults[lo]
        for i in range(lo + 1, min(n, lo + bsize)):
            if defaults[i] > mx:
                mx = defaults[i]
        out[b] = mx
    return n_blocks


def _insert_sorted(pool, start, count, words, place):
    """Insert ``place`` into each list of ``words``, keeping the lists sorted by place id.

    Each list must have room for one more posting (``count < capacity``) and not hold the
    place yet. Moves the list's tail by one: O(list length), like the exhaustive path's
    visit of that list.
    """
    for a in range(words.size):
        q = words[a]
        s = start[q]
        c = count[q]
        lo = s
        hi = s + c
        while lo < hi:  # first posting > place
            mid = (lo + hi) // 2
            if pool[mid] < place:
                lo = mid + 1
            else:
                hi = mid
        for j in range(s + c, lo, -1):
            pool[j] = pool[j - 1]
        pool[lo] = place
        count[q] = c + 1


_better_jit = jit(_better)
_heap_insert_jit = jit(_heap_insert)
_exact_score_jit = jit(_exact_score)
_first_at_least_jit = jit(_first_at_least)
_window_segment_jit = jit(_window_segment)
_accumulate_segment_jit = jit(_accumulate_segment)
_pruned_top_k_jit = jit(_pruned_top_k)
_block_maxima_jit = jit(_block_maxima)
_scatter_jit = jit(_scatter)
_scan_window_jit = jit(_scan_window)
_filter_coarse_jit = jit(_filter_coarse)
_pruned_mass_jit = jit(_pruned_mass)
_probe_filter_jit = jit(_probe_filter)
_set_bits_jit = jit(_set_bits)
_insert_sorted_jit = jit(_insert_sorted)
