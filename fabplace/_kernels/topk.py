"""Exact top-k FAB-MAP 2.0 with dynamic pruning (MaxScore; ALGORITHMS.md section 19).

A place's score is ``default_i + sum_t w_t [i in list t]`` over the query's (word, delta)
pairs (:func:`fabplace._kernels.inverted._query_terms`): every posting of list t contributes
the same ``w_t``, so a list's only useful upper bound is ``max(w_t, 0)`` (a per-block maximum
over a list would equal it in every block that holds a posting). What varies per place is the
default, bounded per block of ``bsize`` consecutive place ids.

The kernel visits whole lists, most valuable first (largest ``max(w_t, 0)``), adding each
list's ``w_t`` to a partial score ``acc`` of the places it touches (term at a time, as the
exhaustive path does). Once the lists not yet visited can add at most ``S`` (the sum of their
positive weights), a place still untouched scores at most ``default_i + S`` and a touched one
``default_i + acc_i + S``; places whose bound is below the k-th best exact score so far
(``theta``) cannot enter the top k and are never scored. The others are scored exactly from
the forward index (their words), summing their terms in the exhaustive path's order so the
scores have the same bits. Where to stop visiting lists is a cost estimate: the next list's
postings against the places that would still need an exact score.

Bounds carry a tolerance ``tol`` for rounding (partial sums are formed in another order than
the exact scores), so a place is pruned only when its bound is below ``theta - tol``; ties with
the k-th score are always scored, and they break to the lower place id as in the exhaustive
path.
"""

import math

import numpy as np

from . import jit

# index of each counter in the ``stats`` output (kept in step with fabplace.fabmap2)
ST_SCORED = 0  # places scored exactly
ST_PRUNED_TOUCHED = 1  # touched by a visited list, pruned by their bound
ST_PRUNED_UNTOUCHED = 2  # never touched, pruned by their bound
ST_BLOCKS_SKIPPED = 3  # default blocks skipped whole (untouched places not even looked at)
ST_LISTS_VISITED = 4
ST_POSTINGS_VISITED = 5
ST_POSTINGS_SKIPPED = 6
ST_CHECKPOINTS = 7
N_STATS = 8
# ``fstats`` output: exact-score logsumexp parts and the bounds of the pruned places
FS_EX_MAX = 0  # max of the exact scores (-inf if none)
FS_EX_SUM = 1  # sum of exp(score - max) over the exact scores
FS_PRUNED_MAX = 2  # an upper bound of the pruned touched places' scores (-inf if none)
FS_REST = 3  # S: the most the unvisited lists can add
FS_REST_NEG = 4  # the least they can add (sum of their negative weights)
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


