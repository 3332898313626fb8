"""Global-descriptor matching beside FAB-MAP, and the fusion of the two.

FAB-MAP ranks places by words and binarised bits; a whole-image descriptor (the
patch-normalised thumbnail by default) ranks them by coarse layout, which survives small
images, few keypoints and illumination change where words do not. The fused per-frame
log-likelihood keeps FAB-MAP's layout and meaning (column 0 = new place):

    l'(i, 0) = l(i, 0)
    l'(i, j) = l(i, j) + w * sd_i * z(i, j)

where ``z`` is the query's similarity to place j z-scored over the places, ``sd_i`` the
spread of FAB-MAP's log-likelihoods over the places for this query and ``w`` the weight.
The descriptor thus moves a place by ``w`` of FAB-MAP's own typical difference between two
places per standard deviation of similarity, whatever the vocabulary size; the new place
gets no descriptor evidence (it has no image), so an unfamiliar query still goes to it
when FAB-MAP says so. ``w = 0`` is plain FAB-MAP.
"""
from __future__ import annotations

import numpy as np

from ._kernels.sequence import (
    _abs_sums,
    _neg_normalized_sad,
    _neg_normalized_sad_circular,
    _neg_normalized_sad_circular_serial,
    _neg_normalized_sad_serial,
)

__all__ = ["MATRIX_SIMILARITIES", "SIMILARITIES", "SPREADS", "DescriptorMap", "fuse_descriptor_similarity", "similarity_matrix"]


