"""Exact FAB-MAP 1.0 inference (Cummins & Newman, IJRR 2008; openFABMAP ``FabMap1``).

A :class:`FabMap` holds a map of places, each a location model pi_iq = p(e_q = 1 | L_i), and
scores binary observations against them with the Chow-Liu (or naive-Bayes) observation
likelihood of ALGORITHMS.md section 10, plus a new-place hypothesis (section 11).
Results use openFABMAP's layout: column 0 = new place, column j + 1 = place j.
"""
from __future__ import annotations

import logging
import numbers
import os
from pathlib import Path

import numpy as np
from scipy.special import logsumexp
from sklearn.utils import check_random_state

from ._kernels.likelihood import _log_likelihood_parallel, _log_likelihood_serial
from .chow_liu import ChowLiuTree, _check_binary
from .exceptions import FormatError, NotFittedError
from .io import HeaderParams, float_array, int_array, load_npz, peek_params, save_npz
from .posterior import PlaceMatch, log_posterior, posterior

logger = logging.getLogger(__name__)

__all__ = ["FabMap"]

FORMAT_VERSION = 1
_KIND = "place_map"
# above this many places the prange kernel beats the serial one clearly (2 cores: 2x at 1000)
_PARALLEL_MIN_PLACES = 256
_MODELS = ("chow_liu", "naive_bayes")
_NEW_PLACE = ("mean_field", "sampled", None)


def _check_map_params(owner, tree, model, new_place, n_samples, smoothing) -> None:
    """Validation shared by :class:`FabMap` and ``FabMap2`` constructors."""
    if not isinstance(tree, ChowLiuTree):
        raise TypeError(f"tree must be a fitted ChowLiuTree, got {type(tree).__name__}")
    if not hasattr(tree, "parent_"):
        raise NotFittedError(f"{owner} needs a fitted ChowLiuTree: call tree.fit(X) first")
    if model not in _MODELS:
        raise ValueError(f"model must be one of {_MODELS}, got {model!r}")
    if new_place not in _NEW_PLACE:
        raise ValueError(f"new_place must be one of {_NEW_PLACE}, got {new_place!r}")
    if isinstance(n_samples, bool) or not isinstance(n_samples, numbers.Integral) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if isinstance(smoothing, bool) or not isinstance(smoothing, numbers.Real) \
            or not np.isfinite(smoothing) or not 0.0 <= smoothing <= 1.0:
        raise ValueError(f"smoothing must be a float in [0, 1], got {smoothing!r}")


def _detector_array(value, name, V):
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


