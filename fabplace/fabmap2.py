"""FAB-MAP 2.0: inverted-index inference over binary location models (ALGORITHMS.md section 12).

A :class:`FabMap2` place has a binary model Lz (the OR of its observations). Scores are
*relative*, as the place-map protocol allows (:mod:`fabplace.place_map`): the FAB-MAP 1.0
log-likelihood (section 10, the place model being the one-image model pi(Lz)) minus the
per-query constant ``log_likelihood_offset(z) = baseline(z) = sum_q L(z_q, z_pq, 0)`` (the
score of a place that saw nothing). For one-image places they equal ``FabMap.compare`` minus
that constant, so posteriors are identical. A query touches only the postings of its observed
words and of their tree children; untouched places keep their default score, and the
normaliser over the defaults is maintained incrementally.
Results use openFABMAP's layout: column 0 = new place, column j + 1 = place j.
"""
from __future__ import annotations

import logging
import math
import numbers
import os
import threading
from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp

from ._kernels.inverted import (
    _accumulate_jit,
    _clear_marks_jit,
    _dense_scores_jit,
    _gather_terms_jit,
    _gather_untouched_shifted_jit,
    _observed_words_jit,
    _online_append_jit,
    _online_scores_append_jit,
    _online_scores_jit,
    _pair_sums_jit,
    _pairwise_sum_jit,
    _posterior_shift_jit,
    _query_dense_jit,
    _query_gather_jit,
    _query_terms_jit,
    _smooth_into_jit,
    _subtract_into_jit,
    _top_k_lse_jit,
    _top_untouched_jit,
)
from ._kernels.topk import (
    FS_EX_MAX,
    FS_EX_SUM,
    FS_THETA,
    FS_TOL,
    FS_TOL_BOUND,
    N_FSTATS,
    N_STATS,
    ST_BITS_PROBED,
    ST_CANDIDATES,
    ST_POSTINGS_TOTAL,
    ST_POSTINGS_VISITED,
    ST_SCORED,
    ST_SEEDED,
    ST_SEGMENTS_VISITED,
    ST_WINDOWS,
    ST_WINDOWS_DENSE,
    ST_WINDOWS_SKIPPED,
    _block_maxima_jit,
    _insert_sorted_jit,
    _pruned_mass_jit,
    _pruned_top_k_jit,
    _set_bits_jit,
)
from .exceptions import FormatError
from .io import float_array
from .place_map import (
    PlaceMap,
    csr_arrays,
    place_match,
    saved_sample_indices,
    updated_models,
)
from .posterior import PlaceMatch, logsumexp_rows

logger = logging.getLogger(__name__)

__all__ = ["FabMap2", "PrunedSearch"]

# untouched mass = S_all * (1 - r), r = touched defaults / all defaults; above this r the
# subtraction loses too many digits and the untouched defaults are summed explicitly
_CANCEL_RATIO = 1.0 - 1e-3
# A query that would visit at least n_places / 2 postings (common words) scores every place
# directly instead of tracking the touched ones; below this many places it does not matter.
_DENSE_MIN_PLACES = 4096

# Places per block of the per-block default maxima of the pruned top-k (a power of two).
_BLOCK = 64
# Relative rounding tolerance of the pruned top-k's bounds: its partial sums are formed in
# another order than the exact scores (errors ~1e-15 relative; this leaves a wide margin).
_PRUNE_TOL = 1e-9
_METHODS = ("exact", "pruned")
# The pruned top-k works on windows of this many place ids: its accumulator (float32, 4
# bytes a place, 512 KiB) and candidate list stay in the L2 cache, however scattered a rare
# word's postings are (16384 to 262144 measured within noise of each other at 1M places,
# benchmarks/results/fabmap2_topk.json).
_WINDOW = 131072
# The first window is _WINDOW / _FIRST_WINDOW_DIV places (the sizes double from there): the
# threshold is still low in the first windows, and many of their places are candidates.
_FIRST_WINDOW_DIV = 32
# Places scored exactly before the first window to seed the threshold (the places of the
# query's rarest, most telling words; more did not pay on 1M-place maps).
_SEED = 32
# The pruned top-k's exchange rate between scoring a place exactly (its forward-index words:
# cache misses, ~1 us) and visiting one posting of a window's segment (a write into the
# cached accumulator, ~1 ns); 300 and 1000 measured alike at 1M places, 1000 better below.
_EXACT_COST = 1000.0
# Lists holding at least n_places / _BITMAP_DIV places also get a membership bitmap (n / 8
# bytes, no more than their postings' 4 bytes each), kept for the pruned top-k: tightening
# a window's few candidates with such a list reads one bit each instead of its segment.
_BITMAP_DIV = 32
# What reading one such bit costs, in postings visited (at worst a cache miss, in the
# window's slice of the bitmap).
_PROBE_COST = 4.0
# What a candidate of a window's scan costs besides its probes, in postings visited: the
# cost model that sets each window's split between essential and probed lists (0, 32, 100
# and 300 measured within 10 % of each other at 1M places; probe costs 4 and 8 alike).
_CAND_COST = 32.0
# When more than 1 / _NEG_DIV of a window's places are still candidates after the positive
# lists (queries of many words: V = 10000), the negative lists tighten their bounds too
# (5-9x fewer places scored exactly there); with few candidates that does not pay.
_NEG_DIV = 16

FORMAT_VERSION = 1
_KIND = "fabmap2_map"
_INT32_MAX = int(np.iinfo(np.int32).max)  # place ids are int32 postings


def _lse(x):
    """logsumexp of a 1-D array (no scipy call overhead on the query path)."""
    if x.size == 0:
        return -np.inf
    m = x.max()
    if not math.isfinite(m):
        return float(m)
    return float(m + np.log(np.exp(x - m).sum()))


def _lse_from_shifted(m, shifted):
    """:func:`_lse` of an array x given ``m = x.max()`` and ``shifted = x - m`` (a kernel's
    exact first steps), as a float."""
    if not math.isfinite(m):
        return float(m)
    return float(m + np.log(np.exp(shifted).sum()))


def _grown(arr, need, fill=None):
    """``arr`` with capacity >= need (geometric growth, used prefix copied)."""
    if need <= arr.shape[0]:
        return arr
    cap = max(need, 2 * arr.shape[0], 16)
    out = np.empty(cap, dtype=arr.dtype) if fill is None else np.full(cap, fill, dtype=arr.dtype)
    out[: arr.shape[0]] = arr
    return out


def _log_terms(tables, prior, pzge, pzgne):
    """L[q, a, b, c] = log p(z_q = a | z_p = b, one-image place model with Lz_q = c)."""
    V = prior.size
    pis = [updated_models(prior[None, :], np.full((1, V), c, dtype=np.uint8), pzge, pzgne)[0]
           for c in (0, 1)]
    L = np.empty((V, 2, 2, 2))
    with np.errstate(divide="ignore"):
        for c, pi in enumerate(pis):
            L[..., c] = np.log(tables[..., 0] * (1.0 - pi)[:, None, None]
                               + tables[..., 1] * pi[:, None, None])
    return L