def _rows(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2:
        raise ValueError(f"{name} must be (n, D) or (D,), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


#: Similarity measures between descriptors (:class:`DescriptorMap`, the online map, takes
#: "sad" and "correlation").
SIMILARITIES = ("sad", "correlation")
#: ... and :func:`similarity_matrix` also "sad_circular" (360-degree panoramas).
MATRIX_SIMILARITIES = ("sad", "sad_circular", "correlation")


def similarity_matrix(queries, places, *, similarity: str = "sad", width: int | None = None) -> np.ndarray:
    """Similarity of every query descriptor to every place descriptor.

    Parameters
    ----------
    queries : array-like, shape (n_query, D)
    places : array-like, shape (n_map, D)
    similarity : {"sad", "sad_circular", "correlation"}
        ``"sad"``: SeqSLAM's sum of absolute differences, divided by the pair's mean
        absolute value, negated (in [-2, 0]). Plain SAD would make a flat reference (a dark
        or blank frame, all zeros after patch normalisation) close to every query; the
        division makes it as far as can be. ``"sad_circular"``: the same at the best of the
        ``width`` circular shifts of the query's columns (the descriptors are images of
        ``width`` columns flattened row by row, e.g. thumbnails of 360-degree panoramas,
        which a change of heading rolls); ``width`` times the arithmetic of ``"sad"``, about 9x
        its time (all shifts of a column in one vectorised loop).
        ``"correlation"``: the mean product, which is the correlation for zero-mean,
        unit-variance vectors.
    width : int, optional
        Columns of the descriptor images; needed by ``"sad_circular"`` (and must divide D).

    Returns
    -------
    ndarray of float64, shape (n_query, n_map)
        Higher = more similar.
    """
    Q = _rows(queries, "queries")
    P = _rows(places, "places")
    if similarity not in MATRIX_SIMILARITIES:
        raise ValueError(f"similarity must be one of {MATRIX_SIMILARITIES}, got {similarity!r}")
    if P.shape[0] and Q.shape[1] != P.shape[1]:
        raise ValueError(f"descriptor lengths differ: queries {Q.shape[1]}, places {P.shape[1]}")
    if similarity == "sad_circular":
        if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or width < 1 \
                or Q.shape[1] % int(width):
            raise ValueError(f"sad_circular needs width, a column count dividing the descriptor "
                             f"length {Q.shape[1]}; got {width!r}")
    return _similarity(Q, P, similarity, width=None if width is None else int(width))


def _similarity(Q: np.ndarray, P: np.ndarray, similarity: str, p_abs: np.ndarray | None = None,
                width: int | None = None) -> np.ndarray:
    """:func:`similarity_matrix` on validated float64 arrays; ``p_abs`` = sum |P_j| if known."""
    if P.shape[0] == 0:  # an empty map (its length may be unknown yet: shape (0, 0))
        return np.zeros((Q.shape[0], 0))
    if similarity == "correlation":
        return (Q @ P.T) / max(Q.shape[1], 1)
    out = np.empty((Q.shape[0], P.shape[0]))
    if out.size and Q.shape[1]:
        Q, P = np.ascontiguousarray(Q), np.ascontiguousarray(P)
        if p_abs is None:
            p_abs = _abs_sums(P)
        if similarity == "sad_circular":
            kernel = _neg_normalized_sad_circular if Q.shape[0] >= 8 else _neg_normalized_sad_circular_serial
            kernel(Q, P, _abs_sums(Q), np.ascontiguousarray(p_abs), int(width), out)
        else:
            kernel = _neg_normalized_sad if Q.shape[0] >= 8 else _neg_normalized_sad_serial
            kernel(Q, P, _abs_sums(Q), np.ascontiguousarray(p_abs), out)
    else:
        out[:] = 0.0
    return out


class DescriptorMap:
    """The places' global descriptors, appended in the order places join the map.

    Parameters
    ----------
    n_dims : int, optional
        Descriptor length; taken from the first :meth:`add` when omitted.
    similarity : {"sad", "correlation"}
        See :func:`similarity_matrix`.
    """

    def __init__(self, n_dims: int | None = None, *, similarity: str = "sad"):
        if similarity not in SIMILARITIES:
            raise ValueError(f"similarity must be one of {SIMILARITIES}, got {similarity!r}")
        self.n_dims = n_dims
        self.similarity_name = similarity
        # amortised growth (capacity doubles): an online map gains one place per frame
        self._buf = np.zeros((0, n_dims or 0))
        self._abs = np.zeros(0)  # sum |descriptor| per place, for the normalised SAD
        self._n = 0

    @property
    def n_places(self) -> int:
        return self._n

    def add(self, descriptors) -> None:
        """Append one descriptor (D,) or several (n, D)."""
        d = _rows(descriptors, "descriptors")
        if self.n_dims is None:
            self.n_dims = d.shape[1]
        elif d.shape[1] != self.n_dims:
            raise ValueError(f"descriptor has length {d.shape[1]}, the map holds length {self.n_dims}")
        need = self._n + d.shape[0]
        if need > self._buf.shape[0] or self._buf.shape[1] != self.n_dims:
            cap = max(need, 2 * self._buf.shape[0], 16)
            buf = np.zeros((cap, self.n_dims))
            absum = np.zeros(cap)
            if self._n:
                buf[: self._n] = self._buf[: self._n]
                absum[: self._n] = self._abs[: self._n]
            self._buf, self._abs = buf, absum
        self._buf[self._n : need] = d
        self._abs[self._n : need] = _abs_sums(np.ascontiguousarray(d))
        self._n = need

    @property
    def matrix(self) -> np.ndarray:
        """All descriptors, shape (n_places, D) (a view; do not modify)."""
        return self._buf[: self._n] if self._n else np.zeros((0, self.n_dims or 0))

    def similarity(self, query, n_places: int | None = None) -> np.ndarray:
        """Similarity of one query (D,) to the first ``n_places`` places (all by default)."""
        n = self._n if n_places is None else min(int(n_places), self._n)
        q = _rows(query, "query")
        if n and q.shape[1] != self.n_dims:
            raise ValueError(f"descriptor lengths differ: query {q.shape[1]}, places {self.n_dims}")
        return _similarity(q, self._buf[:n], self.similarity_name, self._abs[:n])[0]


#: How the spread of a FAB-MAP row is measured.
SPREADS = ("mad", "std")


def _row_spread(row: np.ndarray, spread: str) -> float:
    if spread == "std":
        return float(row.std())
    # median absolute deviation, scaled to the standard deviation of a normal sample: a few
    # revisited places far above the bulk do not inflate it
    med = np.median(row)
    return 1.4826 * float(np.median(np.abs(row - med)))


def fuse_descriptor_similarity(log_likelihood, similarity, weight: float, *, spread: str = "mad") -> np.ndarray:
    """Add global-descriptor evidence to FAB-MAP log-likelihoods.

    Parameters
    ----------
    log_likelihood : array-like, shape (1 + n_map,) or (n_query, 1 + n_map)
        FAB-MAP log-likelihoods, column 0 = new place.
    similarity : array-like, shape (n_map,) or (n_query, n_map)
        Descriptor similarity of the query to each place (higher = closer).
    weight : float
        ``w >= 0``; 0 returns the log-likelihoods unchanged.
    spread : {"mad", "std"}
        FAB-MAP's spread over the places: the median absolute deviation (robust: when
        FAB-MAP has a clear peak, the peak does not inflate the descriptor's weight) or
        the standard deviation.

    Returns
    -------
    ndarray of float64, the shape of ``log_likelihood``

    Notes
    -----
    A query whose FAB-MAP row has no spread over the places (no words, one place) uses a
    spread of 1 nat, so the descriptor alone still ranks the places.
    """
    from .sequence import contrast_normalize

    ll = np.asarray(log_likelihood, dtype=np.float64)
    one = ll.ndim == 1
    L = ll[None, :] if one else ll
    S = np.asarray(similarity, dtype=np.float64)
    S = S[None, :] if S.ndim == 1 else S
    if L.ndim != 2 or S.shape != (L.shape[0], L.shape[1] - 1):
        raise ValueError(f"similarity of shape {S.shape} does not fit log_likelihood of shape {ll.shape}")
    if spread not in SPREADS:
        raise ValueError(f"spread must be one of {SPREADS}, got {spread!r}")
    if not (np.isfinite(weight) and weight >= 0):
        raise ValueError(f"descriptor weight must be >= 0; got {weight}")
    out = L.copy()
    if weight == 0 or L.shape[1] < 2:
        return out[0] if one else out
    places = L[:, 1:]
    ok = np.isfinite(places)
    sd = np.ones(L.shape[0])
    for i in range(L.shape[0]):
        row = places[i, ok[i]]
        if row.size >= 2:
            s = _row_spread(row, spread)
            if s > 1e-12 * (1.0 + abs(float(np.median(row)))):
                sd[i] = s
    z = contrast_normalize(np.where(ok, S, -np.inf))
    out[:, 1:] = np.where(ok, places + weight * sd[:, None] * z, places)
    return out[0] if one else out
