"""A sharded FAB-MAP 2.0 map: places partitioned over shards, queries merged exactly (ALGORITHMS.md section 20).

:class:`ShardedFabMap2` holds its places in ``n_shards`` :class:`~fabplace.fabmap2.FabMap2`
shards, round robin by insertion: global place ``g`` is place ``g // n_shards`` of shard
``g % n_shards``. The Chow-Liu tree, the detector model and the new-place model are global and
identical everywhere; only the binary place models are partitioned. A query goes to every
shard; each returns its places' scores, or its top-k and its log-normaliser
``log sum_{i in shard} exp(score_i)``, and the coordinator merges them:

- dense scores (``compare``, ``log_likelihood``, ``localize``) are interleaved back into global
  order; a place's FAB-MAP 2.0 score depends only on its own model and the query, so they are
  the scores a single :class:`~fabplace.fabmap2.FabMap2` gives;
- global top-k = the top-k of the union of the shards' top-k (ties: lower global index first,
  which is lower local index within a shard, so every global winner is in its shard's list);
- global log-normaliser = logsumexp of the shard values, plus the new-place term, computed
  once by the coordinator (FAB-MAP 2.0 scores share one baseline, so they are comparable).

The merge is exact (equal to a single map up to the rounding of a logsumexp of S numbers).
Shards live in this process (called one after the other) or, given a ``distributed.Client``,
as Dask actors on its workers (the shard state stays on the workers; queries and insertions
are sent to them and answered there). A shard that fails during a call raises
:class:`ShardError`; no partial result is ever returned, and a failure while places were
being added or updated leaves the map refusing further use (its shards no longer agree).
"""
from __future__ import annotations

import logging
import math
import numbers
import os
from pathlib import Path

import numpy as np

from .exceptions import FabplaceError, FormatError
from .fabmap2 import FabMap2
from .io import load_npz, peek_params
from .place_map import PlaceMap, csr_arrays

logger = logging.getLogger(__name__)

__all__ = ["ShardedFabMap2", "ShardError", "shard_like"]

# places per block when a shard's models are read out (bounds the dense (block, V) buffer)
_READ_BLOCK = 4096


class ShardError(FabplaceError, RuntimeError):
    """A shard of a :class:`ShardedFabMap2` failed (its worker died or its call raised)."""


def _lse(values) -> float:
    """logsumexp of a few floats (-inf for none or all -inf), max-shifted."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return -math.inf
    m = float(x.max())
    if not math.isfinite(m):
        return m
    return float(m + np.log(np.exp(x - m).sum()))


def _words_rows(indptr, indices, n, V) -> np.ndarray:
    """Dense uint8 (n, V) from a CSR of word sets (already validated by FabMap2.load)."""
    out = np.zeros((n, V), dtype=np.uint8)
    out[np.repeat(np.arange(n), np.diff(indptr)), indices] = 1
    return out


class _Shard:
    """One shard's places: a FabMap2 without a new place (the coordinator owns that term).

    The same class runs in this process and as a Dask actor on a worker; every method takes
    and returns plain arrays. Observations reaching it were checked by the coordinator.
    """

    def __init__(self, tree, params):
        self.map = FabMap2(tree, **{**params, "new_place": None})

    def n_places(self) -> int:
        return self.map.n_places

    def add(self, Z):
        return self.map.add(Z)

    def add_one(self, z):
        # a deserialised row may be a read-only or strided view; the fast path needs C order
        return self.map.add_trusted(np.ascontiguousarray(z, dtype=np.uint8))

    def update(self, local, z):
        self.map.update_place(local, z)

    def scores(self, Z, local=None):
        return self.map.log_likelihood(Z, local)

    def scores_one(self, z):
        return self.map.compare_trusted(np.ascontiguousarray(z, dtype=np.uint8))[1:]

    def top_k(self, z, k):
        return self.map.top_k(z, k)

    def search(self, z, k):
        return self.map.search(z, k)  # the shard has no new place: its normaliser is its places'

    def log_normaliser(self, Z):
        return self.map.log_normaliser(Z, include_new=False)

    def place_models(self, local=None):
        return self.map.place_models(local)

    def words_csr(self):
        """(indptr int64, indices int32) of each local place's words, sorted."""
        n = self.map.n_places
        rows = []
        for a in range(0, n, _READ_BLOCK):
            block = self.map.place_models(np.arange(a, min(n, a + _READ_BLOCK)))
            rows.extend(np.flatnonzero(r).astype(np.int32) for r in block)
        arrays = csr_arrays("w", rows)
        return arrays["w_indptr"], arrays["w_indices"]

    def defaults(self):
        return self.map.defaults_