def _pruned_top_k(qs, ws, m, order, start, count, pool, defaults, n, fwd_indptr, fwd_indices,
                  ext_head, ext_pool, by_default, valid, tpos, tbuf, acc, mark, touched, cand,
                  exbuf, blockmax, bsorted, bsize, k, dense_order, tol, exact_cost,
                  top_ids, top_scores, stats, fstats):
    """Exact top-k of one query with MaxScore pruning (see the module docstring).

    Parameters
    ----------
    qs : ndarray of int64, shape (>= m,); ws : ndarray of float64, shape (>= m,)
        The query's (word, delta) pairs, in the exhaustive path's order; each word once.
    m : int
    order : ndarray of int64, shape (m,)
        The pairs in visiting order (largest ``max(w, 0)`` first).
    start, count : ndarray of int64, shape (V,); pool : ndarray of int32
        Posting lists (any order within a list).
    defaults : ndarray of float64, shape (>= n,)
    n : int
        Number of places (>= 1).
    fwd_indptr : ndarray of int64, shape (>= n + 1,); fwd_indices : ndarray of int32
        Forward index: the words each place had when it was added.
    ext_head : ndarray of int64, shape (>= n,); ext_pool : ndarray of int32
        Words ORed in later: ``ext_pool[h]`` words follow ``h = ext_head[i]`` (-1: none).
    by_default : ndarray of int64; valid : ndarray of uint8, shape (>= n,)
        Places by decreasing default at some earlier time, and whether each one's default
        is still the one it was sorted by: a heuristic seed of ``theta`` when the visited
        lists touched fewer than k places (any order is correct, only slower).
    tpos : ndarray of int64, shape (V,)
        Scratch, all -1 on entry and on return.
    tbuf : ndarray of int64, shape (>= m,)
        Scratch.
    acc : ndarray of float64, shape (>= n,)
        Scratch (partial scores of touched places).
    mark : ndarray of uint8, shape (>= n,)
        Scratch, all 0 on entry and on return (1 touched, 2 scored exactly, 3 candidate of
        phase 2, 4 candidate of phase 1).
    touched, cand : ndarray of int32, shape (>= n,)
        Scratch.
    exbuf : ndarray of float64, shape (>= n,)
        Scratch (the exact scores).
    blockmax : ndarray of float64, shape (>= ceil(n / bsize),)
        An upper bound of the defaults of each block of ``bsize`` place ids.
    bsorted : ndarray of float64
        Block maxima in decreasing order, possibly stale: only the stopping estimate uses it.
    bsize : int
    k : int
        1 <= k <= n.
    dense_order : bool
        Sum exact scores as the exhaustive path's dense branch does.
    tol : float
        Rounding tolerance of the bounds (> 0).
    exact_cost : float
        What scoring one place exactly costs, in postings visited: the exchange rate of the
        stopping rules (a posting is a near-sequential write, an exact score a few cache
        misses on the forward index).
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
    suf = np.zeros(m + 1)
    sneg = np.zeros(m + 1)
    for j in range(m - 1, -1, -1):
        w = ws[order[j]]
        suf[j] = suf[j + 1] + max(w, 0.0)
        sneg[j] = sneg[j + 1] + min(w, 0.0)
    for t in range(m):
        tpos[qs[t]] = t
    n_blocks = (n + bsize - 1) // bsize
    nh = 0
    n_t = 0
    n_ex = 0
    theta = -math.inf
    # phase 1: visit lists (touching new places) until the untouched places left to score
    # (those in blocks whose default bound + what the other lists can add reaches theta)
    # cost less than the next list. Candidates (mark 4) are collected as the lists are
    # visited: a touched place whose bound d + acc + (what later lists can add) reaches
    # theta when its acc last changed; one that never did is pruned (theta only grows).
    stop1 = m
    last_check = 0
    n_c = 0
    for j in range(m):
        q = qs[order[j]]
        c = count[q]
        if j > 0 and n_t > 0 and n_t >= 2 * last_check:
            # refresh theta: score the k best candidates by partial score (all touched ones
            # until theta is known); the candidate list has doubled since the last time
            last_check = n_t
            stats[ST_CHECKPOINTS] += 1
            if nh < k:
                nh, n_ex = _score_best_jit(touched, n_t, 1, k, ws, defaults, acc, mark,
                                           fwd_indptr, fwd_indices, ext_head, ext_pool, tpos,
                                           tbuf, dense_order, exbuf, n_ex, top_ids,
                                           top_scores, nh)
                if nh == k:  # theta is known from now on: collect the candidates so far
                    theta = top_scores[k - 1]
                    for a in range(n_t):
                        i = touched[a]
                        if mark[i] == 1 and defaults[i] + acc[i] + suf[j] >= theta - tol:
                            mark[i] = 4
                            cand[n_c] = i
                            n_c += 1
            else:
                nh, n_ex = _score_best_jit(cand, n_c, 4, k, ws, defaults, acc, mark,
                                           fwd_indptr, fwd_indices, ext_head, ext_pool, tpos,
                                           tbuf, dense_order, exbuf, n_ex, top_ids,
                                           top_scores, nh)
                theta = top_scores[k - 1]
                n_c = _filter_candidates_jit(cand, n_c, 4, defaults, acc, mark,
                                             theta - suf[j] - tol)
        if nh == k:
            nb = _count_at_least_jit(bsorted, theta - suf[j] - tol)
            # an untouched place in a block that is not skipped costs a sequential check
            if nb * bsize <= c:
                stop1 = j
                break
        s0 = start[q]
        w = ws[order[j]]
        lim = theta - suf[j + 1] - tol if nh == k else math.inf
        for jj in range(s0, s0 + c):
            i = pool[jj]
            mk = mark[i]
            if mk == 0:
                mark[i] = 1
                touched[n_t] = i
                n_t += 1
                acc[i] = w
                mk = 1
            else:
                acc[i] += w  # also for places already scored: harmless, never read again
            if mk == 1 and defaults[i] + acc[i] >= lim:
                mark[i] = 4
                cand[n_c] = i
                n_c += 1
        stats[ST_LISTS_VISITED] += 1
        stats[ST_POSTINGS_VISITED] += c
    rest1 = suf[stop1]
    if nh < k and n_t > 0:  # theta still unknown: every touched place is a candidate
        for a in range(n_t):
            i = touched[a]
            if mark[i] == 1:
                mark[i] = 4
                cand[n_c] = i
                n_c += 1
    elif n_c > 0:  # score the best candidates, then keep those whose bound reaches theta
        nh, n_ex = _score_best_jit(cand, n_c, 4, k, ws, defaults, acc, mark, fwd_indptr,
                                   fwd_indices, ext_head, ext_pool, tpos, tbuf, dense_order,
                                   exbuf, n_ex, top_ids, top_scores, nh)
        theta = top_scores[k - 1]
        n_c = _filter_candidates_jit(cand, n_c, 4, defaults, acc, mark, theta - rest1 - tol)
    for a in range(n_c):
        mark[cand[a]] = 3
    # phase 2: visit more lists for the candidates only, while that is cheaper than
    # scoring them; each list tightens their bounds
    j = stop1
    while j < m and n_c > 0 and nh == k:
        q = qs[order[j]]
        c = count[q]
        if n_c * exact_cost <= c:
            break
        w = ws[order[j]]
        for jj in range(start[q], start[q] + c):
            i = pool[jj]
            if mark[i] == 3:
                acc[i] += w
        stats[ST_LISTS_VISITED] += 1
        stats[ST_POSTINGS_VISITED] += c
        j += 1
        kept = 0
        for a in range(n_c):
            i = cand[a]
            if defaults[i] + acc[i] + suf[j] < theta - tol:
                mark[i] = 1  # pruned
            else:
                cand[kept] = i
                kept += 1
        n_c = kept
    stop2 = j
    for jj in range(stop2, m):
        stats[ST_POSTINGS_SKIPPED] += count[qs[order[jj]]]
    for a in range(n_c):
        i = cand[a]
        s = _exact_score_jit(i, ws, defaults, fwd_indptr, fwd_indices, ext_head, ext_pool,
                             tpos, tbuf, dense_order)
        mark[i] = 2
        exbuf[n_ex] = s
        n_ex += 1
        nh = _heap_insert_jit(top_ids, top_scores, nh, k, s, i)
        if nh == k:
            theta = top_scores[k - 1]
    rest = rest1  # what an untouched place can gain: lists after phase 1
    # untouched places: bound by their block's default, then by their own
    n_extra = 0
    if nh < k:  # seed theta with the best defaults, so the blocks below can be skipped
        for a in range(by_default.size):
            i = by_default[a]
            if valid[i] == 0 or mark[i] != 0:
                continue
            s = _exact_score_jit(i, ws, defaults, fwd_indptr, fwd_indices, ext_head,
                                 ext_pool, tpos, tbuf, dense_order)
            mark[i] = 2
            touched[n_t + n_extra] = i
            n_extra += 1
            exbuf[n_ex] = s
            n_ex += 1
            nh = _heap_insert_jit(top_ids, top_scores, nh, k, s, i)
            if nh == k:
                theta = top_scores[k - 1]
                break
    for b in range(n_blocks):
        lo = b * bsize
        hi = min(n, lo + bsize)
        if nh == k and blockmax[b] + rest < theta - tol:
            stats[ST_BLOCKS_SKIPPED] += 1
            continue
        for i in range(lo, hi):
            if mark[i] != 0:
                continue
            if nh == k and defaults[i] + rest < theta - tol:
                continue
            s = _exact_score_jit(i, ws, defaults, fwd_indptr, fwd_indices, ext_head,
                                 ext_pool, tpos, tbuf, dense_order)
            mark[i] = 2
            touched[n_t + n_extra] = i
            n_extra += 1
            exbuf[n_ex] = s
            n_ex += 1
            nh = _heap_insert_jit(top_ids, top_scores, nh, k, s, i)
            if nh == k:
                theta = top_scores[k - 1]
    stats[ST_SCORED] = n_ex
    stats[ST_PRUNED_UNTOUCHED] = n - n_t - n_extra
    # reset the scratch; the touched places left at mark 1 were pruned, each with a bound
    # below the theta of its time, so below the final theta
    for a in range(n_t + n_extra):
        if mark[touched[a]] == 1:
            stats[ST_PRUNED_TOUCHED] += 1
        mark[touched[a]] = 0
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
    fstats[FS_PRUNED_MAX] = theta if stats[ST_PRUNED_TOUCHED] > 0 else -math.inf
    fstats[FS_REST] = rest
    fstats[FS_REST_NEG] = sneg[stop1]
    return nh


def _score_best(ids, n_ids, want, k, ws, defaults, acc, mark, fwd_indptr, fwd_indices,
                ext_head, ext_pool, tpos, tbuf, dense_order, exbuf, n_ex, top_ids, top_scores,
                nh):
    """Score exactly the (up to) k places of ``ids[:n_ids]`` with ``mark == want`` and the
    best partial scores ``defaults + acc`` (they get mark 2); insert them in the top-k.

    Returns (nh, n_ex).
    """
    best = np.empty(k, dtype=np.int64)
    keys = np.empty(k, dtype=np.float64)
    nk = 0
    for a in range(n_ids):
        i = ids[a]
        if mark[i] == want:
            nk = _heap_insert_jit(best, keys, nk, k, defaults[i] + acc[i], i)
    for a in range(nk):
        i = best[a]
        s = _exact_score_jit(i, ws, defaults, fwd_indptr, fwd_indices, ext_head, ext_pool,
                             tpos, tbuf, dense_order)
        mark[i] = 2
        exbuf[n_ex] = s
        n_ex += 1
        nh = _heap_insert_jit(top_ids, top_scores, nh, k, s, i)
    return nh, n_ex


def _filter_candidates(cand, n_c, want, defaults, acc, mark, lim):
    """Keep the places of ``cand[:n_c]`` with ``mark == want`` and ``defaults + acc >= lim``
    (in order); the others with ``mark == want`` go back to mark 1 (pruned). Returns the
    number kept."""
    kept = 0
    for a in range(n_c):
        i = cand[a]
        if mark[i] != want:
            continue
        if defaults[i] + acc[i] >= lim:
            cand[kept] = i
            kept += 1
        else:
            mark[i] = 1
    return kept


def _count_at_least(desc, x):
    """How many entries of the decreasing array ``desc`` are >= x (binary search)."""
    lo = 0
    hi = desc.size
    while lo < hi:
        mid = (lo + hi) // 2
        if desc[mid] >= x:
            lo = mid + 1
        else:
            hi = mid
    return lo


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


_better_jit = jit(_better)
_heap_insert_jit = jit(_heap_insert)
_exact_score_jit = jit(_exact_score)
_pruned_top_k_jit = jit(_pruned_top_k)
_block_maxima_jit = jit(_block_maxima)
_score_best_jit = jit(_score_best)
_filter_candidates_jit = jit(_filter_candidates)
_count_at_least_jit = jit(_count_at_least)
