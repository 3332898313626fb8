"""The place-map protocol that every FAB-MAP variant honours, and the code they share.

:class:`PlaceMap` is the base of :class:`~fabplace.fabmap.FabMap` (exact FAB-MAP 1.0, ALGORITHMS.md
section 10), :class:`~fabplace.fabmap_fast.FabMapLUT` / :class:`~fabplace.fabmap_fast.FabMapFBO`
(openFABMAP's approximations, section 13) and :class:`~fabplace.fabmap2.FabMap2` (inverted index,
section 12). It owns what they have in common: the observation model built from a Chow-Liu tree
and a detector model, frame bookkeeping (:meth:`~PlaceMap.add`, :meth:`~PlaceMap.update_place`),
the training sample draw of the sampled new place (:meth:`~PlaceMap.add_training`),
observation checks, :meth:`~PlaceMap.localize` (section 11) and the shared parts of
``save`` / ``load`` (tree, detector model, frames, random state, header). A variant supplies
its place models and how it scores them.

What the scores mean (the same in every variant)
------------------------------------------------
``compare(Z)[k, 1 + i]`` = ``log_likelihood(Z)[k, i]`` is log p(Z_k | L_i) **up to a per-query
constant** c(Z_k), and ``compare(Z)[k, 0]`` = ``new_place_log_likelihood(Z)[k]`` is
log p(Z_k | new place) up to the same constant. :meth:`~PlaceMap.log_likelihood_offset` returns
c(Z_k):

- FAB-MAP 1.0 maps (FabMap, FabMapLUT, FabMapFBO): c = 0, the scores are log-likelihoods
  (openFABMAP ``FabMap1::getLikelihoods``; LUT and FBO approximate them);
- FabMap2: c = log p(Z_k | a place that has observed nothing), ``sum_q L(z_q, z_pq, Lz_q = 0)``
  (section 12; openFABMAP's ``FabMap2`` reports the same relative scores).

So ``compare(Z) + log_likelihood_offset(Z)[:, None]`` is log p(Z | hypothesis) in every variant,
differences between hypotheses (log-likelihood ratios) need no offset, and the posterior, which a
constant shared by all hypotheses cannot change, is computed from ``compare`` as is. FabMap2 does
not add the constant itself: it costs O(V) per query that the inverted index exists to avoid, and
would change the last bits of every posterior and of its ``top_k`` / ``search`` scores.

Results use openFABMAP's layout: column 0 = new place, column j + 1 = place j.
"""
from __future__ import annotations

import logging
import numbers
import os
from pathlib import Path

import numpy as np

from .chow_liu import ChowLiuTree
from .exceptions import FormatError, NotFittedError
from .io import HeaderParams, float_array, int_array, load_npz, save_npz
from .posterior import PlaceMatch, log_posterior, smoothed_posterior
from .validation import check_observations as _check_binary, check_random_state
from .validation import jsonable_random_state

logger = logging.getLogger(__name__)

__all__ = [
    "PlaceMap", "MODELS", "NEW_PLACE_MODELS", "PARALLEL_MIN_PLACES", "check_map_params",
    "detector_array", "term_tables", "updated_models", "place_match",
    "csr_arrays", "saved_map_settings", "saved_frames", "saved_sample_indices",
]

#: Observation models: words conditioned on their tree parent, or independent.
MODELS = ("chow_liu", "naive_bayes")
#: New-place models (None: no new place).
NEW_PLACE_MODELS = ("mean_field", "sampled", None)
#: Above this many places the prange likelihood kernels beat the serial ones clearly
#: (2 cores: 2x at 1000 places); both give bit-identical results.
PARALLEL_MIN_PLACES = 256

# arrays of the map's tree inside a saved map (ChowLiuTree.to_arrays, prefixed)
_TREE_ARRAYS = ("tree_parent", "tree_p", "tree_p_given_parent_present",
                "tree_p_given_parent_absent", "tree_order", "tree_edge_mi")


# ------------------------------------------------------------------------------------------
# the observation model (ALGORITHMS.md section 10)
def check_map_params(owner, tree, model, new_place, n_samples, smoothing) -> None:
    """Validate the constructor parameters every place map shares.

    Parameters
    ----------
    owner : str
        Class name, for the not-fitted message.
    tree : ChowLiuTree
        Must be fitted.
    model : {"chow_liu", "naive_bayes"}
    new_place : {"mean_field", "sampled", None}
    n_samples : int >= 1
    smoothing : float in [0, 1]

    Raises
    ------
    TypeError, NotFittedError, ValueError
    """
    if not isinstance(tree, ChowLiuTree):
        raise TypeError(f"tree must be a fitted ChowLiuTree, got {type(tree).__name__}")
    if not hasattr(tree, "parent_"):
        raise NotFittedError(f"{owner} needs a fitted ChowLiuTree: call tree.fit(X) first")
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if new_place not in NEW_PLACE_MODELS:
        raise ValueError(f"new_place must be one of {NEW_PLACE_MODELS}, got {new_place!r}")
    if isinstance(n_samples, bool) or not isinstance(n_samples, numbers.Integral) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if isinstance(smoothing, bool) or not isinstance(smoothing, numbers.Real) \
            or not np.isfinite(smoothing) or not 0.0 <= smoothing <= 1.0:
        raise ValueError(f"smoothing must be a float in [0, 1], got {smoothing!r}")


