"""Precomputed observation matrices in, posterior matrices out (openFABMAP's batch mode).

This is how a user compares fabplace with openFABMAP on identical inputs: both read the same
binary observation matrix (rows = images in capture order, columns = words, value > 0 =
observed) and write an (n, n + 1) matrix, column 0 = new place, column j + 1 = place j.

:func:`compare_sequence` reproduces openFABMAP's "all" mode (``compare(test, matches, true)``):
query i is compared with the new place and every earlier row 0..i-1 (one image per place),
then added to the map. :func:`compare_to_map` scores queries against a fixed map.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .exceptions import FormatError
from .posterior import posterior
from .progress import progress_bar

logger = logging.getLogger(__name__)

__all__ = ["load_observation_matrix", "BatchResult", "compare_sequence", "compare_to_map"]

_STORAGE_SUFFIXES = (".yml", ".yaml", ".xml", ".json")


def load_observation_matrix(path: str | os.PathLike) -> np.ndarray:
    """Read a binary observation matrix from ``.npy``, fabplace ``.npz`` or openFABMAP YAML.

    Parameters
    ----------
    path : path-like
        ``.npy``: a numeric 2-D array (n_images, n_words), value > 0 = observed (counts or
        BoW histograms are fine); ``.npz``: a fabplace observations file
        (:func:`fabplace.io.save_observations`, e.g. ``NAME.train.npz``); ``.yml``/``.yaml``/
        ``.xml``/``.json`` (optionally ``.gz``): openFABMAP's ``BOWImageDescs`` node.

    Returns
    -------
    ndarray of uint8, shape (n_images, n_words)

    Raises
    ------
    FormatError
        Missing or unreadable file, object/pickled arrays, not 2-D, NaN/inf, negative values.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such observation file")
    name = path.name.lower()
    stem = name[:-3] if name.endswith(".gz") else name
    if stem.endswith(_STORAGE_SUFFIXES):
        from .openfabmap_io import read_bow_descriptors

        return read_bow_descriptors(path)
    if name.endswith(".npz"):
        from .io import load_observations

        X, _ = load_observations(path)
        return X
    if not name.endswith(".npy"):
        raise FormatError(f"{path}: unknown observation format; use .npy (rows = images, "
                          "columns = words), a fabplace .npz or openFABMAP's BOWImageDescs .yml")
    from .io import read_npy

    X = read_npy(path)  # checks the header against the file size; never unpickles
    if X.dtype.kind not in "biuf":
        raise FormatError(f"{path}: dtype {X.dtype}; expected bool, integers or floats")
    if X.ndim != 2:
        raise FormatError(f"{path}: shape {X.shape}; expected 2-D (n_images, n_words)")
    if X.dtype.kind == "f" and not np.isfinite(X).all():
        raise FormatError(f"{path}: contains NaN or inf")
    if X.size and X.dtype.kind in "if" and X.min() < 0:
        raise FormatError(f"{path}: contains negative values (value > 0 = observed)")
    return (X > 0).astype(np.uint8)


@dataclass
class BatchResult:
    """Scores of a batch comparison.

    Attributes
    ----------
    log_likelihood : ndarray of float64, shape (n_query, n_places + 1)
        Column 0 = new place, column j + 1 = place j; NaN where the place did not exist yet.
        As ``compare`` gives them: log-likelihoods up to the variant's per-query constant
        (0 for FAB-MAP 1.0; for FAB-MAP 2.0 the index scores, as in openFABMAP; see
        :mod:`fabplace.place_map`).
    posterior : ndarray of float64, same shape
        Smoothed posterior over the hypotheses that existed; 0 elsewhere (openFABMAP's
        convention).
    compare_seconds : ndarray of float64, shape (n_query,)
        Wall time of each query's comparison (likelihoods + posterior).
    add_seconds : ndarray of float64, shape (n_query,)
        Wall time of adding the query to the map afterwards (0 for :func:`compare_to_map`,
        and where the map adds it in its compare step: FabMap2 in :func:`compare_sequence`
        with ``window=0``, whose ``compare_seconds`` then hold both).
    n_places : ndarray of int64, shape (n_query,)
        Places in the map when the query was compared.
    """

    log_likelihood: np.ndarray
    posterior: np.ndarray
    compare_seconds: np.ndarray
    add_seconds: np.ndarray
    n_places: np.ndarray