class _LocalShards:
    """Shards in this process, called one after the other."""

    def __init__(self, tree, params, n_shards):
        self.shards = [_Shard(tree, params) for _ in range(n_shards)]

    def submit(self, s, method, *args):
        # run now; the "future" is the result (or the exception, raised by result())
        try:
            return _Done(getattr(self.shards[s], method)(*args), None)
        except Exception as exc:  # noqa: BLE001 - any shard failure becomes a ShardError
            return _Done(None, exc)

    def close(self):
        self.shards = []


class _Done:
    __slots__ = ("value", "error")

    def __init__(self, value, error):
        self.value, self.error = value, error

    def result(self, timeout=None):
        if self.error is not None:
            raise self.error
        return self.value


class _DaskShards:
    """Shards as Dask actors, shard s on worker s mod n_workers (sorted addresses)."""

    def __init__(self, client, tree, params, n_shards, timeout):
        workers = sorted(client.scheduler_info()["workers"])
        if not workers:
            raise ShardError("the Dask cluster has no workers to hold the shards")
        self.timeout = timeout
        self._futures = [client.submit(_Shard, tree, params, actor=True,
                                       workers=[workers[s % len(workers)]],
                                       allow_other_workers=False, pure=False)
                         for s in range(n_shards)]
        try:
            self.actors = [f.result(timeout=timeout) for f in self._futures]
        except Exception as exc:  # noqa: BLE001
            raise ShardError(f"could not start the {n_shards} shards on the Dask workers: "
                             f"{type(exc).__name__}: {exc}") from exc
        logger.info("%d shards on %d Dask workers", n_shards, len(workers))

    def submit(self, s, method, *args):
        try:
            return getattr(self.actors[s], method)(*args)
        except Exception as exc:  # noqa: BLE001 - e.g. the worker is gone already
            return _Done(None, exc)

    def close(self):
        self.actors = []
        for f in self._futures:
            f.release()
        self._futures = []


