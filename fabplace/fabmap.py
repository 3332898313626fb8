"""Exact FAB-MAP 1.0 inference (Cummins & Newman, IJRR 2008; openFABMAP ``FabMap1``).

A :class:`FabMap` holds a map of places, each a location model pi_iq = p(e_q = 1 | L_i), and
scores binary observations against them with the Chow-Liu (or naive-Bayes) observation
likelihood of ALGORITHMS.md section 10, plus a new-place hypothesis (section 11). Its scores
are log-likelihoods (the per-query constant of :mod:`fabplace.place_map` is 0).
Results use openFABMAP's layout: column 0 = new place, column j + 1 = place j.
"""
from __future__ import annotations

import logging
import os

import numpy as np
from scipy.special import logsumexp

from ._kernels.likelihood import _log_likelihood_parallel, _log_likelihood_serial
from .exceptions import FormatError, NotFittedError
from .io import float_array, peek_params
from .place_map import PARALLEL_MIN_PLACES, PlaceMap, saved_sample_indices, updated_models

logger = logging.getLogger(__name__)

__all__ = ["FabMap"]

FORMAT_VERSION = 1
_KIND = "place_map"


class FabMap(PlaceMap):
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
    (prange over places) is used, which gives bit-identical results. The protocol it shares
    with the other variants (:class:`fabplace.place_map.PlaceMap`) defines :meth:`add`,
    :meth:`update_place`, :meth:`add_training`, :meth:`compare`, :meth:`log_likelihood`,
    :meth:`localize`, ``save`` and the rest.
    """

    variant = "fabmap1"
    _KIND = _KIND
    FORMAT_VERSION = FORMAT_VERSION

    # the constructor is PlaceMap's (same parameters and defaults); it calls _init_places
    def _init_places(self):
        self._buf = np.empty((0, self._n_words), dtype=np.float64)  # grows geometrically
        self._n = 0
        self._sample_models = None

    # ----------------------------------------------------------------------------------
    @property
    def n_places(self) -> int:
        """Number of places in the map."""
        return self._n

    @property
    def location_models_(self) -> np.ndarray:
        """p(e_q = 1 | L_i), shape (n_places, V), read-only view."""
        view = self._buf[: self._n]
        view.flags.writeable = False
        return view

    @property
    def sample_models_(self) -> np.ndarray:
        """Location models of the training samples, shape (n_s, V) (after :meth:`add_training`)."""
        if self._sample_models is None:
            raise NotFittedError("no training samples: call add_training(X) first")
        view = self._sample_models.view()
        view.flags.writeable = False
        return view

    def place_models(self, places=None) -> np.ndarray:
        """Location models p(e_q = 1 | L_i) of the given places (all if None), float64 (m, V)."""
        idx = self._check_places(places)
        return self.location_models_ if idx is None else self._buf[idx]

    # ----------------------------------------------------------------------------------
    def _kernel(self, Z, models):
        if Z.shape[0] == 0 or models.shape[0] == 0:
            return np.zeros((Z.shape[0], models.shape[0]), dtype=np.float64)
        fn = _log_likelihood_parallel if models.shape[0] > PARALLEL_MIN_PLACES \
            else _log_likelihood_serial
        return fn(Z, self._kernel_parent, self._tables, models)

    def _reserve(self, extra):
        need = self._n + extra
        if need > self._buf.shape[0]:
            cap = max(need, 2 * self._buf.shape[0], 16)
            buf = np.empty((cap, self._n_words), dtype=np.float64)
            buf[: self._n] = self._buf[: self._n]
            self._buf = buf

    # ------------------------------------------------------------- PlaceMap hooks
    def _add_places(self, Z):
        n = Z.shape[0]
        models = updated_models(self._prior[None, :], Z, self._pzge, self._pzgne)
        self._reserve(n)
        self._buf[self._n: self._n + n] = models
        new = np.arange(self._n, self._n + n, dtype=np.int64)
        self._n += n
        return new

    def _update_place_model(self, place, Z):
        self._buf[place] = updated_models(self._buf[place][None, :], Z, self._pzge,
                                          self._pzgne)[0]

    def _set_training_samples(self, X):
        # each sample is a one-image place model
        self._sample_models = np.ascontiguousarray(
            updated_models(self._prior[None, :], X, self._pzge, self._pzgne))

    def _has_training_samples(self) -> bool:
        return self._sample_models is not None

    def _place_scores(self, Z, places=None, out=None):
        # the map's own view of _buf (not a copy): the LUT / FBO state-code cache keys on it
        models = self._buf[: self._n] if places is None \
            else np.ascontiguousarray(self._buf[places])
        ll = self._kernel(Z, models)
        if out is None:
            return ll
        out[:] = ll
        return out

    def _mean_field_new_place(self, Z):
        return self._kernel(Z, self._prior[None, :])[:, 0]

    def _sampled_new_place(self, Z):
        ll = self._kernel(Z, self._sample_models)
        return logsumexp(ll, axis=1) - np.log(ll.shape[1])

    def _model_arrays(self):
        arrays = {"location_models": self._buf[: self._n]}
        if self._sample_models is not None:
            arrays["sample_models"] = self._sample_models
        return arrays, self._n

    # ----------------------------------------------------------------------------------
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
        arrays, hp, tree, settings = cls._read_saved(
            path, ("location_models", "frames_indptr", "frames_indices", "p_obs_given_exists",
                   "p_obs_given_absent"))
        V = tree.n_words_
        models = float_array(arrays, "location_models", path, low=0.0, high=1.0)
        if models.ndim != 2 or models.shape[1] != V:
            raise FormatError(f"{path}: location_models has shape {models.shape}, expected "
                              f"(n_places, {V})")
        n = models.shape[0]
        frames, n_frames = cls._saved_bookkeeping(hp, arrays, path, n)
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
