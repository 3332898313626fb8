"""Nearest-member kernel of the compact map's fine step (ALGORITHMS.md section 16).

The fine step compares each query with the members of the clusters it searches. Grouped
per cluster, that was one distance call per cluster, whose fixed cost (~20 us of Python and
argument checks) outweighed the arithmetic on maps of a few hundred images; here every
(query, cluster) pair is one iteration of a compiled loop.
"""

import math

from . import jit


def _nearest_in_clusters(Q, members, indptr, indices, pair_query, pair_cluster, best_d, best_j):
    """Nearest member (euclidean) of each query over its searched clusters, in place.

    Parameters
    ----------
    Q : ndarray of float64, shape (n_q, D), C-contiguous
    members : ndarray of float64, shape (n_assigned, D), C-contiguous
        The assigned descriptors in cluster order: cluster a is rows ``indptr[a] : indptr[a + 1]``.
    indptr : ndarray of int64, shape (n_c + 1,)
    indices : ndarray of int64, shape (n_assigned,)
        Image index of each row of ``members``.
    pair_query, pair_cluster : ndarray of int64, shape (n_pairs,)
        Query i searches cluster a for every t with ``(pair_query[t], pair_cluster[t]) = (i, a)``.
    best_d : ndarray of float64, shape (n_q,)
        In: the best distance so far (inf if none); out: the nearest member's.
    best_j : ndarray of int64, shape (n_q,)
        In / out: its image index. Ties go to the smaller image index, so the result does
        not depend on the order of the pairs.

    Notes
    -----
    The distance is ``sqrt(sum((q - x)**2))`` over four running sums (dimensions d mod 4,
    added pairwise at the end), so it may differ from ``scipy.spatial.distance.cdist`` in
    the last bit; identical rows give exactly 0.
    """
    D = Q.shape[1]
    D4 = D - D % 4
    for t in range(pair_query.shape[0]):
        i = pair_query[t]
        a = pair_cluster[t]
        for p in range(indptr[a], indptr[a + 1]):
            # four running sums (dimensions d mod 4), then pairwise: independent chains the
            # compiler can keep in one vector register
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            s3 = 0.0
            for d in range(0, D4, 4):
                e0 = Q[i, d] - members[p, d]
                e1 = Q[i, d + 1] - members[p, d + 1]
                e2 = Q[i, d + 2] - members[p, d + 2]
                e3 = Q[i, d + 3] - members[p, d + 3]
                s0 += e0 * e0
                s1 += e1 * e1
                s2 += e2 * e2
                s3 += e3 * e3
            for d in range(D4, D):
                e0 = Q[i, d] - members[p, d]
                s0 += e0 * e0
            dist = math.sqrt((s0 + s1) + (s2 + s3))
            j = indices[p]
            if dist < best_d[i] or (dist == best_d[i] and j < best_j[i]):
                best_d[i] = dist
                best_j[i] = j
    return 0


_nearest_in_clusters_jit = jit(_nearest_in_clusters)