class ShardedFabMap2(PlaceMap):
    """A FAB-MAP 2.0 map whose places are spread over shards (in this process or on Dask).

    Answers as :class:`~fabplace.fabmap2.FabMap2` with the same tree, settings and
    observations does: same place indices, same scores, same top-k, and log-normalisers and
    posteriors equal up to the rounding of merging S shard values (module docstring).

    Parameters
    ----------
    tree : ChowLiuTree
        Fitted, over the V observation bits; every shard gets the same tree.
    n_shards : int >= 1, default=2
        Number of shards S; place g lives in shard g mod S.
    client : distributed.Client, optional
        Run the shards as actors on this client's workers (shard s on the s-th worker, by
        sorted address, modulo their number). None = in this process.
    timeout : float > 0, optional
        Seconds to wait for a Dask shard to answer before raising :class:`ShardError`.
        None = as long as Dask takes: a worker dying during a call is reported at once, but a
        call to a worker that died earlier fails only after Dask's connect timeout
        (``distributed.comm.timeouts.connect``, 30 s by default).
    p_obs_given_exists, p_obs_given_absent, model, new_place, n_samples, smoothing, random_state
        As :class:`~fabplace.fabmap2.FabMap2` (same defaults).

    Attributes
    ----------
    n_places, n_words, n_shards : int
    defaults_ : ndarray of float64, shape (n_places,)
    place_frames_ : list of list of int

    Notes
    -----
    A :class:`~fabplace.place_map.PlaceMap` (the protocol's ``add``, ``add_training``,
    ``update_place``, ``compare``, ``log_likelihood``, ``localize``, ``save``, ... all hold), with
    FabMap2's ``top_k``, ``search``, ``log_normaliser``, ``baseline`` and ``scores``. It is not a
    registry variant of its own: it *is* FAB-MAP 2.0 (``variant = "fabmap2"``,
    :meth:`same_model_as` a FabMap2 built alike), deployed over several shards.
    ``save`` writes a FabMap2 file (:func:`fabplace.maps.load_map` opens it as a FabMap2;
    :meth:`load` shards it again).

    Costs: a query sends the observation to every shard; ``top_k`` / ``search`` /
    ``log_normaliser`` bring back O(S k) numbers, dense outputs (``compare``) O(n_places).
    The coordinator keeps the frame ids and the new-place model (with the training samples of
    ``new_place="sampled"``). A shard error during ``add`` / ``update_place`` / ``add_training``
    leaves the shards disagreeing, so the map then refuses every call with
    :class:`ShardError` (build it again or :meth:`load` a saved copy).
    """

    variant = "fabmap2"
    score_offset = "empty_place"
    # save writes a FabMap2 file (its kind and version): any FabMap2 reader opens it
    _KIND = "fabmap2_map"
    FORMAT_VERSION = FabMap2.FORMAT_VERSION

    def __init__(self, tree, *, n_shards=2, client=None, timeout=None, p_obs_given_exists=0.39,
                 p_obs_given_absent=0.005, model="chow_liu", new_place="mean_field", n_samples=3000,
                 smoothing=0.99, random_state=None):
        if isinstance(n_shards, bool) or not isinstance(n_shards, numbers.Integral) or n_shards < 1:
            raise ValueError(f"n_shards must be an integer >= 1, got {n_shards!r}")
        if client is not None and not callable(getattr(client, "submit", None)):
            raise TypeError(f"client must be a distributed.Client or None, got {type(client).__name__}")
        if timeout is not None and (isinstance(timeout, bool) or not isinstance(timeout, numbers.Real)
                                    or not timeout > 0):
            raise ValueError(f"timeout must be a number of seconds > 0 or None, got {timeout!r}")
        self.n_shards = int(n_shards)
        self.client = client
        self.timeout = timeout
        super().__init__(tree, p_obs_given_exists=p_obs_given_exists,
                         p_obs_given_absent=p_obs_given_absent, model=model, new_place=new_place,
                         n_samples=n_samples, smoothing=smoothing, random_state=random_state)

    # ------------------------------------------------------------------ set-up
    def _map_params(self) -> dict:
        """FabMap2's constructor keywords (all but the tree)."""
        return PlaceMap.get_params(self)

    def _init_places(self):
        params = self._map_params()
        # the new-place term and the per-query offset: a FabMap2 that never holds a place
        self._head = FabMap2(self.tree, **params)
        self._train_rows = None
        self._n = 0
        self._broken = None
        if self.client is None:
            self._shards = _LocalShards(self.tree, params, self.n_shards)
        else:
            self._shards = _DaskShards(self.client, self.tree, params, self.n_shards, self.timeout)

    def get_params(self) -> dict:
        """Constructor keywords (all but ``tree``): FabMap2's plus ``n_shards``, ``client``,
        ``timeout``."""
        return {**self._map_params(), "n_shards": self.n_shards, "client": self.client,
                "timeout": self.timeout}

    def close(self) -> None:
        """Release the shards (Dask actors are freed on their workers); the map is unusable after."""
        self._shards.close()
        self._broken = "it was closed"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        where = "in-process" if self.client is None else "dask"
        return (f"ShardedFabMap2(n_words={self._n_words}, n_places={self.n_places}, "
                f"n_shards={self.n_shards}, {where}, new_place={self.new_place!r})")

    # ------------------------------------------------------------------ calling the shards
    def _call(self, op, method, args_of, shards=None, *, changes=False):
        """``method`` on each shard in ``shards`` (default all), with ``args_of(s)``.

        The calls are issued before any answer is awaited (Dask shards work in parallel).
        Any failure raises ShardError; with ``changes`` (the call modifies shards) the map is
        then marked inconsistent.
        """
        if self._broken is not None:
            raise ShardError(f"this sharded map cannot be used: {self._broken}")
        shards = range(self.n_shards) if shards is None else shards
        pending = [(s, self._shards.submit(s, method, *args_of(s))) for s in shards]
        out, failure = {}, None
        for s, fut in pending:  # every answer is collected, so none is left running
            try:
                out[s] = fut.result(timeout=self.timeout)
            except Exception as exc:  # noqa: BLE001 - what a shard raised, or a lost worker
                if failure is None:
                    failure = (s, exc)
        if failure is not None:
            s, exc = failure
            why = f"shard {s} of {self.n_shards} failed during {op}: {type(exc).__name__}: {exc}"
            if changes:
                self._broken = why + " (the shards no longer agree)"
            raise ShardError(why) from exc
        return out

    def _split(self, places):
        """Global place ids -> {shard: (positions in ``places``, local ids)}."""
        S = self.n_shards
        out = {}
        for s in range(S):
            pos = np.flatnonzero(places % S == s)
            if pos.size:
                out[s] = (pos, places[pos] // S)
        return out

    # ------------------------------------------------------------------ properties
    @property
    def n_places(self) -> int:
        """Number of places in the map (over all shards)."""
        return self._n

    @property
    def defaults_(self) -> np.ndarray:
        """default_i of every place (FabMap2's), shape (n_places,), in global order."""
        parts = self._call("defaults_", "defaults", lambda s: ())
        out = np.empty(self._n, dtype=np.float64)
        for s, d in parts.items():
            out[s::self.n_shards] = d
        return out

    def shard_sizes(self) -> list[int]:
        """Places held by each shard (round robin: they differ by at most one)."""
        parts = self._call("shard_sizes", "n_places", lambda s: ())
        return [int(parts[s]) for s in range(self.n_shards)]

    def place_models(self, places=None) -> np.ndarray:
        """Binary models Lz of the given places (all if None), uint8 of shape (m, V)."""
        idx = self._check_places(places)
        idx = np.arange(self._n, dtype=np.int64) if idx is None else idx
        split = self._split(idx)
        parts = self._call("place_models", "place_models", lambda s: (split[s][1],), split)
        out = np.zeros((idx.size, self._n_words), dtype=np.uint8)
        for s, rows in parts.items():
            out[split[s][0]] = rows
        return out

    # ------------------------------------------------------------------ PlaceMap hooks
    def _add_places(self, Z):
        n0, m = self._n, Z.shape[0]
        ids = np.arange(n0, n0 + m, dtype=np.int64)
        if m == 0:
            return ids
        S = self.n_shards
        if m == 1:  # one frame: one shard, its per-frame path
            s = int(n0 % S)
            got = self._call("add", "add_one", lambda _: (Z[0],), [s], changes=True)[s]
            if int(got) != n0 // S:
                self._broken = f"shard {s} numbered a new place {got}, expected {n0 // S}"
                raise ShardError(f"this sharded map cannot be used: {self._broken}")
        else:
            split = self._split(ids)
            got = self._call("add", "add", lambda s: (Z[split[s][0]],), split, changes=True)
            for s, local in got.items():
                if not np.array_equal(local, split[s][1]):
                    self._broken = f"shard {s} numbered its new places {local[:3]}..., expected " \
                                   f"{split[s][1][:3]}..."
                    raise ShardError(f"this sharded map cannot be used: {self._broken}")
        self._n = n0 + m
        return ids

    def _update_place_model(self, place, Z):
        s, local = place % self.n_shards, place // self.n_shards
        self._call("update_place", "update", lambda _: (local, Z[0]), [s], changes=True)

    def _set_training_samples(self, X):
        # the drawn rows (at most n_samples of them), so the head keeps them all, in order
        self._head.add_training(X)
        self._train_rows = np.array(X, dtype=np.uint8, copy=True)

    def _has_training_samples(self) -> bool:
        return self._train_rows is not None

    def _mean_field_new_place(self, Z):
        return self._head.new_place_log_likelihood(Z)

    def _sampled_new_place(self, Z):
        return self._head.new_place_log_likelihood(Z)

    def _place_scores(self, Z, places=None, out=None):
        S = self.n_shards
        if places is None:
            if out is None:
                out = np.empty((Z.shape[0], self._n))
            parts = self._call("compare", "scores", lambda s: (Z, None))
            for s, sc in parts.items():
                out[:, s::S] = sc
            return out
        if out is None:
            out = np.empty((Z.shape[0], places.size))
        split = self._split(places)
        parts = self._call("log_likelihood", "scores", lambda s: (Z, split[s][1]), split)
        for s, sc in parts.items():
            out[:, split[s][0]] = sc
        return out

    def compare_trusted(self, z) -> np.ndarray:
        """``compare`` of one observation known to be valid (not checked again).

        Parameters
        ----------
        z : ndarray of uint8, shape (V,), C-contiguous

        Returns
        -------
        ndarray of float64, shape (1 + n_places,)
            Column 0 = new place (the coordinator's), column g + 1 = place g.
        """
        out = np.empty(1 + self._n, dtype=np.float64)
        parts = self._call("compare", "scores_one", lambda s: (z,))
        # the new place through FabMap2's own per-frame path (the head has no places)
        out[0] = self._head.compare_trusted(z)[0]
        for s, sc in parts.items():
            out[1 + s::self.n_shards] = sc
        return out

    def _model_arrays(self):
        """The arrays of a FabMap2 file holding these places (``save``)."""
        parts = self._call("save", "words_csr", lambda s: ())
        S, n = self.n_shards, self._n
        rows = []
        for g in range(n):
            ip, ix = parts[g % S]
            a = g // S
            rows.append(ix[ip[a]: ip[a + 1]])
        arrays = csr_arrays("places", rows)
        defaults = self.defaults_
        arrays["defaults"] = defaults
        arrays["log_sum_defaults"] = np.asarray(_lse(defaults), dtype=np.float64)
        if self._train_rows is not None:
            arrays.update(csr_arrays("training_rows", [np.flatnonzero(r).astype(np.int32)
                                                       for r in self._train_rows]))
        return arrays, n

    # ------------------------------------------------------------------ FabMap2's queries
    def log_likelihood_offset(self, Z) -> np.ndarray:
        """log p(Z | a place that saw nothing), shape (n_query,) (FabMap2's baseline)."""
        return self._head.log_likelihood_offset(Z)

    def baseline(self, Z) -> np.ndarray:
        """:meth:`log_likelihood_offset` (its FAB-MAP 2.0 name), shape (n_query,)."""
        return self.log_likelihood_offset(Z)

    def scores(self, Z) -> np.ndarray:
        """Relative scores of every place, shape (n_query, n_places) (= :meth:`log_likelihood`)."""
        return self.log_likelihood(Z)

    def new_place_score(self, Z) -> np.ndarray:
        """Relative log-likelihood of the new place, shape (n_query,)."""
        return self.new_place_log_likelihood(Z)

    @staticmethod
    def _check_k(k) -> int:
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 0:
            raise ValueError(f"k must be an integer >= 0, got {k!r}")
        return int(k)

    def _merge_top(self, parts, k):
        """Global top-k of the shards' (local ids, scores): ties to the lower global index."""
        S = self.n_shards
        ids = [np.asarray(p[0], dtype=np.int64) * S + s for s, p in parts.items()]
        sc = [np.asarray(p[1], dtype=np.float64) for p in parts.values()]
        cid = np.concatenate(ids) if ids else np.empty(0, np.int64)
        csc = np.concatenate(sc) if sc else np.empty(0)
        sel = np.lexsort((cid, -csc))[: min(k, self._n)]
        return cid[sel], csc[sel]

    def top_k(self, z, k):
        """The ``k`` best places for one query, best first (ties: lower index first).

        Each shard returns its own top-k; the global top-k is the top-k of their union.

        Parameters
        ----------
        z : array-like of {0, 1}, shape (V,) or (1, V)
        k : int >= 0

        Returns
        -------
        places : ndarray of int64, shape (min(k, n_places),)
        scores : ndarray of float64, same shape
        """
        k = self._check_k(k)
        z = self.check_observation(z)[0]
        return self._merge_top(self._call("top_k", "top_k", lambda s: (z, k)), k)

    def search(self, z, k):
        """:meth:`top_k` and :meth:`log_normaliser` of one query, one pass per shard.

        Returns
        -------
        places : ndarray of int64, shape (min(k, n_places),)
        scores : ndarray of float64, same shape
        log_normaliser : float
            logsumexp over the new place and all places (the shards' normalisers merged).
        """
        k = self._check_k(k)
        Z = self.check_observation(z)
        parts = self._call("search", "search", lambda s: (Z[0], k))
        places, scores = self._merge_top({s: p[:2] for s, p in parts.items()}, k)
        lse = _lse([parts[s][2] for s in range(self.n_shards)])
        return places, scores, float(np.logaddexp(lse, self._new_place(Z)[0]))

    def log_normaliser(self, Z, *, include_new=True) -> np.ndarray:
        """logsumexp of the relative scores over all places (and the new place), uniform prior.

        Returns
        -------
        ndarray of float64, shape (n_query,)
        """
        Z = self.check_observations(Z)
        parts = self._call("log_normaliser", "log_normaliser", lambda s: (Z,))
        shard_lse = np.stack([np.asarray(parts[s], dtype=np.float64)
                              for s in range(self.n_shards)], axis=1)
        out = np.array([_lse(row) for row in shard_lse])
        if include_new:
            out = np.logaddexp(out, self._new_place(Z))
        return out

    # ------------------------------------------------------------------ persistence
    @classmethod
    def load(cls, path: str | os.PathLike, *, n_shards=2, client=None,
             timeout=None) -> "ShardedFabMap2":
        """Shard a saved FAB-MAP 2.0 map (written by FabMap2's or this class's ``save``).

        Parameters
        ----------
        path : path-like
        n_shards, client, timeout
            As the constructor.

        Returns
        -------
        ShardedFabMap2
            The same places, frames, settings and training samples; scores equal to the
            saved map's (bit for bit unless places were updated with ``update_place``, whose
            defaults the shards recompute from the models: then equal up to rounding).

        Raises
        ------
        FormatError
            As :meth:`fabplace.fabmap2.FabMap2.load`.
        """
        single = FabMap2.load(path)  # checks every part of the file
        arrays, _ = load_npz(path, cls._KIND, max_version=cls.FORMAT_VERSION)
        fm = cls(single.tree, n_shards=n_shards, client=client, timeout=timeout,
                 **single.get_params())
        n = single.n_places
        for a in range(0, n, _READ_BLOCK):
            fm.add(single.place_models(np.arange(a, min(n, a + _READ_BLOCK))))
        frames = single.place_frames_
        fm._frames = frames
        fm._n_frames = int(peek_params(path).get("n_frames", sum(len(f) for f in frames)))
        if "training_rows_indptr" in arrays:
            ip = np.asarray(arrays["training_rows_indptr"], dtype=np.int64)
            Xs = _words_rows(ip, np.asarray(arrays["training_rows_indices"], dtype=np.int64),
                             ip.size - 1, single.n_words)
            fm._set_training_samples(Xs)
            fm._training_indices = single.training_indices_
        if fm.n_places != n:  # pragma: no cover - add would have raised
            raise FormatError(f"{Path(path)}: sharding the map lost places")
        return fm


def shard_like(fabmap, *, n_shards, client=None, timeout=None,
               training_observations=None) -> ShardedFabMap2:
    """An empty sharded map with the tree and settings of an empty FabMap2.

    Parameters
    ----------
    fabmap : FabMap2
        Empty (no places); e.g. what :func:`fabplace.evaluation.protocol.build_fabmap` builds.
    n_shards, client, timeout
        As :class:`ShardedFabMap2`.
    training_observations : array-like of {0, 1}, shape (N, V), optional
        Given to :meth:`~ShardedFabMap2.add_training` when ``fabmap.new_place`` is
        ``"sampled"``: the samples drawn are ``fabmap``'s when it drew them from the same rows
        with the same integer ``random_state``.

    Returns
    -------
    ShardedFabMap2

    Raises
    ------
    TypeError
        ``fabmap`` is not a FabMap2.
    ValueError
        ``fabmap`` has places, or ``"sampled"`` without training observations.
    """
    if not isinstance(fabmap, FabMap2):
        raise TypeError(f"only FAB-MAP 2.0 maps are sharded; got {type(fabmap).__name__}")
    if fabmap.n_places:
        raise ValueError(f"shard_like needs an empty map; this one has {fabmap.n_places} places")
    out = ShardedFabMap2(fabmap.tree, n_shards=n_shards, client=client, timeout=timeout,
                         **fabmap.get_params())
    if fabmap.new_place == "sampled":
        if training_observations is None:
            raise ValueError("new_place='sampled' needs training observations")
        out.add_training(training_observations)
    return out