def detector_array(value, name, V) -> np.ndarray:
    """A detector probability (scalar or one per word) as float64 of shape (V,).

    Parameters
    ----------
    value : float or array-like of shape (V,)
        p(z_q = 1 | e_q = s) for one state s.
    name : str
        Parameter name, for messages.
    V : int
        Number of words.

    Returns
    -------
    ndarray of float64, shape (V,), C-contiguous

    Raises
    ------
    TypeError
        A bool, a non-real scalar or a non-float array.
    ValueError
        Wrong shape, NaN / inf, or values outside [0, 1].
    """
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a probability or an array of shape ({V},), got {value!r}")
    if np.isscalar(value) and not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real probability, got {value!r}")
    arr = np.asarray(value)
    if arr.dtype == object or arr.dtype.kind not in "iuf":
        raise TypeError(f"{name} has dtype {arr.dtype}; expected floats")
    arr = arr.astype(np.float64)
    if arr.ndim == 0:
        arr = np.full(V, float(arr))
    elif arr.shape != (V,):
        raise ValueError(f"{name} must be a scalar or have shape ({V},) (one value per word), "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf; it must be a probability in [0, 1]")
    if np.any((arr < 0) | (arr > 1)):
        raise ValueError(f"{name} must lie in [0, 1], got values in [{arr.min()}, {arr.max()}]")
    return np.ascontiguousarray(arr)


def term_tables(parent, p, c1, c0, pzge, pzgne, model) -> np.ndarray:
    """8-entry table per word: ``T[q, a, b, s] = p(z_q = a | e_q = s, z_parent = b)``.

    Chow-Liu (ALGORITHMS.md section 10, the paper's appendix form):
    beta / (alpha + beta) with alpha = p(z_q=a) p(z_q=!a | e_q=s) p(z_q=!a | z_p=b),
    beta = p(z_q=!a) p(z_q=a | e_q=s) p(z_q=a | z_p=b). A root (and every word under naive
    Bayes) uses p(z_q = a | e_q = s), which is what the formula gives when the root is
    conditioned on itself with its marginal (openFABMAP's convention).

    Parameters
    ----------
    parent : ndarray of int, shape (V,)
        Tree parent of each word, -1 for roots.
    p, c1, c0 : ndarray of float64, shape (V,)
        p(z_q = 1), p(z_q = 1 | z_parent = 1), p(z_q = 1 | z_parent = 0).
    pzge, pzgne : ndarray of float64, shape (V,)
        Detector model p(z_q = 1 | e_q = 1), p(z_q = 1 | e_q = 0).
    model : {"chow_liu", "naive_bayes"}

    Returns
    -------
    ndarray of float64, shape (V, 2, 2, 2), C-contiguous

    Raises
    ------
    ValueError
        A Chow-Liu term is 0/0 (the tree has probabilities of exactly 0 or 1 there).
    """
    V = p.size
    det = np.empty((V, 2, 2))  # det[q, a, s] = p(z_q = a | e_q = s)
    det[:, 1, 1] = pzge
    det[:, 0, 1] = 1.0 - pzge
    det[:, 1, 0] = pzgne
    det[:, 0, 0] = 1.0 - pzgne
    T = np.empty((V, 2, 2, 2))
    T[:] = det[:, :, None, :]
    if model == "chow_liu":
        marg = np.stack([1.0 - p, p], axis=1)  # marg[q, a]
        cond = np.empty((V, 2, 2))  # cond[q, a, b] = p(z_q = a | z_parent = b)
        cond[:, 1, 1] = c1
        cond[:, 1, 0] = c0
        cond[:, 0, :] = 1.0 - cond[:, 1, :]
        nonroot = parent >= 0
        for a in (0, 1):
            for b in (0, 1):
                for s in (0, 1):
                    alpha = marg[:, a] * det[:, 1 - a, s] * cond[:, 1 - a, b]
                    beta = marg[:, 1 - a] * det[:, a, s] * cond[:, a, b]
                    den = alpha + beta
                    bad = nonroot & ~(den > 0)
                    if np.any(bad):
                        q = int(np.flatnonzero(bad)[0])
                        raise ValueError(
                            f"p(z_q={a} | e_q={s}, z_parent={b}) is undefined (0/0) for word {q}: "
                            "the tree has probabilities of exactly 0 or 1 there. Use a smoothed "
                            "tree (smoothing_eps > 0) or detector probabilities inside (0, 1)")
                    with np.errstate(invalid="ignore", divide="ignore"):
                        T[nonroot, a, b, s] = (beta / den)[nonroot]
    return np.ascontiguousarray(T)


def updated_models(pi, Z, pzge, pzgne) -> np.ndarray:
    """One recursive location-model update per row (naive in e, ALGORITHMS.md section 10).

    pi <- p(z|e=1) pi / (p(z|e=1) pi + p(z|e=0) (1 - pi)).

    Parameters
    ----------
    pi : ndarray of float64, shape (n, V) or (1, V)
        Location models p(e_q = 1 | L) before the observation.
    Z : ndarray of {0, 1}, shape (n, V)
    pzge, pzgne : ndarray of float64, shape (V,)
        Detector model.

    Returns
    -------
    ndarray of float64, shape (n, V)

    Raises
    ------
    ValueError
        An observation that is impossible under the detector model given the place model.
    """
    z = Z.astype(bool)
    a = np.where(z, pzge, 1.0 - pzge)
    b = np.where(z, pzgne, 1.0 - pzgne)
    num = a * pi
    den = num + b * (1.0 - pi)
    if np.any(den <= 0):
        row, q = np.argwhere(den <= 0)[0]
        raise ValueError(f"observation row {row} is impossible under the detector model at word "
                         f"{q} (p(z | e) = 0 for both states given the place model)")
    return num / den


# ------------------------------------------------------------------------------------------
# results and persistence helpers
def place_match(log_likelihood, log_prior=None, *, smoothing) -> PlaceMatch:
    """The :class:`~fabplace.posterior.PlaceMatch` of one query's hypothesis scores.

    The log-posterior is computed once and the smoothed posterior derived from it (both as
    :func:`~fabplace.posterior.log_posterior` and :func:`~fabplace.posterior.posterior`
    give them, bit for bit).

    Parameters
    ----------
    log_likelihood : ndarray of float64, shape (1 + n_places,)
        Column 0 = new place; any per-query constant may be included (it cancels).
    log_prior : array-like of float, shape (1 + n_places,), optional
        Log prior; -inf = impossible (excluded from the smoothing). None = uniform.
    smoothing : float in [0, 1]
        openFABMAP's ``sFactor``.

    Returns
    -------
    PlaceMatch
    """
    lpost = log_posterior(log_likelihood, log_prior)
    return PlaceMatch(log_likelihood=log_likelihood, log_posterior=lpost,
                      posterior=smoothed_posterior(lpost, log_prior, smoothing=smoothing))


def csr_arrays(prefix, rows, dtype=np.int32) -> dict:
    """``{prefix_indptr, prefix_indices}`` (CSR, indptr int64) of a list of 1-D integer arrays."""
    indptr = np.zeros(len(rows) + 1, dtype=np.int64)
    indptr[1:] = np.cumsum([r.size for r in rows], dtype=np.int64)
    indices = np.concatenate(rows).astype(dtype) if rows else np.empty(0, dtype=dtype)
    return {f"{prefix}_indptr": indptr, f"{prefix}_indices": indices}


def saved_map_settings(hp, arrays, path, V) -> dict:
    """Constructor keywords of a saved map, validated (shared by every variant's loader).

    Parameters
    ----------
    hp : fabplace.io.HeaderParams
        The file's header params.
    arrays : dict of str to ndarray
        The file's arrays (``p_obs_given_exists`` / ``p_obs_given_absent``: () or (V,)).
    path : path-like
        The file, for messages.
    V : int
        Words of the map's tree.

    Returns
    -------
    dict
        ``p_obs_given_exists``, ``p_obs_given_absent``, ``model``, ``new_place``,
        ``n_samples``, ``smoothing``, ``random_state``.

    Raises
    ------
    FormatError
        A missing or ill-typed parameter, or detector arrays of the wrong shape or range.
    """
    def det(name):
        a = float_array(arrays, name, path, low=0.0, high=1.0)
        if a.shape not in ((), (V,)):
            raise FormatError(f"{path}: array {name!r} has shape {a.shape}, expected () or ({V},)")
        return float(a) if a.ndim == 0 else a

    if hp.integer("n_words", low=0, default=V) != V:
        raise FormatError(f"{path}: header says {hp.raw('n_words')} words, the tree has {V}")
    return dict(
        p_obs_given_exists=det("p_obs_given_exists"),
        p_obs_given_absent=det("p_obs_given_absent"),
        model=hp.choice("model", MODELS),
        new_place=hp.choice("new_place", NEW_PLACE_MODELS),
        n_samples=hp.integer("n_samples", low=1),
        smoothing=hp.real("smoothing", low=0.0, high=1.0),
        # what numpy's RandomState accepts as a seed
        random_state=hp.integer("random_state", low=0, high=2**32 - 1, default=None,
                                none_ok=True),
    )


def saved_frames(arrays, path, n) -> list[list[int]]:
    """Frame ids of each of the ``n`` places from a saved map's ``frames_indptr`` (n + 1,)
    and ``frames_indices`` arrays; FormatError naming ``path`` if they are not valid CSR."""
    indptr = int_array(arrays, "frames_indptr", path, low=0)
    indices = int_array(arrays, "frames_indices", path)
    if indptr.shape != (n + 1,) or indptr[0] != 0 or np.any(np.diff(indptr) < 0) \
            or indptr[-1] != indices.size:
        raise FormatError(f"{path}: frames_indptr/frames_indices are not a valid CSR layout "
                          f"for {n} places")
    return [indices[indptr[i]:indptr[i + 1]].tolist() for i in range(n)]


def saved_sample_indices(arrays, path, n_s) -> np.ndarray:
    """A saved map's ``training_indices``: int64 (n_s,), sorted, distinct, >= 0 (checked)."""
    idx = int_array(arrays, "training_indices", path, low=0)
    if idx.shape != (n_s,) or np.any(np.diff(idx) <= 0):
        raise FormatError(f"{path}: training_indices must be {n_s} sorted distinct non-negative "
                          "integers, one per training sample")
    return idx


# ------------------------------------------------------------------------------------------
class PlaceMap:
    """Base of the FAB-MAP place maps: the protocol and its shared implementation.

    Not used directly: build a :class:`~fabplace.fabmap.FabMap`, ``FabMapLUT``, ``FabMapFBO``
    or ``FabMap2`` (or :func:`fabplace.maps.make_map`). The parameters below are those of every
    variant.

    Parameters
    ----------
    tree : ChowLiuTree
        Fitted; its arrays are snapshotted (see :class:`~fabplace.fabmap.FabMap` for all
        parameters and their defaults, which every variant shares).
    p_obs_given_exists, p_obs_given_absent : float or array-like of shape (V,)
        The detector model.
    model, new_place, n_samples, smoothing, random_state
        Observation model, new-place model, samples drawn for it, ``sFactor``, seed.

    Notes
    -----
    The protocol (what callers of any variant may use): :attr:`n_places`, :attr:`n_words`,
    :attr:`place_frames_`, :attr:`training_indices_`, :meth:`add`, :meth:`update_place`,
    :meth:`add_training`, :meth:`compare`, :meth:`log_likelihood` (optionally restricted to
    some places), :meth:`new_place_log_likelihood`, :meth:`log_likelihood_offset`,
    :meth:`localize`, :meth:`check_observations`, :meth:`check_observation`,
    :meth:`same_model_as`, :meth:`place_models`, :meth:`get_params`, :meth:`empty_like`,
    ``save`` and ``load``. The meaning of the scores is in the module docstring.
    :meth:`compare_trusted` and :meth:`add_trusted` are the per-frame path of the online
    loops: one observation that the caller has already checked, the same bits as
    :meth:`compare` / :meth:`add`; a variant may override them with a faster path.

    A variant implements ``n_places``, ``_init_places``, ``_add_places``, ``_update_place_model``,
    ``_set_training_samples``, ``_has_training_samples``, ``_place_scores``,
    ``_mean_field_new_place``, ``_sampled_new_place``, ``place_models``, ``_model_arrays``
    and its own ``load``.
    """

    #: registry name (:data:`fabplace.maps.VARIANTS`)
    variant: str = ""
    #: what the per-query constant of the scores is: "none" (log-likelihoods) or
    #: "empty_place" (minus the log-likelihood of a place that has observed nothing)
    score_offset: str = "none"
    #: file kind written by ``save``
    _KIND: str = ""
    FORMAT_VERSION = 1

    def __init__(self, tree, *, p_obs_given_exists=0.39, p_obs_given_absent=0.005,
                 model="chow_liu", new_place="mean_field", n_samples=3000, smoothing=0.99,
                 random_state=None):
        check_map_params(type(self).__name__, tree, model, new_place, n_samples, smoothing)
        self.tree = tree
        self.p_obs_given_exists = p_obs_given_exists
        self.p_obs_given_absent = p_obs_given_absent
        self.model = model
        self.new_place = new_place
        self.n_samples = int(n_samples)
        self.smoothing = float(smoothing)
        self.random_state = random_state

        V = tree.n_words_
        # snapshot of the tree: the map's meaning must not change if the tree is refit
        self._tree_arrays = {k: np.array(v, copy=True) for k, v in tree.to_arrays().items()}
        self._tree_params = tree.save_params()
        self._pzge = detector_array(p_obs_given_exists, "p_obs_given_exists", V)
        self._pzgne = detector_array(p_obs_given_absent, "p_obs_given_absent", V)
        par = self._tree_arrays["parent"]
        self._prior = np.ascontiguousarray(self._tree_arrays["p"], dtype=np.float64)
        self._tables = term_tables(par, self._prior,
                                   self._tree_arrays["p_given_parent_present"],
                                   self._tree_arrays["p_given_parent_absent"],
                                   self._pzge, self._pzgne, model)
        # roots are their own parent: the kernels index z[parent] without a branch
        self._kernel_parent = np.ascontiguousarray(np.where(par >= 0, par, np.arange(V)),
                                                   dtype=np.int64)
        self._n_words = V
        self._frames: list[list[int]] = []
        self._n_frames = 0
        self._training_indices = None
        self._init_places()

    # ------------------------------------------------------------------ properties
    @property
    def n_places(self) -> int:
        """Number of places in the map."""
        raise NotImplementedError

    @property
    def n_words(self) -> int:
        """Number of observation bits V."""
        return self._n_words

    @property
    def place_frames_(self) -> list[list[int]]:
        """Frame ids of each place's observations (a copy)."""
        return [list(f) for f in self._frames]

    @property
    def training_indices_(self) -> np.ndarray:
        """Rows of the :meth:`add_training` input used as samples (sorted)."""
        if self._training_indices is None:
            raise NotFittedError("no training samples: call add_training(X) first")
        return self._training_indices.copy()

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(n_words={self._n_words}, n_places={self.n_places}, "
                f"model={self.model!r}, new_place={self.new_place!r})")

    def get_params(self) -> dict:
        """Constructor keywords of this map (all but ``tree``), as given.

        Returns
        -------
        dict
            ``type(self)(self.tree, **self.get_params())`` builds an empty map of this variant
            with the same settings.
        """
        return dict(p_obs_given_exists=self.p_obs_given_exists,
                    p_obs_given_absent=self.p_obs_given_absent, model=self.model,
                    new_place=self.new_place, n_samples=self.n_samples,
                    smoothing=self.smoothing, random_state=self.random_state)

    def empty_like(self, **overrides) -> "PlaceMap":
        """An empty map of the same variant, tree and settings (``overrides`` replace some).

        Parameters
        ----------
        **overrides
            Constructor keywords to change, e.g. ``new_place=None``.

        Returns
        -------
        PlaceMap
            Of ``type(self)``; with no overrides of the detector model or ``model``, its
            :meth:`same_model_as` this map is True (unless the tree was refit since).
        """
        return type(self)(self.tree, **{**self.get_params(), **overrides})

    def same_model_as(self, other) -> bool:
        """Whether ``other`` scores observations with the same observation model, on the
        same scale (so its scores and this map's can be mixed in one posterior).

        Same tree snapshot terms, detector model, ``model`` and :attr:`score_offset`
        convention. The approximation of a LUT / FBO map is not part of the model: an exact
        and a LUT map built alike are the same model.

        Parameters
        ----------
        other : object

        Returns
        -------
        bool
        """
        return (isinstance(other, PlaceMap) and other.score_offset == self.score_offset
                and other._n_words == self._n_words
                and np.array_equal(other._tables, self._tables)
                and np.array_equal(other._kernel_parent, self._kernel_parent))

    # ------------------------------------------------------------------ observations
    def check_observations(self, Z, *, name="Z", allow_1d=True) -> np.ndarray:
        """Validate and normalise observations for this map (the check every method applies).

        Parameters
        ----------
        Z : array-like of {0, 1} or scipy sparse, shape (n, V), or (V,) if ``allow_1d``
        name : str, default="Z"
            Argument name, for messages.
        allow_1d : bool, default=True
            Accept one observation of shape (V,) (returned as one row).

        Returns
        -------
        ndarray of uint8, shape (n, V)

        Raises
        ------
        ValueError, TypeError
            Not binary, wrong number of words, wrong dimensionality.
        """
        return _check_binary(Z, name=name, allow_1d=allow_1d, n_words=self._n_words)

    def check_observation(self, z, *, name="z") -> np.ndarray:
        """:meth:`check_observations` of exactly one observation.

        Parameters
        ----------
        z : array-like of {0, 1}, shape (V,) or (1, V)
        name : str, default="z"

        Returns
        -------
        ndarray of uint8, shape (1, V)
        """
        Z = self.check_observations(z, name=name)
        if Z.shape[0] != 1:
            raise ValueError(f"{name} must be one observation of shape ({self._n_words},), got "
                             f"{Z.shape[0]} rows")
        return Z

    def _check_place(self, place) -> int:
        if isinstance(place, bool) or not isinstance(place, numbers.Integral) \
                or not 0 <= place < self.n_places:
            raise ValueError(f"place must be an integer in [0, {self.n_places}), got {place!r}")
        return int(place)

    def _check_places(self, places):
        if places is None:
            return None
        idx = np.asarray(places)
        if idx.dtype == object or idx.dtype.kind not in "iu" or idx.ndim != 1:
            raise ValueError(f"places must be a 1-D array of integer place indices, got "
                             f"{idx.dtype} of shape {idx.shape}")
        idx = idx.astype(np.int64)
        n = self.n_places
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"places must lie in [0, {n}), got values in "
                             f"[{idx.min()}, {idx.max()}]")
        return idx

    # ------------------------------------------------------------------ building
    def add(self, Z, *, frame_ids=None) -> np.ndarray:
        """Add each observation as a new place.

        Parameters
        ----------
        Z : array-like of {0, 1} or sparse, shape (n, V) or (V,)
        frame_ids : sequence of int, length n, optional
            Frame id of each observation; default = running count of observations added.

        Returns
        -------
        ndarray of int64, shape (n,)
            Indices of the new places.
        """
        Z = self.check_observations(Z)
        if Z.shape[0] == 1:  # one frame: the per-frame path
            fid = None if frame_ids is None else self._frame_ids(frame_ids, 1)[0]
            return np.array([self.add_trusted(Z[0], fid)], dtype=np.int64)
        return self._add_checked(Z, frame_ids)

    @staticmethod
    def _frame_ids(frame_ids, n):
        ids = [int(f) for f in np.asarray(frame_ids, dtype=np.int64).ravel()]
        if len(ids) != n:
            raise ValueError(f"frame_ids has {len(ids)} entries for {n} observations")
        return ids

    def add_trusted(self, z, frame_id=None) -> int:
        """:meth:`add` of one observation that is known to be valid (not checked again).

        The per-frame path of the online loops (:func:`fabplace.batch.compare_sequence`,
        :class:`~fabplace.loop_closure.LoopClosureDetector`), which check their input once.

        Parameters
        ----------
        z : ndarray of uint8, shape (V,), C-contiguous
            A row of what :meth:`check_observations` returned; anything else is undefined
            behaviour.
        frame_id : int, optional
            Default = running count of observations added.

        Returns
        -------
        int
            The new place's index; the map is exactly as after ``add(z, frame_ids=[frame_id])``.
        """
        return int(self._add_checked(z[None, :], None if frame_id is None else [frame_id])[0])

    def _add_checked(self, Z, frame_ids):
        n = Z.shape[0]
        if frame_ids is None:
            ids = list(range(self._n_frames, self._n_frames + n))
        else:
            ids = self._frame_ids(frame_ids, n)
        new = self._add_places(Z)
        self._frames.extend([f] for f in ids)
        self._n_frames += n
        return new

    def update_place(self, place, z, *, frame_id=None) -> None:
        """Fold another observation of an existing place into its model.

        Parameters
        ----------
        place : int
            Place index in [0, n_places).
        z : array-like of {0, 1}, shape (V,) or (1, V)
        frame_id : int, optional
            Default = running count of observations added.
        """
        place = self._check_place(place)
        Z = self.check_observation(z)
        self._update_place_model(place, Z)
        self._frames[place].append(self._n_frames if frame_id is None else int(frame_id))
        self._n_frames += 1

    def add_training(self, X) -> "PlaceMap":
        """Set the training observations of the sampled new-place model.

        ``n_samples`` rows are drawn without replacement (seeded by ``random_state``), or all
        rows if there are fewer; each becomes a one-image place. Replaces earlier training
        samples. Training images should be disjoint from the mapped ones.

        Parameters
        ----------
        X : array-like of {0, 1} or sparse, shape (N, V), N >= 1

        Returns
        -------
        self
        """
        X = self.check_observations(X, name="X")
        n = X.shape[0]
        if n == 0:
            raise ValueError("add_training needs at least one training observation")
        if n > self.n_samples:
            rng = check_random_state(self.random_state)
            idx = np.sort(rng.choice(n, size=self.n_samples, replace=False)).astype(np.int64)
        else:
            idx = np.arange(n, dtype=np.int64)
        self._set_training_samples(X[idx])
        self._training_indices = idx
        logger.debug("sampled new-place model: %d of %d training observations", idx.size, n)
        return self

    # ------------------------------------------------------------------ scoring
    def _new_place(self, Z):
        """New-place scores of checked observations Z (n_q, V), shape (n_q,)."""
        if self.new_place is None:
            return np.full(Z.shape[0], -np.inf)
        if self.new_place == "mean_field":
            return self._mean_field_new_place(Z)
        if not self._has_training_samples():
            raise NotFittedError("new_place='sampled' needs training observations: call "
                                 "add_training(X) before comparing")
        return self._sampled_new_place(Z)

    def log_likelihood(self, Z, places=None) -> np.ndarray:
        """Place scores: log p(Z_k | L_i) up to :meth:`log_likelihood_offset` (module docstring).

        Parameters
        ----------
        Z : array-like of {0, 1} or sparse, shape (n_query, V) or (V,)
        places : array-like of int, shape (m,), optional
            Score only these places (in this order); None = all. Equal to the matching
            columns of :meth:`compare`, except for FabMapFBO, whose bail-out then runs among
            the given places only.

        Returns
        -------
        ndarray of float64, shape (n_query, n_places) or (n_query, m)
        """
        Z = self.check_observations(Z)
        return self._place_scores(Z, self._check_places(places))

    def new_place_log_likelihood(self, Z) -> np.ndarray:
        """log p(Z_k | new place) up to :meth:`log_likelihood_offset`; -inf if ``new_place``
        is None.

        Parameters
        ----------
        Z : array-like of {0, 1} or sparse, shape (n_query, V) or (V,)

        Returns
        -------
        ndarray of float64, shape (n_query,)
        """
        return self._new_place(self.check_observations(Z))

    def log_likelihood_offset(self, Z) -> np.ndarray:
        """The per-query constant c(Z_k) of the scores: score + c = log p(Z_k | hypothesis).

        Parameters
        ----------
        Z : array-like of {0, 1} or sparse, shape (n_query, V) or (V,)

        Returns
        -------
        ndarray of float64, shape (n_query,)
            Zeros for FAB-MAP 1.0 maps; FabMap2 overrides it.
        """
        return np.zeros(self.check_observations(Z).shape[0])

    def compare(self, Z) -> np.ndarray:
        """Scores of the new place and every place; never changes the map.

        Parameters
        ----------
        Z : array-like of {0, 1} or sparse, shape (n_query, V) or (V,)

        Returns
        -------
        ndarray of float64, shape (n_query, 1 + n_places)
            Column 0 = new place, column j + 1 = place j: log p(Z_k | hypothesis) up to the
            per-query constant :meth:`log_likelihood_offset` (0 for FAB-MAP 1.0 maps).
        """
        Z = self.check_observations(Z)
        if Z.shape[0] == 1:  # one query: the per-frame path (the same bits)
            return self.compare_trusted(Z[0])[None, :]
        return self._compare_checked(Z)

    def compare_trusted(self, z) -> np.ndarray:
        """:meth:`compare` of one observation that is known to be valid (not checked again).

        Parameters
        ----------
        z : ndarray of uint8, shape (V,), C-contiguous
            A row of what :meth:`check_observations` returned; anything else is undefined
            behaviour.

        Returns
        -------
        ndarray of float64, shape (1 + n_places,)
            Equal bit for bit to ``compare(z)[0]``.
        """
        return self._compare_checked(z[None, :])[0]

    def _compare_checked(self, Z):
        out = np.empty((Z.shape[0], 1 + self.n_places), dtype=np.float64)
        out[:, 0] = self._new_place(Z)
        self._place_scores(Z, None, out=out[:, 1:])
        return out

    def _hypothesis_log_prior(self, log_prior):
        """The log prior over [new, places] that :meth:`localize` uses (None = uniform)."""
        n_hyp = 1 + self.n_places
        if self.new_place is None and self.n_places == 0:
            raise ValueError("nothing to localize against: the map has no places and "
                             "new_place=None")
        if log_prior is not None:
            lp = np.asarray(log_prior, dtype=np.float64)
            if lp.shape != (n_hyp,):
                raise ValueError(f"log_prior must have shape ({n_hyp},) = 1 + n_places, got "
                                 f"{lp.shape}")
        elif self.new_place is None:
            lp = np.zeros(n_hyp)
        else:
            lp = None
        if self.new_place is None:
            lp = lp.copy()
            lp[0] = -np.inf
        return lp

    def localize(self, z, *, add=False, frame_id=None, log_prior=None) -> PlaceMatch:
        """Posterior over {new place, places} for one query (ALGORITHMS.md section 11).

        Parameters
        ----------
        z : array-like of {0, 1}, shape (V,) or (1, V)
        add : bool, default=False
            Add the query as a new place after computing the match.
        frame_id : int, optional
            Frame id of the query if it is added.
        log_prior : array-like of float, shape (1 + n_places,), optional
            Log prior over [new, places]; None = uniform. With ``new_place=None`` the new
            place is impossible whatever the prior says.

        Returns
        -------
        PlaceMatch
            ``log_likelihood`` holds the :meth:`compare` row (up to the per-query constant);
            the posteriors do not depend on it.
        """
        z = self.check_observation(z)[0]
        lp = self._hypothesis_log_prior(log_prior)
        match = place_match(self.compare_trusted(z), lp, smoothing=self.smoothing)
        if add:  # the fused path: checked once, compared, then added
            self.add_trusted(z, frame_id)
        return match

    # ------------------------------------------------------------------ persistence
    def _extra_header_params(self) -> dict:
        """Header parameters of a variant beyond the shared ones (LUT / FBO: their own)."""
        return {}

    def save(self, path: str | os.PathLike) -> Path:
        """Save the map atomically (.npz with a JSON header); returns the path written.

        Stored: the tree snapshot, the detector model, the variant's place models, the frame
        ids of every place, the training samples if any, and every constructor parameter in
        the header (a RandomState as ``random_state`` is stored as None, with a warning).

        Parameters
        ----------
        path : path-like
            Destination; ``.npz`` is appended if missing.

        Returns
        -------
        Path
        """
        model_arrays, n = self._model_arrays()
        arrays = {f"tree_{k}": v for k, v in self._tree_arrays.items()}
        arrays.update(model_arrays)
        arrays.update(csr_arrays("frames", [np.asarray(f, dtype=np.int64) for f in self._frames],
                                 dtype=np.int64))
        arrays["p_obs_given_exists"] = np.asarray(self.p_obs_given_exists, dtype=np.float64)
        arrays["p_obs_given_absent"] = np.asarray(self.p_obs_given_absent, dtype=np.float64)
        if self._training_indices is not None:
            arrays["training_indices"] = self._training_indices
        params = {
            "model": self.model, "new_place": self.new_place, "n_samples": self.n_samples,
            "smoothing": self.smoothing, "random_state": jsonable_random_state(self.random_state),
            "n_frames": self._n_frames, "n_words": self._n_words, "n_places": n,
            "tree": self._tree_params,
        }
        params.update(self._extra_header_params())
        return save_npz(path, self._KIND, arrays, format_version=self.FORMAT_VERSION,
                        params=params)

    @classmethod
    def _read_saved(cls, path, required):
        """(arrays, header params, tree, constructor settings) of a saved map of ``cls``."""
        arrays, header = load_npz(path, cls._KIND, max_version=cls.FORMAT_VERSION,
                                  required=_TREE_ARRAYS + tuple(required))
        hp = HeaderParams(header["params"], path)
        tree = ChowLiuTree.from_saved(arrays, hp.section("tree", default={}), path,
                                      prefix="tree_")
        settings = saved_map_settings(hp, arrays, path, tree.n_words_)
        return arrays, hp, tree, settings

    @staticmethod
    def _saved_bookkeeping(hp, arrays, path, n):
        """(frames, n_frames) of a saved map holding ``n`` places (checked against the header)."""
        if hp.integer("n_places", low=0, default=n) != n:
            raise FormatError(f"{path}: header says {hp.raw('n_places')} places, the file "
                              f"holds {n}")
        frames = saved_frames(arrays, path, n)
        n_frames = hp.integer("n_frames", low=0, default=sum(len(f) for f in frames))
        return frames, n_frames

    # ------------------------------------------------------------------ variant hooks
    def _init_places(self):  # the variant's empty place store (the model is built)
        raise NotImplementedError

    def place_models(self, places=None) -> np.ndarray:
        """The place models in the variant's own representation, one row per place.

        Parameters
        ----------
        places : array-like of int, shape (m,), optional
            None = all places.

        Returns
        -------
        ndarray, shape (n_places, V) or (m, V)
            FAB-MAP 1.0: float64 location models p(e_q = 1 | L_i); FabMap2: uint8 binary
            models Lz. Two maps with :meth:`same_model_as` each other give equal scores for
            places whose rows are equal.
        """
        raise NotImplementedError

    def _add_places(self, Z):  # checked Z (n, V) -> new place ids
        raise NotImplementedError

    def _update_place_model(self, place, Z):  # checked place, Z (1, V)
        raise NotImplementedError

    def _set_training_samples(self, X):  # the drawn rows (n_s, V)
        raise NotImplementedError

    def _has_training_samples(self) -> bool:
        raise NotImplementedError

    def _place_scores(self, Z, places=None, out=None):  # checked Z, places -> (n_q, m)
        raise NotImplementedError

    def _mean_field_new_place(self, Z):  # checked Z -> (n_q,)
        raise NotImplementedError

    def _sampled_new_place(self, Z):  # checked Z, training samples present -> (n_q,)
        raise NotImplementedError

    def _model_arrays(self):  # -> (arrays of the place models for save, n_places)
        raise NotImplementedError
