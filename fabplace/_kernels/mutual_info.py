"""Pairwise mutual information of binary variables from co-occurrence counts (private kernel)."""
import math

from . import jit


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
        na0 = N - na1
        for b in range(a + 1, V):
            nb1 = n1[b]
            nb0 = N - nb1
            n11 = C[a, b]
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
            C[a, b] = mi
            C[b, a] = mi
    return C


_mutual_information_inplace_jit = jit(_mutual_information_inplace)