def _term_tables(parent, p, c1, c0, pzge, pzgne, model):
    """8-entry table per word: ``T[q, a, b, s] = p(z_q = a | e_q = s, z_parent = b)``.

    Chow-Liu (ALGORITHMS.md section 10, the paper's appendix form):
    beta / (alpha + beta) with alpha = p(z_q=a) p(z_q=!a | e_q=s) p(z_q=!a | z_p=b),
    beta = p(z_q=!a) p(z_q=a | e_q=s) p(z_q=a | z_p=b). A root (and every word under naive
    Bayes) uses p(z_q = a | e_q = s), which is what the formula gives when the root is
    conditioned on itself with its marginal (openFABMAP's convention).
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


def _updated_models(pi, Z, pzge, pzgne):
    """One recursive location-model update per row (naive in e, ALGORITHMS.md section 10):
    pi <- p(z|e=1) pi / (p(z|e=1) pi + p(z|e=0) (1 - pi))."""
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


class FabMap:
    """A FAB-MAP 1.0 map of places with exact (non-approximated) inference.

    Parameters
    ----------
    tree : ChowLiuTree
        A fitted tree over the V observation bits; its ``p_`` is the prior p(e_q = 1) of every
        location model (openFABMAP convention). Its arrays are copied: refitting the tree later
        does not change this map.
    p_obs_given_exists : float or array-like of shape (V,), default=0.39
        Detector model p(z_q = 1 | e_q = 1) (per bit if an array).
    p_obs_given_absent : float or array-like of shape (V,), default=0.005
        Detector model p(z_q = 1 | e_q = 0); 0 is allowed (openFABMAP's sample setting; then
        one detection fixes p(e_q = 1 | L) = 1 for good).
    model : {"chow_liu", "naive_bayes"}, default="chow_liu"
        Observation model: words conditioned on their tree parent, or independent.
    new_place : {"mean_field", "sampled", None}, default="mean_field"
        New-place likelihood: a place with the prior as model, the mean likelihood over
        one-image place models of training observations (:meth:`add_training`), or none
        (column 0 = -inf, the new place takes no posterior mass).
    n_samples : int, default=3000
        Number of training observations drawn without replacement for ``"sampled"``
        (all of them if fewer).
    smoothing : float in [0, 1], default=0.99
        openFABMAP's ``sFactor`` for the smoothed posterior.
    random_state : int, RandomState or None, default=None
        Seeds the draw of training samples.

    Attributes
    ----------
    n_places : int
    n_words : int
    location_models_ : ndarray of float64, shape (n_places, V)
        p(e_q = 1 | L_i) (read-only view).
    place_frames_ : list of list of int
        Frame ids of the observations of each place (a copy).
    sample_models_ : ndarray of float64, shape (n_s, V)
        One-image location models of the training samples (after :meth:`add_training`).
    training_indices_ : ndarray of int64, shape (n_s,)
        Rows of the training input used as samples.
    tree : ChowLiuTree
        The tree passed in (the map uses a snapshot of its arrays).

    Notes
    -----
    FabMap is a stateful map rather than a scikit-learn estimator: parameters are validated
    when it is built, and :meth:`add` / :meth:`update_place` / :meth:`add_training` mutate
    it; :meth:`compare` and :meth:`log_likelihood` never do. Likelihoods come from one numba
    kernel (``fabplace._kernels.likelihood``); above 256 places its ``parallel=True`` build
    (prange over places) is used, which gives bit-identical results.
    """

    def __init__(self, tree, *, p_obs_given_exists=0.39, p_obs_given_absent=0.005,
                 model="chow_liu", new_place="mean_field", n_samples=3000, smoothing=0.99,
                 random_state=None):
        _check_map_params(type(self).__name__, tree, model, new_place, n_samples, smoothing)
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
        self._tree_arrays = {k: np.array(v, copy=True) for k, v in tree._arrays().items()}
        self._tree_params = tree._header_params()
        self._pzge = _detector_array(p_obs_given_exists, "p_obs_given_exists", V)
        self._pzgne = _detector_array(p_obs_given_absent, "p_obs_given_absent", V)
        par = self._tree_arrays["parent"]
        self._prior = np.ascontiguousarray(self._tree_arrays["p"], dtype=np.float64)
        self._tables = _term_tables(par, self._prior,
                                    self._tree_arrays["p_given_parent_present"],
                                    self._tree_arrays["p_given_parent_absent"],
                                    self._pzge, self._pzgne, model)
        self._kernel_parent = np.ascontiguousarray(np.where(par >= 0, par, np.arange(V)),
                                                   dtype=np.int64)
        self._n_words = V
        self._buf = np.empty((0, V), dtype=np.float64)  # grows geometrically
        self._n = 0
        self._frames: list[list[int]] = []
        self._n_frames = 0
        self._sample_models = None
        self._training_indices = None

    # ----------------------------------------------------------------------------------
    @property
    def n_places(self) -> int:
        """Number of places in the map."""
        return self._n

    @property
    def n_words(self) -> int:
        """Number of observation bits V."""
        return self._n_words

    @property
    def location_models_(self) -> np.ndarray:
        """p(e_q = 1 | L_i), shape (n_places, V), read-only view."""
        view = self._buf[: self._n]
        view.flags.writeable = False
        return view

    @property
    def place_frames_(self) -> list[list[int]]:
        """Frame ids of each place's observations (a copy)."""
        return [list(f) for f in self._frames]

    @property
    def sample_models_(self) -> np.ndarray:
        """Location models of the training samples, shape (n_s, V) (after :meth:`add_training`)."""
        if self._sample_models is None:
            raise NotFittedError("no training samples: call add_training(X) first")
        view = self._sample_models.view()
        view.flags.writeable = False
        return view

    @property
    def training_indices_(self) -> np.ndarray:
        """Rows of the :meth:`add_training` input used as samples (sorted)."""
        if self._training_indices is None:
            raise NotFittedError("no training samples: call add_training(X) first")
        return self._training_indices.copy()

    def __repr__(self) -> str:
        return (f"FabMap(n_words={self._n_words}, n_places={self._n}, model={self.model!r}, "
                f"new_place={self.new_place!r})")

    # ----------------------------------------------------------------------------------
    def _obs(self, Z, name="Z"):
        return _check_binary(Z, name=name, allow_1d=True, n_words=self._n_words)

    def _one_obs(self, z, name="z"):
        Z = self._obs(z, name)
        if Z.shape[0] != 1:
            raise ValueError(f"{name} must be one observation of shape ({self._n_words},), got "
                             f"{Z.shape[0]} rows")
        return Z

    def _kernel(self, Z, models):
        if Z.shape[0] == 0 or models.shape[0] == 0:
            return np.zeros((Z.shape[0], models.shape[0]), dtype=np.float64)
        fn = _log_likelihood_parallel if models.shape[0] > _PARALLEL_MIN_PLACES \
            else _log_likelihood_serial
        return fn(Z, self._kernel_parent, self._tables, models)

    def _reserve(self, extra):
        need = self._n + extra
        if need > self._buf.shape[0]:
            cap = max(need, 2 * self._buf.shape[0], 16)
            buf = np.empty((cap, self._n_words), dtype=np.float64)
            buf[: self._n] = self._buf[: self._n]
            self._buf = buf

    # ----------------------------------------------------------------------------------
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
        Z = self._obs(Z)
        n = Z.shape[0]
        if frame_ids is None:
            ids = list(range(self._n_frames, self._n_frames + n))
        else:
            ids = [int(f) for f in np.asarray(frame_ids, dtype=np.int64).ravel()]
            if len(ids) != n:
                raise ValueError(f"frame_ids has {len(ids)} entries for {n} observations")
        models = _updated_models(self._prior[None, :], Z, self._pzge, self._pzgne)
        self._reserve(n)
        self._buf[self._n: self._n + n] = models
        new = np.arange(self._n, self._n + n, dtype=np.int64)
        self._n += n
        self._frames.extend([f] for f in ids)
        self._n_frames += n
        return new

    def update_place(self, place, z, *, frame_id=None) -> None:
        """Fold another observation of an existing place into its model (recursive update).

        Parameters
        ----------
        place : int
            Place index in [0, n_places).
        z : array-like of {0, 1}, shape (V,) or (1, V)
        frame_id : int, optional
            Default = running count of observations added.
        """
        if isinstance(place, bool) or not isinstance(place, numbers.Integral) \
                or not 0 <= place < self._n:
            raise ValueError(f"place must be an integer in [0, {self._n}), got {place!r}")
        Z = self._one_obs(z)
        place = int(place)
        self._buf[place] = _updated_models(self._buf[place][None, :], Z, self._pzge,
                                           self._pzgne)[0]
        self._frames[place].append(self._n_frames if frame_id is None else int(frame_id))
        self._n_frames += 1

    def add_training(self, X) -> "FabMap":
        """Set the training observations of the sampled new-place model.

        ``n_samples`` rows are drawn without replacement (seeded by ``random_state``), or all
        rows if there are fewer; each becomes a one-image place model. Replaces earlier
        training samples. Training images should be disjoint from the mapped ones.

        Parameters
        ----------
        X : array-like of {0, 1} or sparse, shape (N, V), N >= 1

        Returns
        -------
        self
        """
        X = self._obs(X, "X")
        n = X.shape[0]
        if n == 0:
            raise ValueError("add_training needs at least one training observation")
        if n > self.n_samples:
            rng = check_random_state(self.random_state)
            idx = np.sort(rng.choice(n, size=self.n_samples, replace=False)).astype(np.int64)
        else:
            idx = np.arange(n, dtype=np.int64)
        self._sample_models = np.ascontiguousarray(
            _updated_models(self._prior[None, :], X[idx], self._pzge, self._pzgne))
        self._training_indices = idx
        logger.debug("sampled new-place model: %d of %d training observations", idx.size, n)
        return self

    # ----------------------------------------------------------------------------------
    def log_likelihood(self, Z) -> np.ndarray:
        """log p(Z_k | L_i) of each query under each place.

        Parameters
        ----------
        Z : array-like of {0, 1} or sparse, shape (n_query, V) or (V,)

        Returns
        -------
        ndarray of float64, shape (n_query, n_places)
        """
        Z = self._obs(Z)
        return self._kernel(Z, self._buf[: self._n])

    def _new_place(self, Z):
        nq = Z.shape[0]
        if self.new_place is None:
            return np.full(nq, -np.inf)
        if self.new_place == "mean_field":
            return self._kernel(Z, self._prior[None, :])[:, 0]
        if self._sample_models is None:
            raise NotFittedError("new_place='sampled' needs training observations: call "
                                 "add_training(X) before comparing")
        ll = self._kernel(Z, self._sample_models)
        return logsumexp(ll, axis=1) - np.log(ll.shape[1])

    def new_place_log_likelihood(self, Z) -> np.ndarray:
        """log p(Z_k | new place): mean-field, sampled, or -inf if ``new_place`` is None.

        Parameters
        ----------
        Z : array-like of {0, 1} or sparse, shape (n_query, V) or (V,)

        Returns
        -------
        ndarray of float64, shape (n_query,)
        """
        return self._new_place(self._obs(Z))

    def compare(self, Z) -> np.ndarray:
        """Log-likelihoods of the new place and every place; never changes the map.

        Parameters
        ----------
        Z : array-like of {0, 1} or sparse, shape (n_query, V) or (V,)

        Returns
        -------
        ndarray of float64, shape (n_query, 1 + n_places)
            Column 0 = new place, column j + 1 = place j.
        """
        Z = self._obs(Z)
        out = np.empty((Z.shape[0], 1 + self._n), dtype=np.float64)
        out[:, 0] = self._new_place(Z)
        out[:, 1:] = self._kernel(Z, self._buf[: self._n])
        return out

    def localize(self, z, *, add=False, frame_id=None, log_prior=None) -> PlaceMatch:
        """Posterior over {new place, places} for one query.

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
        """
        Z = self._one_obs(z)
        n_hyp = 1 + self._n
        if self.new_place is None and self._n == 0:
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
        ll = self.compare(Z)[0]
        match = PlaceMatch(log_likelihood=ll, log_posterior=log_posterior(ll, lp),
                           posterior=posterior(ll, lp, smoothing=self.smoothing))
        if add:
            self.add(Z, frame_ids=None if frame_id is None else [frame_id])
        return match

    # ----------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Save the map (.npz, kind "place_map", format version 1); returns the path."""
        frames_indptr = np.zeros(self._n + 1, dtype=np.int64)
        frames_indptr[1:] = np.cumsum([len(f) for f in self._frames], dtype=np.int64)
        frames_indices = np.array([i for f in self._frames for i in f], dtype=np.int64)
        arrays = {f"tree_{k}": v for k, v in self._tree_arrays.items()}
        arrays.update(
            location_models=self._buf[: self._n],
            frames_indptr=frames_indptr,
            frames_indices=frames_indices,
            p_obs_given_exists=np.asarray(self.p_obs_given_exists, dtype=np.float64),
            p_obs_given_absent=np.asarray(self.p_obs_given_absent, dtype=np.float64),
        )
        if self._sample_models is not None:
            arrays["sample_models"] = self._sample_models
            arrays["training_indices"] = self._training_indices
        rs = self.random_state
        if rs is not None and not (isinstance(rs, numbers.Integral) and not isinstance(rs, bool)):
            logger.warning("random_state %r cannot be saved; storing None", rs)
            rs = None
        params = {
            "model": self.model, "new_place": self.new_place, "n_samples": self.n_samples,
            "smoothing": self.smoothing, "random_state": None if rs is None else int(rs),
            "n_frames": self._n_frames, "n_words": self._n_words, "n_places": self._n,
            "tree": self._tree_params,
        }
        params.update(self._extra_header_params())
        return save_npz(path, _KIND, arrays, format_version=FORMAT_VERSION, params=params)

    def _extra_header_params(self) -> dict:
        """Subclasses (the LUT / FBO variants) add their own parameters to the header."""
        return {}

    @classmethod
    def load(cls, path: str | os.PathLike) -> "FabMap":
        """Load a map written by :meth:`save` (results are bit-identical).

        A file saved by a LUT / FBO map is refused (its answers would silently change):
        load it with :func:`fabplace.maps.load_map` or ``FabMapLUT.load`` / ``FabMapFBO.load``.
        """
        variant = peek_params(path).get("variant") if cls is FabMap else None
        if variant is not None:
            raise FormatError(f"{path} holds a {str(variant)[:40]!r} map, not an exact one: load "
                              "it with fabplace.maps.load_map(path) (or FabMapLUT.load / "
                              "FabMapFBO.load)")
        arrays, header = load_npz(
            path, _KIND, max_version=FORMAT_VERSION,
            required=("tree_parent", "tree_p", "tree_p_given_parent_present",
                      "tree_p_given_parent_absent", "tree_order", "tree_edge_mi",
                      "location_models", "frames_indptr", "frames_indices",
                      "p_obs_given_exists", "p_obs_given_absent"))
        hp = HeaderParams(header["params"], path)
        tree = ChowLiuTree._from_saved(arrays, hp.section("tree", default={}), path,
                                       prefix="tree_")
        V = tree.n_words_
        settings = saved_map_settings(hp, arrays, path, V)
        models = float_array(arrays, "location_models", path, low=0.0, high=1.0)
        if models.ndim != 2 or models.shape[1] != V:
            raise FormatError(f"{path}: location_models has shape {models.shape}, expected "
                              f"(n_places, {V})")
        n = models.shape[0]
        if hp.integer("n_places", low=0, default=n) != n:
            raise FormatError(f"{path}: header says {hp.raw('n_places')} places, the file "
                              f"holds {n}")
        frames = saved_frames(arrays, path, n)
        n_frames = hp.integer("n_frames", low=0, default=sum(len(f) for f in frames))
        sm = idx = None
        if "sample_models" in arrays:
            sm = float_array(arrays, "sample_models", path, low=0.0, high=1.0)
            if sm.ndim != 2 or sm.shape[0] < 1 or sm.shape[1] != V:
                raise FormatError(f"{path}: sample_models has shape {sm.shape}, expected "
                                  f"(n_s >= 1, {V})")
            idx = (saved_sample_indices(arrays, path, sm.shape[0])
                   if "training_indices" in arrays else np.arange(sm.shape[0], dtype=np.int64))
        try:
            fm = cls(tree, **settings)
        except (ValueError, TypeError) as exc:  # e.g. a tree FAB-MAP cannot use (0/0 terms)
            raise FormatError(f"{path}: invalid place map ({exc})") from exc
        fm._buf = models
        fm._n = n
        fm._frames = frames
        fm._n_frames = n_frames
        if sm is not None:
            fm._sample_models = sm
            fm._training_indices = idx
        return fm


def saved_map_settings(hp, arrays, path, V) -> dict:
    """Constructor keywords of a saved map, validated (shared by FabMap and FabMap2 loading).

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
        model=hp.choice("model", _MODELS),
        new_place=hp.choice("new_place", _NEW_PLACE),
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
