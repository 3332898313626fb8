"""Hamming-space kernels for binary (packed-bit) descriptors.

Descriptors arrive as ``uint8`` packed bits (ORB: 32 bytes = 256 bits) and are viewed as
rows of ``uint64`` words (zero-padded to a multiple of 8 bytes, which leaves Hamming
distances unchanged). Every kernel is a plain Python function compiled with
:func:`fabplace._kernels.jit`; ``kernel.py_func`` is the same code run by the interpreter
(``prange`` is ``range`` there), which the tests compare against numpy references.

Private: call through :class:`fabplace.vocabulary.Vocabulary`.
"""
import numpy as np
from numba import prange, types
from numba.extending import intrinsic, overload

from . import jit

_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_LOW7 = np.uint64(0x7F)


def _popcount64(x):
    """Number of set bits of a uint64.

    Interpreted: SWAR bit counting without a multiply (so numpy never warns about
    overflow). Compiled: the overload below emits LLVM ``ctpop`` (one POPCNT instruction).
    """
    x = x - ((x >> np.uint64(1)) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    x = x + (x >> np.uint64(8))
    x = x + (x >> np.uint64(16))
    x = x + (x >> np.uint64(32))
    return x & _LOW7


@intrinsic
def _ctpop_u64(typingctx, x):
    if x != types.uint64:
        return None

    def codegen(context, builder, signature, args):
        return builder.ctpop(args[0])

    return types.uint64(types.uint64), codegen


@overload(_popcount64, jit_options={"nogil": True})
def _popcount64_compiled(x):
    if isinstance(x, types.Integer):
        def impl(x):
            return _ctpop_u64(np.uint64(x))

        return impl
    return None


def _hamming_row(X, i, C, j):
    # Accumulate in uint64: mixing int64 and uint64 would promote to float64 in numba.
    d = np.uint64(0)
    for w in range(X.shape[1]):
        d += _popcount64(X[i, w] ^ C[j, w])
    return np.int64(d)


_hamming_row = jit(_hamming_row)


_ROWS_PER_CHUNK = 64  # query rows sharing one distance buffer (one allocation per chunk)


def _distances_to_all(X, i, Ct, buf):
    """``buf[j] = popcount(X[i] ^ centre j)`` for every centre j.

    X : (N, W) uint64, Ct : (W, K) uint64, the centres transposed, buf : (K,) uint64 out.
    Word w of every centre is contiguous in ``Ct[w]``, so the loop over centres is a
    vectorisable stream (LLVM turns ``ctpop`` into VPOPCNTQ / a pshufb count), several
    times faster than one centre at a time along its row.
    """
    n_words, k = Ct.shape
    if n_words == 0:
        for j in range(k):
            buf[j] = np.uint64(0)
        return
    x = X[i, 0]
    for j in range(k):
        buf[j] = _popcount64(x ^ Ct[0, j])
    for w in range(1, n_words):
        x = X[i, w]
        for j in range(k):
            buf[j] += _popcount64(x ^ Ct[w, j])


_distances_to_all = jit(_distances_to_all)


# 256-bit descriptors (ORB, W = 4 uint64 words) take a specialised path. The distance and the
# centre index are packed into one key ``d << 32 | j``: the smallest key is the nearest centre
# with ties to the lowest index, and a branch-free min over a stream of centres vectorises
# (VPOPCNTQ where the CPU has it). Two query rows share each pass over the centres, so every
# centre word is loaded once for both. 1000 x 1500 words: 0.51 ms against 1.65 ms for the
# general loop below (same answers; tests/test_orb_speed.py).
_KEY_SHIFT = np.uint64(32)
_KEY_LOW = np.uint64(0xFFFFFFFF)
_KEY_MAX = np.uint64(0xFFFFFFFFFFFFFFFF)


def _keys_256(X, i, r, c0, c1, c2, c3, j):
    """The keys ``d << 32 | j`` of rows ``i`` and ``r`` of X against centre ``j``."""
    a0, a1, a2, a3 = c0[j], c1[j], c2[j], c3[j]
    jj = np.uint64(j)
    dx = (_popcount64(X[i, 0] ^ a0) + _popcount64(X[i, 1] ^ a1) + _popcount64(X[i, 2] ^ a2)
          + _popcount64(X[i, 3] ^ a3))
    dy = (_popcount64(X[r, 0] ^ a0) + _popcount64(X[r, 1] ^ a1) + _popcount64(X[r, 2] ^ a2)
          + _popcount64(X[r, 3] ^ a3))
    return (dx << _KEY_SHIFT) | jj, (dy << _KEY_SHIFT) | jj


_keys_256 = jit(_keys_256)


def _nearest_rows_256(X, lo, hi, Ct, labels, dists):
    """Rows ``lo:hi`` of :func:`_hamming_nearest` for W = 4 (needs at least one centre)."""
    k = Ct.shape[1]
    c0 = Ct[0]
    c1 = Ct[1]
    c2 = Ct[2]
    c3 = Ct[3]
    i = lo
    while i < hi:
        r = min(i + 1, hi - 1)  # the second row of the pass (the first again at an odd end)
        bx = _KEY_MAX
        by = _KEY_MAX
        for j in range(k):
            kx, ky = _keys_256(X, i, r, c0, c1, c2, c3, j)
            bx = min(bx, kx)
            by = min(by, ky)
        labels[i] = np.int64(bx & _KEY_LOW)
        dists[i] = np.int64(bx >> _KEY_SHIFT)
        labels[r] = np.int64(by & _KEY_LOW)
        dists[r] = np.int64(by >> _KEY_SHIFT)
        i += 2


_nearest_rows_256 = jit(_nearest_rows_256)


def _two_nearest_rows_256(X, Ct, best, d1, d2):
    """:func:`_hamming_two_nearest` for W = 4 (needs at least two centres).

    Each pass keeps the keys of two rows in buffers while it takes their minima, then knocks
    the nearest key out and takes the minimum again: the runner-up's distance, equal to
    ``d1`` when the minimum is tied (two keys of the same distance). A running
    second-minimum (``min(m2, max(m1, key))``) vectorises worse: 1000 x 1000 took 2.8 ms
    against 0.43 ms this way and 1.6 ms for the general loop.
    """
    n = X.shape[0]
    k = Ct.shape[1]
    c0 = Ct[0]
    c1 = Ct[1]
    c2 = Ct[2]
    c3 = Ct[3]
    keys_x = np.empty(k, dtype=np.uint64)
    keys_y = np.empty(k, dtype=np.uint64)
    i = 0
    while i < n:
        r = min(i + 1, n - 1)
        bx = _KEY_MAX
        by = _KEY_MAX
        for j in range(k):
            kx, ky = _keys_256(X, i, r, c0, c1, c2, c3, j)
            keys_x[j] = kx
            keys_y[j] = ky
            bx = min(bx, kx)
            by = min(by, ky)
        keys_x[bx & _KEY_LOW] = _KEY_MAX
        keys_y[by & _KEY_LOW] = _KEY_MAX
        sx = _KEY_MAX
        sy = _KEY_MAX
        for j in range(k):
            sx = min(sx, keys_x[j])
            sy = min(sy, keys_y[j])
        best[i] = np.int64(bx & _KEY_LOW)
        d1[i] = np.int64(bx >> _KEY_SHIFT)
        d2[i] = np.int64(sx >> _KEY_SHIFT)
        best[r] = np.int64(by & _KEY_LOW)
        d1[r] = np.int64(by >> _KEY_SHIFT)
        d2[r] = np.int64(sy >> _KEY_SHIFT)
        i += 2


_two_nearest_rows_256 = jit(_two_nearest_rows_256)


def _hamming_nearest(X, C, labels, dists):
    """Nearest row of ``C`` for every row of ``X`` (Hamming; ties -> lowest index).

    X : (N, W) uint64, C : (K, W) uint64, labels : (N,) int64 out, dists : (N,) int64 out.
    With K = 0 every label is -1 and every distance 2**62.
    """
    n = X.shape[0]
    k = C.shape[0]
    Ct = np.ascontiguousarray(C.T)  # (W, K): see _distances_to_all
    n_chunks = (n + _ROWS_PER_CHUNK - 1) // _ROWS_PER_CHUNK
    fast = X.shape[1] == 4 and k >= 1
    for c in prange(n_chunks):
        lo = c * _ROWS_PER_CHUNK
        hi = min(n, (c + 1) * _ROWS_PER_CHUNK)
        if fast:
            _nearest_rows_256(X, lo, hi, Ct, labels, dists)
            continue
        buf = np.empty(k, dtype=np.uint64)
        for i in range(lo, hi):
            _distances_to_all(X, i, Ct, buf)
            best = np.int64(-1)
            best_d = np.int64(1 << 62)
            for j in range(k):
                d = np.int64(buf[j])
                if d < best_d:  # strict: the first (lowest-index) minimum wins
                    best_d = d
                    best = j
            labels[i] = best
            dists[i] = best_d


_hamming_nearest_parallel = jit(_hamming_nearest, parallel=True)
_hamming_nearest = jit(_hamming_nearest)


def _hamming_two_nearest(X, C, best, d1, d2):
    """Nearest row of ``C`` for every row of ``X``, and the distance of the runner-up.

    X : (N, W) uint64, C : (K, W) uint64; out, each (N,) int64: ``best`` the index of the
    nearest row (ties -> lowest index), ``d1`` its distance, ``d2`` the second smallest
    distance counted with multiplicity (``d2 == d1`` when the minimum is tied; 2**62 when
    K < 2). These are what a k=2 nearest-neighbour match gives Lowe's ratio test: a match
    with ``d1 < ratio * d2`` (ratio <= 1) has a unique nearest row, so ``best`` is the
    same whatever order a matcher breaks ties in.
    """
    n = X.shape[0]
    k = C.shape[0]
    Ct = np.ascontiguousarray(C.T)  # (W, K): see _distances_to_all
    if X.shape[1] == 4 and k >= 2:
        _two_nearest_rows_256(X, Ct, best, d1, d2)
        return
    buf = np.empty(k, dtype=np.uint64)
    for i in range(n):
        _distances_to_all(X, i, Ct, buf)
        b = np.int64(-1)
        m1 = np.int64(1 << 62)
        m2 = np.int64(1 << 62)
        for j in range(k):
            d = np.int64(buf[j])
            if d < m2:
                if d < m1:  # strict: the first (lowest-index) minimum stays the best
                    m2 = m1
                    m1 = d
                    b = j
                else:
                    m2 = d
        best[i] = b
        d1[i] = m1
        d2[i] = m2


_hamming_two_nearest = jit(_hamming_two_nearest)


def _hamming_distances(X, C, out):
    """Full distance matrix ``out[i, j] = popcount(X[i] ^ C[j])``; out : (N, K) int64."""
    for i in prange(X.shape[0]):
        for j in range(C.shape[0]):
            out[i, j] = _hamming_row(X, i, C, j)


_hamming_distances = jit(_hamming_distances)


def _majority_update(X, labels, old_centres, counts):
    """Bitwise majority of each cluster's members.

    X : (N, W) uint64 members, labels : (N,) int64 in [0, K), old_centres : (K, W) uint64,
    counts : (K,) int64 out (cluster sizes). Returns new centres (K, W) uint64: bit b of
    centre c is 1 when more than half of c's members have it set, 0 when fewer, and the
    old centre's bit on an exact tie (so a tie never moves a centre). Empty clusters keep
    their old centre.
    """
    n, n_words = X.shape
    k = old_centres.shape[0]
    n_bits = n_words * 64
    ones = np.zeros((k, n_bits), dtype=np.int64)
    for c in range(k):
        counts[c] = 0
    for i in range(n):
        c = labels[i]
        counts[c] += 1
        for w in range(n_words):
            v = X[i, w]
            base = w * 64
            for b in range(64):
                ones[c, base + b] += np.int64((v >> np.uint64(b)) & np.uint64(1))
    centres = old_centres.copy()
    for c in range(k):
        m = counts[c]
        if m == 0:
            continue
        for w in range(n_words):
            word = np.uint64(0)
            old = old_centres[c, w]
            base = w * 64
            for b in range(64):
                twice = 2 * ones[c, base + b]
                if twice > m:
                    bit = np.uint64(1)
                elif twice < m:
                    bit = np.uint64(0)
                else:
                    bit = (old >> np.uint64(b)) & np.uint64(1)
                word |= bit << np.uint64(b)
            centres[c, w] = word
    return centres


_majority_update = jit(_majority_update)


def _kmeanspp_hamming(X, k, first, uniforms):
    """k-means++ seeding in Hamming space with D^2 weights.

    X : (N, W) uint64, k : number of centres, first : index of the first centre,
    uniforms : (k,) float64 pre-drawn uniforms in [0, 1) (so the caller owns the RNG).
    Returns (k,) int64 row indices of X. When every remaining point coincides with a
    chosen centre (all weights 0) the index ``int(u * N)`` is used.
    """
    n = X.shape[0]
    chosen = np.empty(k, dtype=np.int64)
    closest = np.empty(n, dtype=np.float64)
    chosen[0] = first
    for i in range(n):
        d = np.float64(_hamming_row(X, i, X, first))
        closest[i] = d * d
    for c in range(1, k):
        total = 0.0
        for i in range(n):
            total += closest[i]
        if total <= 0.0:
            idx = min(int(uniforms[c] * n), n - 1)
        else:
            target = uniforms[c] * total
            acc = 0.0
            idx = n - 1
            for i in range(n):
                acc += closest[i]
                if acc > target and closest[i] > 0.0:
                    idx = i
                    break
        chosen[c] = idx
        for i in range(n):
            d = np.float64(_hamming_row(X, i, X, idx))
            d2 = d * d
            if d2 < closest[i]:
                closest[i] = d2
    return chosen


_kmeanspp_hamming = jit(_kmeanspp_hamming)