class _InvertedIndex:
    """Appendable inverted index of binary place models with incremental defaults.

    Postings: one int32 pool, a segment per word with spare capacity, sorted by place id (new
    places have the largest ids; ``update`` inserts in order); a full segment moves to
    the end of the pool with twice the capacity, and the pool is compacted when more than half
    of it is abandoned segments. Top-k of untouched places: the places sorted by default at the
    last rebuild (``order``) plus the places added or changed since (``recent``); rebuilt, with
    an exact recomputation of ``S_all`` = logsumexp(defaults), when ``recent`` grows past
    max(1024, n / 32).
    """

    def __init__(self, V, d1, d2, d3, d4, kparent, child_indptr, child_indices):
        self.V = V
        self.d1, self.d2, self.d3, self.d4 = d1, d2, d3, d4
        self.kparent = kparent
        self.child_indptr, self.child_indices = child_indptr, child_indices
        self.start = np.zeros(V, dtype=np.int64)
        self.cap = np.zeros(V, dtype=np.int64)
        self.count = np.zeros(V, dtype=np.int64)
        self.pool = np.empty(0, dtype=np.int32)
        self.pool_used = 0
        self.waste = 0
        self.n = 0
        self.defaults = np.empty(0, dtype=np.float64)
        self.s_all = -np.inf  # None = must be recomputed exactly
        self.fwd_indptr = np.zeros(1, dtype=np.int64)
        self.fwd_indices = np.empty(0, dtype=np.int32)
        self.extra: dict[int, np.ndarray] = {}  # words ORed in by update
        self.order = np.empty(0, dtype=np.int64)
        self.valid = np.empty(0, dtype=np.uint8)
        self.in_recent = np.empty(0, dtype=np.uint8)
        self.recent: list[int] = []
        self.acc = np.empty(0, dtype=np.float64)
        self.mark = np.empty(0, dtype=np.uint8)
        self.touched = np.empty(0, dtype=np.int32)
        self.n_fallbacks = 0
        # pruned top-k: words ORed in by update as records [count, words...] (-1: none), an
        # upper bound of the defaults per block of _BLOCK place ids, and max |default|
        self.ext_head = np.empty(0, dtype=np.int64)
        self.ext_pool = np.empty(0, dtype=np.int32)
        self.ext_used = 0
        self.blockmax = np.empty(0, dtype=np.float64)
        self.default_absmax = 0.0
        self._tpos = np.full(V, -1, dtype=np.int64)
        self._tbuf = np.empty(2 * V + 1, dtype=np.int64)
        self._exbuf = np.empty(0, dtype=np.float64)
        self._exids = np.empty(0, dtype=np.int64)
        self._hist = np.empty(256, dtype=np.int64)
        self._cur = np.empty(2 * V + 1, dtype=np.int64)
        # the pruned top-k's window size and seed budget (None: _SEED); attributes so that
        # tests can force small windows and either seeding regime
        self.prune_window = _WINDOW
        self.prune_seed = None
        self._accw = np.zeros(0, dtype=np.float32)  # window scratch, sized at the first query
        self._candw = np.empty(0, dtype=np.int32)
        # membership bitmaps of the common lists (_BITMAP_DIV), built from the postings when
        # a pruned query first needs them and brought up to date at each one: row
        # _bm_slot[q] (-1: none) holds the first _bm_synced[q] postings of list q; reset
        # when update ORs words into existing places (ext_used moves: postings were
        # inserted, not appended)
        self._bm = np.zeros((0, 0), dtype=np.uint64)
        self._bm_rows = 0
        self._bm_slot = np.full(V, -1, dtype=np.int64)
        self._bm_synced = np.zeros(V, dtype=np.int64)
        self._bm_ext = 0
        self.prune_bitmaps = True  # tests and benchmarks can turn the bitmaps off
        self._no_bitmaps = np.full(V, -1, dtype=np.int64)
        # one-byte upper bounds of the defaults for the pruned top-k's candidate scan:
        # default_i <= dq_lo + dcode[i] * dq_step; the scale is set at each rebuild (255: no
        # bound, e.g. before the first one)
        self.dcode = np.empty(0, dtype=np.uint8)
        self.dq_lo, self.dq_step = 0.0, 1.0
        self.lock = threading.Lock()
        # scratch of the one-observation path: a query has at most n_obs + V <= 2V pairs
        self._qs = np.empty(2 * V + 1, dtype=np.int64)
        self._ws = np.empty(2 * V + 1, dtype=np.float64)
        self._words = np.empty(V, dtype=np.int64)
        self._dbuf = np.empty(0, dtype=np.float64)
        self._sbuf = np.empty(0, dtype=np.float64)

    # ------------------------------------------------------------------ storage
    @property
    def nnz(self):
        return int(self.count.sum())

    def words_of(self, i):
        w = self.fwd_indices[self.fwd_indptr[i]: self.fwd_indptr[i + 1]]
        if i in self.extra:
            w = np.concatenate([w, self.extra[i]])
        return w

    def _append_postings(self, words, places):
        """Append postings (word, place) in the given order per word; a list stays sorted by
        place id when the places are new ones in increasing order."""
        if words.size == 0:
            return
        srt = np.argsort(words, kind="stable")
        w, p = words[srt], places[srt]
        uniq, first, cnt = np.unique(w, return_index=True, return_counts=True)
        self._reserve_postings(uniq, cnt)
        rank = np.arange(w.size) - np.repeat(first, cnt)
        self.pool[self.start[w] + self.count[w] + rank] = p
        self.count[uniq] += cnt
        if self.waste > self.pool_used // 2:
            self._compact()

    def _insert_postings(self, words, place):
        """Insert an existing ``place`` into the lists of ``words`` (distinct, not holding it
        yet) at its sorted position: every list stays sorted by place id, as the pruned top-k
        needs (its windows cut lists with forward-only cursors)."""
        if words.size == 0:
            return
        uniq = np.unique(words)
        self._reserve_postings(uniq, np.ones(uniq.size, dtype=np.int64))
        _insert_sorted_jit(self.pool, self.start, self.count, uniq, int(place))
        if self.waste > self.pool_used // 2:
            self._compact()

    def _reserve_postings(self, uniq, cnt):
        """Room for ``cnt`` more postings in each list of ``uniq`` (distinct words): a full
        segment moves, in order, to the end of the pool with twice the capacity."""
        need = self.count[uniq] + cnt
        grow = need > self.cap[uniq]
        if np.any(grow):
            gq = uniq[grow]
            new_cap = np.maximum(np.maximum(need[grow], 2 * self.cap[gq]), 4)
            total = int(new_cap.sum())
            self.pool = _grown(self.pool, self.pool_used + total)
            new_start = self.pool_used + np.concatenate([[0], np.cumsum(new_cap)[:-1]])
            for q, ns in zip(gq.tolist(), new_start.tolist()):
                c = self.count[q]
                if c:
                    s = self.start[q]
                    self.pool[ns: ns + c] = self.pool[s: s + c]
            self.waste += int(self.cap[gq].sum())
            self.start[gq] = new_start
            self.cap[gq] = new_cap
            self.pool_used += total

    def _compact(self):
        cnt = self.count
        new_cap = np.maximum(cnt + cnt // 4, 4)
        new_start = np.concatenate([[0], np.cumsum(new_cap)[:-1]])
        nnz = int(cnt.sum())
        rank = np.arange(nnz) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        pool = np.empty(int(new_cap.sum()), dtype=np.int32)
        pool[np.repeat(new_start, cnt) + rank] = self.pool[np.repeat(self.start, cnt) + rank]
        self.pool, self.start, self.cap = pool, new_start, new_cap
        self.pool_used, self.waste = pool.size, 0

    def _reserve_places(self, n_new):
        need = self.n + n_new
        self.defaults = _grown(self.defaults, need)
        self.valid = _grown(self.valid, need, 0)
        self.in_recent = _grown(self.in_recent, need, 0)
        self.acc = _grown(self.acc, need)
        self.mark = _grown(self.mark, need, 0)
        self.touched = _grown(self.touched, need)
        self.ext_head = _grown(self.ext_head, need, -1)
        self.dcode = _grown(self.dcode, need, 255)
        # sized by the defaults' capacity: add_one fills that without calling here
        self.blockmax = _grown(self.blockmax, -(-self.defaults.shape[0] // _BLOCK), -np.inf)

    def add(self, Z):
        """Add each row of Z (uint8, (n, V)) as a place; returns their ids."""
        n = Z.shape[0]
        rows, cols = np.nonzero(Z)
        self._reserve_places(n)
        base = self.n
        ids = np.arange(base, base + n, dtype=np.int64)
        self._append_postings(cols.astype(np.int64), (rows + base).astype(np.int32))
        dflt = np.bincount(rows, weights=self.d1[cols], minlength=n) if n else np.zeros(0)
        self.defaults[base: base + n] = dflt
        if n:
            np.maximum.at(self.blockmax, ids // _BLOCK, dflt)
            self.dcode[base: base + n] = _default_codes(dflt, self.dq_lo, self.dq_step)
            self.default_absmax = max(self.default_absmax, float(np.abs(dflt).max()))
        used = int(self.fwd_indptr[base])
        self.fwd_indptr = _grown(self.fwd_indptr, base + n + 1)
        self.fwd_indptr[base + 1: base + n + 1] = used + np.cumsum(np.count_nonzero(Z, axis=1))
        self.fwd_indices = _grown(self.fwd_indices, used + cols.size)
        self.fwd_indices[used: used + cols.size] = cols
        self.n += n
        if n:
            if self.s_all is not None:
                self.s_all = float(np.logaddexp(self.s_all, logsumexp_rows(dflt)))
            self.valid[base: base + n] = 0
            self.in_recent[base: base + n] = 1
            self.recent.extend(range(base, base + n))
            self._maybe_rebuild()
        return ids

    def add_one(self, zrow):
        """Add one place with observation ``zrow`` (uint8 (V,), C-contiguous); returns its id.

        The same postings (in the same order per word), defaults and normaliser bits as
        ``add`` of that one row (a one-row logsumexp is the row's default itself), in one
        kernel call: full segments move inside the pool's spare capacity, and the pool, the
        forward index and the per-place arrays grow by doubling.
        """
        i = self._reserve_one()
        self._appended(i, *_online_append_jit(
            zrow, i, self.start, self.cap, self.count, self.pool, self.pool_used, self.d1,
            self.fwd_indices, self.fwd_indptr, self.defaults, self.dcode, self.dq_lo,
            self.dq_step, self.blockmax, _BLOCK, self.valid, self.in_recent,
            self.default_absmax, -np.inf if self.s_all is None else self.s_all,
            self.s_all is not None))
        return i

    def _reserve_one(self):
        """Room for one more place (per-place arrays, forward index for V words); its id."""
        i = self.n
        if i + 1 > self.defaults.shape[0]:
            self._reserve_places(1)
        if i + 2 > self.fwd_indptr.shape[0]:
            self.fwd_indptr = _grown(self.fwd_indptr, i + 2)
        if int(self.fwd_indptr[i]) + self.V > self.fwd_indices.shape[0]:
            self.fwd_indices = _grown(self.fwd_indices, int(self.fwd_indptr[i]) + self.V)
        return i

    def _appended(self, i, ok, pool_used, abandoned, nw, absmax, s_all):
        """The Python side of adding place i after ``_online_append`` ran (its results)."""
        if ok:
            self.pool_used = pool_used
            if abandoned:
                self.waste += abandoned
                if self.waste > self.pool_used // 2:
                    self._compact()
        else:  # the pool is full: the general path grows it (rare: its capacity doubles)
            used = int(self.fwd_indptr[i])
            words = self.fwd_indices[used: used + nw].astype(np.int64)
            self._append_postings(words, np.full(nw, i, dtype=np.int32))
        self.default_absmax = absmax
        self.n = i + 1
        if self.s_all is not None:
            self.s_all = s_all
        self.recent.append(i)
        if len(self.recent) > 1024 and len(self.recent) > self.n // 32:
            self._maybe_rebuild()

    def update(self, i, zrow):
        """OR the words of ``zrow`` into place i."""
        new = np.setdiff1d(np.flatnonzero(zrow), self.words_of(i), assume_unique=True)
        if new.size == 0:
            return
        self._insert_postings(new.astype(np.int64), i)
        self.extra[i] = np.concatenate([self.extra.get(i, np.empty(0, np.int32)),
                                        new.astype(np.int32)])
        self._append_extra(i, new.astype(np.int32))
        old = self.defaults[i]
        self.defaults[i] = old + self.d1[new].sum()
        b = i // _BLOCK
        self.blockmax[b] = max(self.blockmax[b], self.defaults[i])  # stays an upper bound
        self.dcode[i] = _default_code(float(self.defaults[i]), self.dq_lo, self.dq_step)
        self.default_absmax = max(self.default_absmax, abs(float(self.defaults[i])))
        if self.s_all is not None:
            r = np.exp(old - self.s_all)
            if r < 0.5:  # removing old from the running sum is then well conditioned
                self.s_all = float(np.logaddexp(self.s_all + np.log1p(-r), self.defaults[i]))
            else:
                self.s_all = None
        self.valid[i] = 0
        if not self.in_recent[i]:
            self.in_recent[i] = 1
            self.recent.append(i)
        self._maybe_rebuild()

    def _append_extra(self, i, new):
        """Record place i's ORed-in words for the pruned top-k (old record + ``new``)."""
        h = int(self.ext_head[i])
        old = self.ext_pool[h + 1: h + 1 + self.ext_pool[h]] if h >= 0 else new[:0]
        rec = np.concatenate([np.array([old.size + new.size], dtype=np.int32), old, new])
        self.ext_pool = _grown(self.ext_pool, self.ext_used + rec.size)
        self.ext_pool[self.ext_used: self.ext_used + rec.size] = rec
        self.ext_head[i] = self.ext_used
        self.ext_used += rec.size  # the old record is left behind (updates are rare)

    def _maybe_rebuild(self, force=False):
        if force or len(self.recent) > max(1024, self.n // 32):
            d = self.defaults[: self.n]
            self.order = np.argsort(-d, kind="stable")
            if self.n:  # exact maxima again (update only ever raises them)
                _block_maxima_jit(self.defaults, self.n, _BLOCK, self.blockmax)
                self.default_absmax = float(np.abs(d).max())
                lo, hi = float(d.min()), float(d.max())
                self.dq_lo, self.dq_step = lo, (hi - lo) / 254.0 if hi > lo else 1.0
                self.dcode[: self.n] = _default_codes(d, self.dq_lo, self.dq_step)
            self.valid[: self.n] = 1
            self.in_recent[: self.n] = 0
            self.recent = []
            self.s_all = float(logsumexp_rows(d)) if self.n else -np.inf

    def log_sum_defaults(self):
        if self.s_all is None:
            self.s_all = float(logsumexp_rows(self.defaults[: self.n])) if self.n else -np.inf
        return self.s_all

    # ------------------------------------------------------------------ queries
    def query(self, zrow, *, k=None, norm=False):
        """Touched places of one query (uint8 (V,)) and, optionally, top-k and normaliser.

        Returns (ids int64, scores, visited, top (ids, scores) or None, lse or None).
        """
        words = np.flatnonzero(zrow)
        qs = np.empty(words.size + self.V, dtype=np.int64)
        ws = np.empty(words.size + self.V, dtype=np.float64)
        m = _query_terms_jit(words, zrow, self.kparent, self.child_indptr, self.child_indices,
                             self.d2, self.d3, self.d4, qs, ws)
        if self.n >= _DENSE_MIN_PLACES:
            visited = int(self.count[qs[:m]].sum())
            if visited >= self.n // 2:
                with self.lock:
                    return self._query_dense(qs, ws, m, k, norm, visited)
        with self.lock:
            n_t, visited = _accumulate_jit(qs, ws, m, self.start, self.count, self.pool,
                                           self.acc, self.mark, self.touched)
            ids = self.touched[:n_t].astype(np.int64)
            try:
                scores = self.defaults[ids] + self.acc[ids]
                top = self._top_k(ids, scores, k) if k is not None else None
                lse = self._lse(ids, scores) if norm else None
            finally:
                self.mark[ids] = 0
        return ids, scores, int(visited), top, lse

    def _query_dense(self, qs, ws, m, k, norm, visited):
        """``query`` when most places are touched: score every place, then one fused pass for
        top-k and the normaliser (same answers, no per-place bookkeeping)."""
        n = self.n
        scores = np.empty(n, dtype=np.float64)
        _dense_scores_jit(qs, ws, m, self.start, self.count, self.pool, self.defaults, n, scores)
        kk = 0 if k is None else min(int(k), n)
        top_ids = np.empty(kk, dtype=np.int64)
        top_scores = np.empty(kk, dtype=np.float64)
        n_top, lse = _top_k_lse_jit(scores, n, kk, top_ids, top_scores)
        top = (top_ids[:n_top], top_scores[:n_top]) if k is not None else None
        return (np.arange(n, dtype=np.int64), scores, visited, top,
                float(lse) if norm else None)

    def _set_window_scratch(self, window):
        """Scratch of the pruned top-k for windows of ``window`` place ids (all zero)."""
        self._accw = np.zeros(window, dtype=np.float32)
        self._candw = np.empty(window, dtype=np.int32)

    def _sync_bitmaps(self, qs, ws, m):
        """Membership bitmaps (up to date) for the query's lists that can raise a score
        (``ws > 0``: the others are never read) and hold >= n / _BITMAP_DIV places."""
        n = self.n
        if self.ext_used != self._bm_ext:  # postings were inserted mid-list: start again
            self._bm[: self._bm_rows] = 0
            self._bm_synced[:] = 0
            self._bm_ext = self.ext_used
        words = n >> 6
        if self._bm.shape[1] <= words:  # room for bit n - 1 (and more: doubling)
            grown = np.zeros((self._bm.shape[0], max(words + 1, 2 * self._bm.shape[1])),
                             dtype=np.uint64)
            grown[:, : self._bm.shape[1]] = self._bm
            self._bm = grown
        while True:
            rows = _set_bits_jit(qs, ws, m, self.start, self.count, self.pool, n, _BITMAP_DIV,
                                 self._bm_slot, self._bm_synced, self._bm, self._bm_rows)
            if rows >= 0:
                self._bm_rows = rows
                return
            self._bm_rows = -rows - 1  # out of rows: double them and go on
            grown = np.zeros((max(self._bm_rows + 1, 2 * self._bm.shape[0]),
                              self._bm.shape[1]), dtype=np.uint64)
            grown[: self._bm_rows] = self._bm[: self._bm_rows]
            self._bm = grown

    def pruned(self, zrow, k):
        """Exact top-k of one query (uint8 (V,), C-contiguous) by MaxScore pruning.

        The same places and score bits as ``query(zrow, k=k)``, without scoring most places
        (:mod:`fabplace._kernels.topk`).

        Returns
        -------
        ids : ndarray of int64, shape (min(k, n),)
        scores : ndarray of float64, same shape
        stats : dict
            Counters of the kernel (places scored, seeded and pruned, windows, bits
            probed, postings visited and skipped).
        log_sum : tuple of float
            (lower, upper) bound of logsumexp of every place's score (no new place).
        pruned : tuple
            (n, scored ids, theta, tolerance) of this pass, for
            :meth:`pruned_upper_bound`.
        """
        with self.lock:
            n = self.n
            k = min(int(k), n)
            qs, ws = self._qs, self._ws
            words = self._words[: _observed_words_jit(zrow, self._words)]
            m = _query_terms_jit(words, zrow, self.kparent, self.child_indptr,
                                 self.child_indices, self.d2, self.d3, self.d4, qs, ws)
            if k == 0:
                empty = {"places_scored": 0, "places_seeded": 0, "places_pruned": n,
                         "windows": 0, "windows_skipped": 0, "windows_dense": 0,
                         "candidates": 0, "segments_visited": 0, "lists": int(m),
                         "bits_probed": 0, "postings_visited": 0,
                         "postings_skipped": int(self.count[qs[:m]].sum())}
                lse = self.log_sum_defaults() if n == 0 else None
                return (np.empty(0, np.int64), np.empty(0), empty,
                        (-np.inf, -np.inf) if lse is not None else (-np.inf, np.inf),
                        (n, np.empty(0, np.int64), np.inf, 0.0))
            if self._exbuf.shape[0] < n or self._exids.shape[0] < n:
                self._exbuf = np.empty(max(n, 2 * self._exbuf.shape[0]), dtype=np.float64)
                self._exids = np.empty(self._exbuf.shape[0], dtype=np.int64)
            window = max(1, int(self.prune_window))
            need = min(window, n)  # no window is larger than the map
            if self._accw.shape[0] < need:
                self._set_window_scratch(min(window, max(need, 2 * self._accw.shape[0])))
            seed = _SEED if self.prune_seed is None else self.prune_seed
            if self.prune_bitmaps:
                self._sync_bitmaps(qs, ws, m)
                bm_slot = self._bm_slot
            else:
                bm_slot = self._no_bitmaps
            top_ids = np.empty(k, dtype=np.int64)
            top_scores = np.empty(k, dtype=np.float64)
            st = np.empty(N_STATS, dtype=np.int64)
            fs = np.empty(N_FSTATS, dtype=np.float64)
            # the exhaustive path's dense branch (its summation order) is taken per query
            # by the same rule inside the kernel
            _pruned_top_k_jit(qs, ws, m, self.start, self.count, self.pool, self.defaults, n,
                              self.fwd_indptr, self.fwd_indices, self.ext_head, self.ext_pool,
                              self.order, self.valid, self.blockmax, _BLOCK, self.dcode,
                              self.dq_lo, self.dq_step, window,
                              max(1, window // _FIRST_WINDOW_DIV), int(seed), self._tpos,
                              self._tbuf, self.mark, self._accw, self._candw, self._cur,
                              self._exbuf, self._exids, k, _DENSE_MIN_PLACES, _PRUNE_TOL,
                              self.default_absmax, _EXACT_COST, bm_slot, self._bm,
                              _PROBE_COST, _CAND_COST, _NEG_DIV, top_ids, top_scores, st, fs)
        n_scored = int(st[ST_SCORED])
        visited = int(st[ST_POSTINGS_VISITED])
        stats = {"places_scored": n_scored, "places_seeded": int(st[ST_SEEDED]),
                 "places_pruned": n - n_scored, "windows": int(st[ST_WINDOWS]),
                 "windows_skipped": int(st[ST_WINDOWS_SKIPPED]),
                 "windows_dense": int(st[ST_WINDOWS_DENSE]),
                 "candidates": int(st[ST_CANDIDATES]),
                 "segments_visited": int(st[ST_SEGMENTS_VISITED]), "lists": int(m),
                 "bits_probed": int(st[ST_BITS_PROBED]), "postings_visited": visited,
                 "postings_skipped": int(st[ST_POSTINGS_TOTAL]) - visited}
        # normaliser: the exact scores from below; every pruned place scores below the final
        # theta (its bound was below the theta of its time), so at most n_pruned * exp(theta)
        # more from above
        exact = fs[FS_EX_MAX] + math.log(fs[FS_EX_SUM]) if n_scored else -np.inf
        upper = exact
        if n > n_scored:
            upper = float(np.logaddexp(exact, math.log(n - n_scored) + fs[FS_THETA]
                                       + fs[FS_TOL]))
        pruned = (n, self._exids[:n_scored].copy(), float(fs[FS_THETA] + fs[FS_TOL]),
                  float(fs[FS_TOL_BOUND]))
        return top_ids, top_scores, stats, (float(exact), float(upper)), pruned

    def pruned_upper_bound(self, zrow, pruned):
        """A tighter upper bound of logsumexp of the scores of the places a ``pruned`` pass
        skipped (its last return value), from every positive posting of the query: each
        skipped place counts at ``min(theta, default + its positive increments)``, rounded
        up to 1/8 (:func:`fabplace._kernels.topk._pruned_mass`). O(n + positive postings),
        no exact scoring; -inf when nothing was skipped. The map must not have changed since
        that pass (places added since are left out, as they were not pruned).
        """
        n0, scored, theta, tol = pruned
        if scored.size >= n0:
            return -np.inf
        with self.lock:
            qs, ws = self._qs, self._ws
            words = self._words[: _observed_words_jit(zrow, self._words)]
            m = _query_terms_jit(words, zrow, self.kparent, self.child_indptr,
                                 self.child_indices, self.d2, self.d3, self.d4, qs, ws)
            window = max(1, int(self.prune_window))
            if self._accw.shape[0] < min(window, n0):
                self._set_window_scratch(min(window, n0))
            self.mark[scored] = 1
            try:
                _pruned_mass_jit(qs, ws, m, self.start, self.count, self.pool, self.defaults,
                                 n0, self.mark, self._accw, min(window, self._accw.shape[0]),
                                 theta, tol, self._hist)
            finally:
                self.mark[scored] = 0
            hist = self._hist.astype(np.float64)
        levels = np.flatnonzero(hist)
        return float(theta + logsumexp(-levels / 8.0, b=hist[levels]))

    def _top_k(self, ids, scores, k):
        k = min(k, self.n)
        if k == 0:
            return np.empty(0, np.int64), np.empty(0)
        if ids.size > k:  # keep the k best touched (and ties) before the exact sort
            keep = scores >= np.partition(scores, ids.size - k)[ids.size - k]
            ids, scores = ids[keep], scores[keep]
        out = np.empty(k, dtype=np.int64)
        m = _top_untouched_jit(self.order, self.valid, self.mark, k, out)
        cand = [ids, out[:m]]
        if self.recent:
            rec = np.asarray(self.recent, dtype=np.int64)
            rec = rec[self.mark[rec] == 0]
            if rec.size > k:
                rd = self.defaults[rec]
                sel = np.lexsort((rec, -rd))[:k]
                rec = rec[sel]
            cand.append(rec)
        cid = np.concatenate(cand)
        csc = np.concatenate([scores, self.defaults[cand[1]]]
                             + ([self.defaults[cand[2]]] if len(cand) > 2 else []))
        sel = np.lexsort((cid, -csc))[:k]
        return cid[sel], csc[sel]

    def _lse(self, ids, scores):
        return self._lse_gathered(ids.size, self.defaults[ids], scores)

    def _lse_gathered(self, n_t, touched_defaults, scores):
        """logsumexp over all places from the touched places' defaults and scores (marks set)."""
        if self.n == 0:
            return -np.inf
        untouched = self._untouched_lse(
            n_t, lambda: _lse(touched_defaults),
            lambda: _lse(self.defaults[: self.n][self.mark[: self.n] == 0]))
        if n_t == 0:
            return float(untouched)
        return float(np.logaddexp(_lse(scores), untouched))

    def _untouched_lse(self, n_t, touched_defaults_lse, exact_untouched_lse):
        """logsumexp of the untouched places' defaults: all defaults minus the touched ones.

        ``touched_defaults_lse()`` and, when that subtraction would cancel,
        ``exact_untouched_lse()`` (summed directly) are called only when needed.
        """
        s_all = self.log_sum_defaults()
        if n_t == self.n:
            return -np.inf
        if n_t == 0:
            return s_all
        r = np.exp(touched_defaults_lse() - s_all)
        if r <= _CANCEL_RATIO:
            return s_all + np.log1p(-r)
        # cancellation-prone: the touched places dominate the defaults
        self.n_fallbacks += 1
        return exact_untouched_lse()

    def dense(self, zrow):
        out = np.empty(self.n, dtype=np.float64)
        self.dense_into(zrow, out)
        return out

    def dense_into(self, zrow, out):
        """Scores of every place for one query (uint8 (V,), C-contiguous) into ``out[:n]``.

        Bit for bit ``query``'s touched scores scattered into the defaults (its dense branch
        where ``query`` takes it); returns the postings visited.
        """
        with self.lock:
            if out.shape[0] < self.n:  # the kernels do not check bounds
                raise RuntimeError("the map grew while it was being queried: add places and "
                                   "query from one thread at a time")
            if self.n >= _DENSE_MIN_PLACES:
                qs, ws = self._qs, self._ws
                m = _query_terms_jit(np.flatnonzero(zrow), zrow, self.kparent,
                                     self.child_indptr, self.child_indices, self.d2, self.d3,
                                     self.d4, qs, ws)
                visited = int(self.count[qs[:m]].sum())
                if visited >= self.n // 2:
                    _dense_scores_jit(qs, ws, m, self.start, self.count, self.pool,
                                      self.defaults, self.n, out)
                    return visited
            return int(_query_dense_jit(
                zrow, self._words, self.kparent, self.child_indptr, self.child_indices,
                self.d2, self.d3, self.d4, self._qs, self._ws, self.start, self.count,
                self.pool, self.defaults, self.acc, self.mark, self.touched, self.n, out))

    def log_normaliser_one(self, zrow):
        """``query(zrow, norm=True)``'s logsumexp over all places (uint8 (V,), C-contiguous
        query), with the same bits."""
        if self.n >= _DENSE_MIN_PLACES:  # the dense branch of query decides per query
            return self.query(zrow, norm=True)[4]
        with self.lock:
            if self._dbuf.shape[0] < self.n:
                self._dbuf = np.empty(max(self.n, 2 * self._dbuf.shape[0]), dtype=np.float64)
                self._sbuf = np.empty_like(self._dbuf)
            n_t, md, ms = _query_gather_jit(
                zrow, self._words, self.kparent, self.child_indptr, self.child_indices,
                self.d2, self.d3, self.d4, self._qs, self._ws, self.start, self.count,
                self.pool, self.defaults, self.acc, self.mark, self.touched, self._dbuf,
                self._sbuf)
            try:
                return self._lse_shifted(n_t, md, ms)
            finally:
                _clear_marks_jit(self.mark, self.touched, n_t)

    def _lse_shifted(self, n_t, md, ms):
        """``_lse_gathered`` from buffers the kernel already shifted by their maxima ``md``
        (touched defaults) and ``ms`` (touched scores): the same numpy steps on the same
        values, so the same bits."""
        if self.n == 0:
            return -np.inf

        def exact_untouched():
            ubuf = np.empty(self.n - n_t, dtype=np.float64)
            _, mu = _gather_untouched_shifted_jit(self.defaults, self.mark, self.n, ubuf)
            return _lse_from_shifted(mu, ubuf)

        untouched = self._untouched_lse(n_t, lambda: _lse_from_shifted(md, self._dbuf[:n_t]), exact_untouched)
        if n_t == 0:
            return float(untouched)
        return float(np.logaddexp(_lse_from_shifted(ms, self._sbuf[:n_t]), untouched))

@dataclass(frozen=True)
class PrunedSearch:
    """What :meth:`FabMap2.search_pruned` returns for one query.

    Attributes
    ----------
    places : ndarray of int64, shape (min(k, n_places),)
        The k best places, best first (ties: lower index first); exactly those of
        ``top_k(z, k, method="exact")``.
    scores : ndarray of float64, same shape
        Their relative scores, with the exhaustive path's bits.
    log_normaliser : tuple of float
        (lower, upper) bound of logsumexp over the new place and all places (equal when
        ``fell_back``). The lower bound omits the pruned places; the upper one counts each
        pruned place at the final k-th best score (or, when ``stats["refined"]``, at the
        lower of that and its positive-lists bound).
    posterior : tuple of float
        (lower, upper) bound of the top place's unsmoothed posterior under a uniform prior,
        ``exp(scores[0] - log_normaliser)``; (0, 0) for an empty map.
    accepted : bool or None
        With a threshold t: whether that posterior is >= t, decided exactly (from the bounds
        when ``lower >= t`` or ``upper < t``, else by the exhaustive search); None without one.
    fell_back : bool
        The bounds could not decide, and the exhaustive search ran for this query.
    stats : dict
        Of the pruned pass: ``places_scored`` (exactly, ``places_seeded`` of them before
        the first window to seed the threshold), ``places_pruned`` (never scored),
        ``windows`` (of place ids), ``windows_skipped`` (whole) and ``windows_dense`` (all
        lists visited: a default alone could reach the threshold), ``candidates`` (bounds
        that reached the threshold), ``segments_visited`` ((list, window) pieces
        accumulated), ``lists`` (the query's), ``bits_probed`` ((candidate, list)
        membership bits read in the common lists' bitmaps instead of their postings),
        ``postings_visited`` and ``postings_skipped``; ``refined`` (the tighter normaliser
        bound was computed) and ``fell_back``.
    new_place_score : float
        The new place's score on the same scale as ``scores`` (its posterior is
        ``exp(new_place_score - log_normaliser)``); nan when not given.
    """

    places: np.ndarray
    scores: np.ndarray
    log_normaliser: tuple
    posterior: tuple
    accepted: bool | None
    fell_back: bool
    stats: dict = field(default_factory=dict)
    new_place_score: float = float("nan")


class FabMap2(PlaceMap):
    """A FAB-MAP 2.0 map: binary place models in an appendable inverted index.

    Parameters
    ----------
    tree : ChowLiuTree
        A fitted tree over the V observation bits; its ``p_`` is the prior p(e_q = 1).
    p_obs_given_exists : float or array-like of shape (V,), default=0.39
        Detector model p(z_q = 1 | e_q = 1).
    p_obs_given_absent : float or array-like of shape (V,), default=0.005
        Detector model p(z_q = 1 | e_q = 0); 0 allowed (openFABMAP's sample setting).
    model : {"chow_liu", "naive_bayes"}, default="chow_liu"
    new_place : {"mean_field", "sampled", None}, default="mean_field"
        New-place term with the same baseline as the places: the prior as a place model
        (O(V) per query, a fabplace extension), the mean over training samples scored through
        a second inverted index (openFABMAP's method; :meth:`add_training`), or none (-inf).
    n_samples : int, default=3000
        Training observations drawn without replacement for ``"sampled"`` (all if fewer).
    smoothing : float in [0, 1], default=0.99
        openFABMAP's ``sFactor``.
    random_state : int, RandomState or None, default=None
        Seeds the draw of training samples.

    Attributes
    ----------
    n_places, n_words : int
    deltas_ : ndarray of float64, shape (V, 4)
        d1..d4 per word (section 12).
    defaults_ : ndarray of float64, shape (n_places,)
        default_i = sum of d1 over the words of place i (the score of a query with no word).
    place_frames_ : list of list of int
    training_indices_ : ndarray of int64
    postings_nbytes : int
        Bytes allocated for the postings pool (``postings_nnz * 4`` of them used).
    last_query_stats_ : dict
        ``postings_visited`` and ``places_touched`` of the last index query.

    Notes
    -----
    Relative scores (the protocol's per-query constant, :mod:`fabplace.place_map`):
    ``compare(Z) + log_likelihood_offset(Z)[:, None]`` is the FAB-MAP 1.0 log-likelihood of
    the binary place models (exactly ``FabMap.compare`` for one-image places), so posteriors
    are those of FabMap. :meth:`scores`, :meth:`baseline` and :meth:`new_place_score` are the
    FAB-MAP 2.0 names of :meth:`log_likelihood`, :meth:`log_likelihood_offset` and
    :meth:`new_place_log_likelihood`. Dense outputs (:meth:`scores`, :meth:`compare`,
    :meth:`localize`) are O(n_places) by nature; :meth:`top_k` and :meth:`log_normaliser` cost
    O(postings visited + k). Queries on one map are serialised by a lock (they share scratch
    buffers). ``save`` stores the places' binary models and frame ids as CSR (not the postings
    pool), the sampled training rows (CSR) if any, and the exact place defaults and normaliser
    state, so loaded scores are bit-identical even after :meth:`update_place`.

    The online loop (compare one frame, then add it) runs on :meth:`match_trusted` (scores,
    new place and posterior in one scoring kernel call, ``add=True`` appending the frame in
    the same call) and :meth:`add_trusted` (``compare`` / ``add`` / ``localize`` of one row
    take them too after their check): no per-frame validation, no per-frame scratch
    allocation, and amortised index growth (full posting segments move within the pool's
    spare capacity; the pool and the per-place arrays double), with the same bits as the
    array code (``tests/test_fabmap2_fast_path.py``, ``tests/test_fabmap2_online_step.py``;
    figures in ``benchmarks/results/fabmap2_online.json``).
    """

    variant = "fabmap2"
    score_offset = "empty_place"
    _KIND = _KIND
    FORMAT_VERSION = FORMAT_VERSION

    # the constructor is PlaceMap's (same parameters and defaults); it calls _init_places
    def _init_places(self):
        V = self._n_words
        tables = self._tables
        L = _log_terms(tables, self._prior, self._pzge, self._pzgne)
        if not np.all(np.isfinite(L)):
            q = int(np.flatnonzero(~np.all(np.isfinite(L.reshape(V, -1)), axis=1))[0])
            raise ValueError(
                f"FAB-MAP 2.0 needs finite log-terms, but log p(z | z_parent, Lz) is -inf for "
                f"word {q}: use detector probabilities strictly inside (0, 1) for "
                "p_obs_given_exists (p_obs_given_absent may be 0)")
        d1 = L[:, 0, 0, 1] - L[:, 0, 0, 0]
        d2 = L[:, 0, 1, 1] - L[:, 0, 1, 0] - d1
        d3 = L[:, 1, 0, 1] - L[:, 1, 0, 0] - d1
        d4 = L[:, 1, 1, 1] - L[:, 1, 1, 0] - d1
        self._deltas = np.ascontiguousarray(np.stack([d1, d2, d3, d4], axis=1))
        self._L0 = np.ascontiguousarray(L[..., 0])  # baseline terms, [q, a, b]
        pi_mf = self._prior[:, None, None]
        with np.errstate(divide="ignore"):
            Lmf = np.log(tables[..., 0] * (1.0 - pi_mf) + tables[..., 1] * pi_mf)
        self._Lmf_rel = np.ascontiguousarray(Lmf - self._L0)
        self._kparent = self._kernel_parent
        par = self._tree_arrays["parent"]
        # children CSR; naive Bayes ignores the parent (d2 = 0 exactly), so no children there
        if self.model == "chow_liu":
            child = np.flatnonzero(par >= 0)
            child = child[np.argsort(par[child], kind="stable")]
            ccount = np.bincount(par[par >= 0], minlength=V)
        else:
            child = np.empty(0, dtype=np.int64)
            ccount = np.zeros(V, dtype=np.int64)
        self._child_indptr = np.concatenate([[0], np.cumsum(ccount)]).astype(np.int64)
        self._child_indices = child.astype(np.int64)
        self._index = self._new_index()
        self._train_index = None
        self.last_query_stats_ = {"postings_visited": 0, "places_touched": 0}
        # scratch of match_trusted: exp buffer over the hypotheses, the training samples'
        # gathered defaults / scores and untouched defaults, two sums, log(n_samples)
        self._ebuf = np.empty(0, dtype=np.float64)
        self._tbuf = np.empty(0, dtype=np.float64)
        self._ubuf = np.empty(0, dtype=np.float64)
        self._sums2 = np.empty(2, dtype=np.float64)
        self._log_n_train = (None, 0.0)

    def _new_index(self):
        d = self._deltas
        return _InvertedIndex(self._n_words, np.ascontiguousarray(d[:, 0]),
                              np.ascontiguousarray(d[:, 1]), np.ascontiguousarray(d[:, 2]),
                              np.ascontiguousarray(d[:, 3]), self._kparent,
                              self._child_indptr, self._child_indices)

    # ------------------------------------------------------------------ properties
    @property
    def n_places(self) -> int:
        """Number of places in the map."""
        return self._index.n

    @property
    def deltas_(self) -> np.ndarray:
        """Per-word d1..d4, shape (V, 4) (a copy)."""
        return self._deltas.copy()

    @property
    def defaults_(self) -> np.ndarray:
        """default_i, shape (n_places,) (a copy)."""
        return self._index.defaults[: self._index.n].copy()

    @property
    def postings_nnz(self) -> int:
        """Number of (word, place) postings."""
        return self._index.nnz

    @property
    def postings_nbytes(self) -> int:
        """Bytes allocated for the postings (pool and per-word segment tables)."""
        ix = self._index
        return int(ix.pool.nbytes + ix.start.nbytes + ix.cap.nbytes + ix.count.nbytes)

    @property
    def pruning_nbytes(self) -> int:
        """Bytes the pruned top-k search (:meth:`search_pruned`) holds beside the postings:
        the common lists' membership bitmaps (n / 8 bytes per list holding >= n / 32
        places, built at the first pruned query), the per-block score bounds, the one-byte
        default codes and the window scratch. 0 before any pruned query but the bounds."""
        ix = self._index
        return int(ix._bm.nbytes + ix.blockmax.nbytes + ix.dcode.nbytes + ix._accw.nbytes
                   + ix._candw.nbytes)

    def compact(self) -> None:
        """Repack the postings (slack of 25% per word, abandoned segments freed)."""
        self._index._compact()

    def place_words(self, place) -> np.ndarray:
        """Words with Lz = 1 in place ``place``, sorted, int64."""
        place = self._check_place(place)
        return np.sort(self._index.words_of(place)).astype(np.int64)

    def place_models(self, places=None) -> np.ndarray:
        """Binary models Lz of the given places (all if None), uint8 of shape (m, V)."""
        idx = self._check_places(places)
        ids = range(self.n_places) if idx is None else idx.tolist()
        out = np.zeros((len(ids), self._n_words), dtype=np.uint8)
        for r, i in enumerate(ids):
            out[r, self._index.words_of(i)] = 1
        return out

    def location_models_binary(self) -> np.ndarray:
        """Dense Lz matrix, uint8 of shape (n_places, V) (for inspection and tests)."""
        return self.place_models()

    # ------------------------------------------------------------------ helpers
    def _terms(self, Z, table):
        q = np.arange(self._n_words)
        return table[q[None, :], Z, Z[:, self._kparent]].sum(axis=1)

    # ------------------------------------------------------------------ PlaceMap hooks
    def _add_places(self, Z):
        # Lz = the observation
        if self.n_places + Z.shape[0] > np.iinfo(np.int32).max:
            raise ValueError("FabMap2 holds at most 2**31 - 1 places (int32 postings)")
        return self._index.add(Z)

    def _update_place_model(self, place, Z):
        self._index.update(place, Z[0])  # OR the observation's words into Lz

    def _set_training_samples(self, X):
        # scored through their own index, one one-image place per sample
        index = self._new_index()
        index.add(np.ascontiguousarray(X))
        index._maybe_rebuild(force=True)
        self._train_index = index

    def _has_training_samples(self) -> bool:
        return self._train_index is not None

    def _place_scores(self, Z, places=None, out=None):
        if out is None:
            m = self.n_places if places is None else places.size
            out = np.empty((Z.shape[0], m))
        for k in range(Z.shape[0]):
            if places is None:  # straight into the output row
                self._index.dense_into(Z[k], out[k])
            else:
                out[k] = self._index.dense(Z[k])[places]
        return out

    def compare_trusted(self, z) -> np.ndarray:
        """``compare`` of one observation that is known to be valid (not checked again).

        Parameters
        ----------
        z : ndarray of uint8, shape (V,), C-contiguous
            A row of what :meth:`check_observations` returned.

        Returns
        -------
        ndarray of float64, shape (1 + n_places,)
            Equal bit for bit to ``compare(z)[0]``.
        """
        ix = self._index
        out = np.empty(1 + ix.n, dtype=np.float64)
        out[0] = self._new_place_one(z)
        ix.dense_into(z, out[1:])
        return out

    def _new_place_one(self, z):
        """``_new_place`` of one checked observation (V,), with the same bits."""
        if self.new_place is None:
            return -np.inf
        if self.new_place == "mean_field":
            # the terms gathered by a kernel, summed by numpy as _terms sums them
            terms = np.empty(self._n_words, dtype=np.float64)
            _gather_terms_jit(self._Lmf_rel, z, self._kparent, terms)
            return terms.sum()
        ix = self._train_index
        if ix is None:
            return self._new_place(z[None, :])[0]  # raises the not-fitted error
        return ix.log_normaliser_one(z) - np.log(ix.n)

    def add_trusted(self, z, frame_id=None) -> int:
        """``add`` of one observation that is known to be valid (not checked again).

        Parameters
        ----------
        z : ndarray of uint8, shape (V,), C-contiguous
            A row of what :meth:`check_observations` returned.
        frame_id : int, optional
            Default = running count of observations added.

        Returns
        -------
        int
            The new place's index; the map is as after ``add(z, frame_ids=[frame_id])``.
        """
        if self._index.n + 1 > _INT32_MAX:
            raise ValueError("FabMap2 holds at most 2**31 - 1 places (int32 postings)")
        i = self._index.add_one(z)
        self._frames.append([self._n_frames if frame_id is None else int(frame_id)])
        self._n_frames += 1
        return i

    def match_trusted(self, z, out=None, *, add=False, frame_id=None):
        """:meth:`compare_trusted` and its posterior (uniform prior) in a few kernel calls.

        The online loop's step (:func:`fabplace.batch.compare_sequence`,
        :meth:`fabplace.loop_closure.LoopClosureDetector.process`): the places and the new
        place are scored in one pass over the query's words (the places' index and, for the
        sampled new place, the training index), then normalised into preallocated buffers.
        Only the exponentials and logarithms run in numpy (numba's libm gives other bits).

        Parameters
        ----------
        z : ndarray of uint8, shape (V,), C-contiguous
            A row of what :meth:`check_observations` returned (not checked again).
        out : tuple of 3 ndarrays of float64, each C-contiguous of shape (1 + n_places,), optional
            Where to write the three results (fresh arrays when None).
        add : bool, default=False
            Then add ``z`` as a new place, in the same kernel call: the map is as after
            ``add_trusted(z, frame_id)`` (the results are those before the add).
        frame_id : int, optional
            Frame id of the added place (default: the running count of observations added).

        Returns
        -------
        log_likelihood : ndarray of float64, shape (1 + n_places,)
            Equal bit for bit to ``compare_trusted(z)``.
        log_posterior, posterior : ndarray of float64, same shape
            Equal bit for bit to ``place_match(log_likelihood, None,
            smoothing=self.smoothing)``'s ``log_posterior`` and ``posterior``
            (:func:`fabplace.posterior.log_posterior`, :func:`fabplace.posterior.posterior`).

        Raises
        ------
        ValueError
            No hypothesis (an empty map with ``new_place=None``), as ``place_match``.
        NotFittedError
            ``new_place="sampled"`` without training observations.
        """
        ix = self._index
        npl = self.new_place
        if (npl is None and ix.n == 0) or (npl == "sampled" and self._train_index is None):
            row = self.compare_trusted(z)  # raises the not-fitted error
            match = place_match(row, None, smoothing=self.smoothing)  # raises: no hypothesis
            if add:
                self.add_trusted(z, frame_id)
            return row, match.log_posterior, match.posterior
        if add and ix.n + 1 > _INT32_MAX:
            raise ValueError("FabMap2 holds at most 2**31 - 1 places (int32 postings)")
        tix = self._train_index
        sampled = npl == "sampled" and tix.n < _DENSE_MIN_PLACES
        with ix.lock:
            n1 = ix.n + 1
            if out is None:
                row, lpost, post = np.empty(n1), np.empty(n1), np.empty(n1)
            else:
                row, lpost, post = out
                if row.shape != (n1,) or lpost.shape != (n1,) or post.shape != (n1,):
                    raise ValueError(f"out must be 3 arrays of shape ({n1},) = 1 + n_places, "
                                     f"got {[np.shape(a) for a in out]}")
            if add:
                ix._reserve_one()  # before the arrays are handed to the kernel
            head = (z, ix._words, ix.kparent, ix.child_indptr, ix.child_indices, ix.d2, ix.d3,
                    ix.d4, ix._qs, ix._ws, ix.start, ix.count, ix.pool, ix.defaults, ix.acc,
                    n1 - 1, _DENSE_MIN_PLACES, self._Lmf_rel)
            if sampled:
                # scored in the same call as the places; its scratch serialised by its lock
                tix.lock.acquire()
                tn = tix.n
                if self._tbuf.shape[0] < 2 * tn:
                    self._tbuf = np.empty(2 * tn, dtype=np.float64)
                    self._ubuf = np.empty(tn, dtype=np.float64)
                tail = (2, row, tix.start, tix.count, tix.pool, tix.defaults, tix.acc, tix.mark,
                        tix.touched, tn, self._tbuf, self._ubuf)
            else:
                tail = (1 if npl == "mean_field" else 0, row, ix.start, ix.count, ix.pool,
                        ix.defaults, ix.acc, ix.mark, ix.touched, 0, self._tbuf, self._ubuf)
            try:
                if add:
                    _, gathered, appended = _online_scores_append_jit(
                        *head, *tail, ix.cap, ix.pool_used, ix.d1, ix.fwd_indices,
                        ix.fwd_indptr, ix.dcode, ix.dq_lo, ix.dq_step, ix.blockmax, _BLOCK,
                        ix.valid, ix.in_recent, ix.default_absmax,
                        -np.inf if ix.s_all is None else ix.s_all, ix.s_all is not None)
                else:
                    _, gathered = _online_scores_jit(*head, *tail)
            finally:
                if sampled:
                    tix.lock.release()
            if npl is None:
                row[0] = -np.inf
            elif npl == "sampled" and not sampled:  # a training index past the dense size
                row[0] = self._new_place_one(z)
            if add:  # the Python side of add_trusted
                ix._appended(n1 - 1, *appended)
                self._frames.append([self._n_frames if frame_id is None else int(frame_id)])
                self._n_frames += 1
            # the rest uses this map's scratch: still under the index's lock
            combine, a, b, log_n = 0, 0.0, 0.0, 0.0
            if sampled:
                combine, a, b, log_n = self._sampled_parts(*gathered)
            ebuf = self._ebuf
            if ebuf.shape[0] < n1:
                ebuf = self._ebuf = np.empty(max(n1, 2 * ebuf.shape[0]), dtype=np.float64)
            # log_posterior: row - max, then logsumexp_rows' steps (maxima out of the sum)
            _, cnt = _posterior_shift_jit(row, n1, lpost, ebuf, combine, a, b, log_n)
            e = ebuf[:n1]
            np.exp(e, out=e)
            s = _pairwise_sum_jit(ebuf, 0, n1)
            count = np.float64(cnt)
            if s != 0:
                s = s / count
            lse = np.log1p(s) + _log_count(cnt) + np.float64(0.0)
            _subtract_into_jit(lpost, n1, lse)
            # smoothed_posterior: exp, then p * factor + (1 - factor) / n_hyp
            np.exp(lpost, out=post)
            factor = float(self.smoothing)
            _smooth_into_jit(post, n1, factor, (1.0 - factor) / n1)
        return row, lpost, post

    def localize(self, z, *, add=False, frame_id=None, log_prior=None) -> PlaceMatch:
        """:meth:`PlaceMap.localize <fabplace.place_map.PlaceMap.localize>`; under a uniform
        prior (with a new place) through :meth:`match_trusted`, with the same bits."""
        if log_prior is not None or self.new_place is None:
            return super().localize(z, add=add, frame_id=frame_id, log_prior=log_prior)
        row, lpost, post = self.match_trusted(self.check_observation(z)[0], add=add,
                                              frame_id=frame_id)
        return PlaceMatch(log_likelihood=row, log_posterior=lpost, posterior=post)

    def _sampled_parts(self, n_t, md, ms, n_u, mu):
        """The sampled new place's score from the gathered training samples, with the bits
        of ``_new_place_one`` (``_InvertedIndex.log_normaliser_one`` and ``_lse_shifted``):
        (combine, a, b, log n_samples) for ``_posterior_shift`` (score = logaddexp(a, b) -
        log n_samples when combine is 1, b - log n_samples when 2)."""
        tix = self._train_index
        tn = tix.n
        log_n = self._log_n_train
        if log_n[0] is not tix:
            log_n = self._log_n_train = (tix, np.log(tn))
        tb = self._tbuf
        sums = self._sums2
        if n_t:
            e = tb[: 2 * n_t]
            np.exp(e, out=e)
            _pair_sums_jit(tb, n_t, sums)
            np.log(sums, out=sums)
        s_all = tix.log_sum_defaults()
        if n_t == tn:
            untouched = -np.inf
        elif n_t == 0:
            untouched = s_all
        else:
            r = np.exp(float(md + sums[0]) - s_all)
            if r <= _CANCEL_RATIO:
                untouched = s_all + np.log1p(-r)
            else:  # cancellation-prone: the touched samples dominate the defaults
                tix.n_fallbacks += 1
                untouched = _lse_from_shifted(mu, self._ubuf[:n_u])
        if n_t == 0:
            return 2, 0.0, float(untouched), log_n[1]
        return 1, float(ms + sums[1]), float(untouched), log_n[1]

    def _mean_field_new_place(self, Z):
        return self._terms(Z, self._Lmf_rel)

    def _sampled_new_place(self, Z):
        ix = self._train_index
        return np.array([ix.query(Z[k], norm=True)[4] for k in range(Z.shape[0])]) - np.log(ix.n)

    def _model_arrays(self):
        ix = self._index
        n = ix.n
        with ix.lock:  # a consistent snapshot if another thread queries or adds
            rows = [np.sort(ix.words_of(i)).astype(np.int32) for i in range(n)]
            defaults = ix.defaults[:n].copy()
            s_all = np.nan if ix.s_all is None else float(ix.s_all)
        arrays = csr_arrays("places", rows)
        arrays["defaults"] = defaults
        arrays["log_sum_defaults"] = np.asarray(s_all, dtype=np.float64)
        if self._train_index is not None:
            tix = self._train_index
            arrays.update(csr_arrays("training_rows", [tix.words_of(i).astype(np.int32)
                                                      for i in range(tix.n)]))
        return arrays, n

    # ------------------------------------------------------------------ scoring
    def log_likelihood_offset(self, Z) -> np.ndarray:
        """The per-query constant: log p(Z | a place that saw nothing), shape (n_query,).

        ``compare(Z) + log_likelihood_offset(Z)[:, None]`` is the FAB-MAP 1.0 log-likelihood.
        """
        return self._terms(self.check_observations(Z), self._L0)

    def baseline(self, Z) -> np.ndarray:
        """:meth:`log_likelihood_offset` (its FAB-MAP 2.0 name), shape (n_query,)."""
        return self.log_likelihood_offset(Z)

    def scores(self, Z) -> np.ndarray:
        """Relative scores of every place, shape (n_query, n_places) (= :meth:`log_likelihood`)."""
        return self.log_likelihood(Z)

    def new_place_score(self, Z) -> np.ndarray:
        """Relative log-likelihood of the new place (same baseline), shape (n_query,)
        (= :meth:`new_place_log_likelihood`)."""
        return self.new_place_log_likelihood(Z)

    def log_normaliser(self, Z, *, include_new=True) -> np.ndarray:
        """logsumexp of the relative scores over all places (and the new place), uniform prior.

        Costs O(postings visited), not O(n_places): untouched places enter through the
        incrementally maintained logsumexp of the defaults.

        Returns
        -------
        ndarray of float64, shape (n_query,)
        """
        Z = self.check_observations(Z)
        out = np.empty(Z.shape[0])
        for k in range(Z.shape[0]):
            _, _, visited, _, lse = self._index.query(Z[k], norm=True)
            out[k] = lse
        if include_new:
            out = np.logaddexp(out, self._new_place(Z))
        return out

    def top_k(self, z, k, *, method="exact"):
        """The ``k`` best places for one query, best first (ties: lower index first).

        Parameters
        ----------
        z : array-like of {0, 1}, shape (V,) or (1, V)
        k : int >= 0
        method : {"exact", "pruned"}, default="exact"
            ``"exact"`` visits every posting of the query's words; ``"pruned"`` (MaxScore
            dynamic pruning over windows of place ids, ALGORITHMS.md section 19,
            :mod:`fabplace._kernels.topk`) skips the places and posting segments that
            provably cannot enter the top k. Both return the same places and scores
            (``tests/test_fabmap2_topk.py``); pruning pays from about 10k places on
            with 1000 Zipf words (``benchmarks/results/fabmap2_topk.json``), later with
            queries of hundreds of words (10 000 words: 2.8x slower at 10k places).

        Returns
        -------
        places : ndarray of int64, shape (min(k, n_places),)
        scores : ndarray of float64, same shape
            Relative scores (as in :meth:`scores`).
        """
        k = _check_k(k)
        method = _check_method(method)
        Z = self.check_observation(z)
        if method == "pruned":
            ids, scores, stats, _, _ = self._index.pruned(Z[0], k)
            self.last_query_stats_ = {"postings_visited": stats["postings_visited"],
                                      "places_touched": stats["places_scored"], **stats}
            return ids, scores
        ids, _, visited, top, _ = self._index.query(Z[0], k=k)
        self.last_query_stats_ = {"postings_visited": visited, "places_touched": int(ids.size)}
        return top

    def search_pruned(self, z, k=1, *, threshold=None) -> PrunedSearch:
        """Pruned exact top-k, bounds on the normaliser and an exact acceptance decision.

        Parameters
        ----------
        z : array-like of {0, 1}, shape (V,) or (1, V)
        k : int >= 1, default=1
        threshold : float in (0, 1], optional
            Accept the top place when its posterior (unsmoothed, uniform prior, new place
            included, as :meth:`search` defines it) is >= threshold. Decided from the bounds
            when they allow it; else from tighter bounds (one more pass over the query's
            positive postings, no exact scoring); else by the exhaustive :meth:`search` for
            this query. The decision is always the exhaustive one.

        Returns
        -------
        PrunedSearch

        Notes
        -----
        A place is pruned only when an upper bound of its score is below the k-th best
        score of its time, so every pruned place scores below the final k-th best score
        ``theta``: the pruned mass is at most ``n_pruned * exp(theta)``, which bounds the
        normaliser from above; the places scored bound it from below. When that does not
        decide, each pruned place is counted at ``min(theta, default + its positive
        increments)`` instead (rounded up to 1/8 on the log scale): on 1M-place maps this
        decides most of the revisits the first bound leaves open.
        """
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            raise ValueError(f"k must be an integer >= 1, got {k!r}")
        if threshold is not None:
            if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real) \
                    or not 0.0 < float(threshold) <= 1.0:
                raise ValueError(f"threshold must be a number in (0, 1], got {threshold!r}")
            threshold = float(threshold)
        Z = self.check_observation(z)
        ix = self._index
        ids, scores, stats, (ex_lo, ex_hi), pruned = ix.pruned(Z[0], int(k))
        new = float(self._new_place_one(Z[0]))  # the bits of _new_place, without its overhead
        lo, hi = float(np.logaddexp(ex_lo, new)), float(np.logaddexp(ex_hi, new))
        post = _posterior_bounds(scores, lo, hi)
        fell_back = False
        refined = False
        accepted = None
        if threshold is not None and post[0] < threshold <= post[1]:
            # the bounds straddle the threshold: first a tighter upper bound of the skipped
            # places' mass (each at min(theta, its positive-lists bound); O(n + postings))
            refined = True
            tight = ix.pruned_upper_bound(Z[0], pruned)
            hi = min(hi, float(np.logaddexp(np.logaddexp(ex_lo, tight), new)))
            post = _posterior_bounds(scores, lo, hi)
        if threshold is not None:
            if post[0] >= threshold:
                accepted = True
            elif post[1] < threshold:
                accepted = False
            else:  # the bounds straddle the threshold: the exhaustive normaliser decides
                fell_back = True
                exact_ids, exact_scores, lse = self.search(Z[0], int(k))
                ids, scores, lo = exact_ids, exact_scores, float(lse)
                hi = lo
                post = ((float(np.exp(scores[0] - lo)),) * 2) if scores.size else (0.0, 0.0)
                accepted = bool(post[0] >= threshold)
        stats = {**stats, "refined": refined, "fell_back": fell_back}
        self.last_query_stats_ = {"postings_visited": stats["postings_visited"],
                                  "places_touched": stats["places_scored"], **stats}
        return PrunedSearch(ids, scores, (lo, hi), post, accepted, fell_back, stats, new)

    def search(self, z, k):
        """:meth:`top_k` and :meth:`log_normaliser` of one query from a single index pass.

        Returns
        -------
        places : ndarray of int64, shape (min(k, n_places),)
        scores : ndarray of float64, same shape
        log_normaliser : float
            logsumexp over the new place and all places, so ``exp(scores - log_normaliser)``
            is the (unsmoothed) posterior of each returned place under a uniform prior.
        """
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 0:
            raise ValueError(f"k must be an integer >= 0, got {k!r}")
        Z = self.check_observation(z)
        ids, _, visited, top, lse = self._index.query(Z[0], k=int(k), norm=True)
        self.last_query_stats_ = {"postings_visited": visited, "places_touched": int(ids.size)}
        return top[0], top[1], float(np.logaddexp(lse, self._new_place(Z)[0]))

    def query_stats(self, z) -> dict:
        """Cost of one index query: postings visited and places touched."""
        Z = self.check_observation(z)
        ids, _, visited, _, _ = self._index.query(Z[0])
        self.last_query_stats_ = {"postings_visited": visited, "places_touched": int(ids.size)}
        return dict(self.last_query_stats_)

    # ------------------------------------------------------------------ persistence
    @classmethod
    def load(cls, path: str | os.PathLike) -> "FabMap2":
        """Load a map written by :meth:`save`; the index is rebuilt compact.

        Scores (:meth:`compare`, :meth:`top_k`, :meth:`search`, new-place term) are
        bit-identical to those of the saved map.

        Parameters
        ----------
        path : path-like

        Returns
        -------
        FabMap2

        Raises
        ------
        FormatError
            Missing, truncated, wrong-kind, future-version or inconsistent file.
        """
        arrays, hp, tree, settings = cls._read_saved(
            path, ("places_indptr", "places_indices", "frames_indptr", "frames_indices",
                   "defaults", "log_sum_defaults", "p_obs_given_exists", "p_obs_given_absent"))
        V = tree.n_words_
        try:
            Lz = _csr_dense("places", arrays, V)
            Xs = _csr_dense("training_rows", arrays, V) if "training_rows_indptr" in arrays \
                else None
        except (KeyError, ValueError) as exc:
            raise FormatError(f"{path}: invalid FAB-MAP 2.0 map ({exc})") from exc
        n = Lz.shape[0]
        frames, n_frames = cls._saved_bookkeeping(hp, arrays, path, n)
        defaults = float_array(arrays, "defaults", path, shape=(n,))
        s_all = np.asarray(arrays["log_sum_defaults"])
        # nan = not known (recomputed on demand); otherwise the running logsumexp of the
        # defaults (-inf for an empty map), equal to the exact one up to rounding
        exact = float(logsumexp(defaults)) if n else -np.inf
        if s_all.shape != () or s_all.dtype.kind != "f" or not (
                np.isnan(s_all) or s_all == exact
                or abs(float(s_all) - exact) <= 1e-6 * max(1.0, abs(exact))):
            raise FormatError(f"{path}: log_sum_defaults must be one float, nan or the "
                              f"logsumexp of the defaults ({exact:.6g}), got {s_all.ravel()[:3]}")
        if Xs is not None:
            if Xs.shape[0] == 0:
                raise FormatError(f"{path}: the training sample set is empty")
            idx = (saved_sample_indices(arrays, path, Xs.shape[0])
                   if "training_indices" in arrays else np.arange(Xs.shape[0], dtype=np.int64))
        try:
            fm = cls(tree, **settings)
            fm.add(Lz)  # rebuilds the postings and recomputes the defaults
        except (ValueError, TypeError) as exc:  # e.g. a tree FAB-MAP cannot use (0/0 terms)
            raise FormatError(f"{path}: invalid FAB-MAP 2.0 map ({exc})") from exc
        ix = fm._index
        # the saved defaults are the same sums, possibly accumulated in another order
        # (update_place); keep the saved bits so scores match exactly
        if not np.allclose(ix.defaults[:n], defaults, rtol=1e-9, atol=1e-9):
            raise FormatError(f"{path}: invalid FAB-MAP 2.0 map (defaults do not match the "
                              "place models)")
        ix.defaults[:n] = defaults
        ix._maybe_rebuild(force=True)
        ix.s_all = None if np.isnan(s_all) else float(s_all)
        fm._frames = frames
        fm._n_frames = n_frames
        if Xs is not None:
            tix = fm._new_index()
            tix.add(Xs)
            tix._maybe_rebuild(force=True)
            fm._train_index = tix
            fm._training_indices = idx
        return fm


_LOG_COUNTS: dict = {}


def _log_count(k):
    """``np.log(np.float64(k))`` (numpy's bits), remembered: the number of maxima of a
    posterior row is almost always 1."""
    v = _LOG_COUNTS.get(k)
    if v is None:
        v = np.log(np.float64(k))
        if len(_LOG_COUNTS) < 64:
            _LOG_COUNTS[k] = v
    return v


def _default_codes(d, dq_lo, dq_step):
    """One-byte upper bounds of the defaults ``d`` (float array): codes c with
    ``d <= dq_lo + c * dq_step`` up to rounding (``ceil``, 0 at least), 255 (no bound) when
    that would need more than 254."""
    x = np.ceil((d - dq_lo) / dq_step)
    return np.where(x > 254, 255, np.maximum(x, 0)).astype(np.uint8)


def _default_code(d, dq_lo, dq_step):
    """:func:`_default_codes` of one float (the online add's path, without numpy)."""
    x = math.ceil((d - dq_lo) / dq_step)
    return 255 if x > 254 else max(x, 0)


def _check_k(k):
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 0:
        raise ValueError(f"k must be an integer >= 0, got {k!r}")
    return int(k)


def _check_method(method):
    if not isinstance(method, str) or method not in _METHODS:
        raise ValueError(f"method must be one of {', '.join(map(repr, _METHODS))}, "
                         f"got {method!r}")
    return method


def _posterior_bounds(scores, lse_lo, lse_hi):
    """(lower, upper) bound of the top place's posterior from normaliser bounds, widened by
    the rounding tolerance so the exhaustive value (other rounding) stays inside."""
    if scores.size == 0:
        return (0.0, 0.0)
    s = float(scores[0])
    slack = _PRUNE_TOL * (1.0 + abs(s) + abs(lse_hi))
    return (float(np.exp(s - lse_hi - slack)), float(min(1.0, np.exp(s - lse_lo + slack))))


def _csr_parts(prefix, arrays):
    indptr = np.asarray(arrays[f"{prefix}_indptr"])
    indices = np.asarray(arrays[f"{prefix}_indices"])
    if indptr.ndim != 1 or indices.ndim != 1 or indptr.dtype.kind not in "iu" \
            or indices.dtype.kind not in "iu":
        raise ValueError(f"{prefix}_indptr/{prefix}_indices must be 1-D integer arrays")
    indptr = indptr.astype(np.int64)
    if indptr.size < 1 or indptr[0] != 0 or np.any(np.diff(indptr) < 0) \
            or indptr[-1] != indices.size:
        raise ValueError(f"{prefix}_indptr/{prefix}_indices are not a valid CSR layout")
    return indptr, indices.astype(np.int64)


def _csr_dense(prefix, arrays, V):
    """Dense uint8 (n, V) matrix from a saved CSR of word sets (checked)."""
    indptr, indices = _csr_parts(prefix, arrays)
    n = indptr.size - 1
    if indices.size and (indices.min() < 0 or indices.max() >= V):
        raise ValueError(f"{prefix}_indices has words outside [0, {V})")
    rows = np.repeat(np.arange(n), np.diff(indptr))
    out = np.zeros((n, V), dtype=np.uint8)
    out[rows, indices] = 1
    if int(out.sum()) != indices.size:
        raise ValueError(f"{prefix}_indices repeats a word within a row")
    return out