def _check_empty_map(fabmap, what):
    if fabmap.n_places:
        raise ValueError(f"{what} needs an empty map, got one with {fabmap.n_places} places")


def compare_sequence(fabmap, Z, *, window: int = 0, progress: bool = False) -> BatchResult:
    """openFABMAP's "all" mode: compare each row with the earlier rows, then add it.

    Parameters
    ----------
    fabmap : PlaceMap, empty
        Any variant (FabMap, FabMap2, FabMapLUT, FabMapFBO); its ``compare`` gives the scores
        and ``smoothing`` the posterior's smoothing.
    Z : array-like of {0, 1}, shape (n, V)
        Observations in capture order.
    window : int, default=0
        Row i is compared with rows 0 .. i - 1 - ``window`` only (0 = all earlier rows, as
        openFABMAP); the recent rows still get a column, NaN / 0.
    progress : bool, default=False

    Returns
    -------
    BatchResult
        Matrices of shape (n, n + 1).
    """
    _check_empty_map(fabmap, "compare_sequence")
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 0:
        raise ValueError(f"window must be an integer >= 0, got {window!r}")
    Z = fabmap.check_observations(Z)
    n = Z.shape[0]
    ll = np.full((n, n + 1), np.nan)
    post = np.zeros((n, n + 1))
    t_cmp = np.zeros(n)
    t_add = np.zeros(n)
    n_places = np.zeros(n, dtype=np.int64)
    # a map with a fused compare + posterior step (FabMap2.match_trusted) writes straight
    # into the output rows (the unsmoothed log posterior into a scratch row) and, with no
    # window, adds row i in the same call (not the last row: the map ends as below)
    match = getattr(fabmap, "match_trusted", None)
    fused_add = match is not None and window == 0
    lpost = np.empty(n + 1)
    for i in progress_bar(range(n), enabled=progress, desc="comparing"):
        # rows older than the window join the map before query i is compared
        j = i - 1 - window
        t0 = time.perf_counter()
        # Z was checked once above: the per-frame calls skip the map's input checks
        if j >= 0 and not fused_add:
            fabmap.add_trusted(Z[j], frame_id=j)
        t1 = time.perf_counter()
        k = fabmap.n_places + 1
        if match is not None:
            match(Z[i], out=(ll[i, :k], lpost[:k], post[i, :k]), add=fused_add and i < n - 1,
                  frame_id=i)
            t2 = time.perf_counter()
        else:
            row = fabmap.compare_trusted(Z[i])
            p = posterior(row, smoothing=fabmap.smoothing)
            t2 = time.perf_counter()
            k = row.size
            ll[i, :k] = row
            post[i, :k] = p
        t_cmp[i] = t2 - t1
        t_add[i] = t1 - t0
        n_places[i] = k - 1
    return BatchResult(ll, post, t_cmp, t_add, n_places)


def compare_to_map(fabmap, Z, *, progress: bool = False) -> BatchResult:
    """Score each query against a fixed map (the map is not changed).

    Parameters
    ----------
    fabmap : PlaceMap
        Any variant.
    Z : array-like of {0, 1}, shape (n_query, V)
    progress : bool, default=False

    Returns
    -------
    BatchResult
        Matrices of shape (n_query, n_places + 1).
    """
    Z = fabmap.check_observations(Z)
    n, m = Z.shape[0], fabmap.n_places
    ll = np.empty((n, m + 1))
    post = np.empty((n, m + 1))
    t_cmp = np.zeros(n)
    for i in progress_bar(range(n), enabled=progress, desc="comparing"):
        t0 = time.perf_counter()
        ll[i] = fabmap.compare_trusted(Z[i])
        post[i] = posterior(ll[i], smoothing=fabmap.smoothing)
        t_cmp[i] = time.perf_counter() - t0
    return BatchResult(ll, post, t_cmp, np.zeros(n), np.full(n, m, dtype=np.int64))
