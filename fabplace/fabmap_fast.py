"""openFABMAP's approximate FAB-MAP 1.0 variants: ``FabMapLUT`` and ``FabMapFBO``.

Both keep :class:`~fabplace.fabmap.FabMap`'s map, API and result layout (column 0 = new
place, column j + 1 = place j) and only replace the place log-likelihoods:

- :class:`FabMapLUT` (openFABMAP ``FabMapLUT``): every log term is replaced by an integer,
  ``-(int)(10^precision * log p)`` (truncated toward zero, as the C++ cast does), and the
  integers are summed. Each term is at most 10^-precision too high, so
  ``0 <= LUT - exact < V * 10^-precision``.
- :class:`FabMapFBO` (openFABMAP ``FabMapFBO``, ALGORITHMS.md section 13): words are added
  most informative first and a place is dropped once it trails the current best by more
  than a Bennett-inequality bound; a dropped place gets ``best + ln(rejection_threshold)``.

As in openFABMAP, the mean-field new-place likelihood stays exact, while the sampled one
goes through the variant (openFABMAP's ``getNewPlaceLikelihood`` calls ``getLikelihoods``).

openFABMAP only has one-image places, whose location model takes one of two values per word.
fabplace caches a uint8 *state code* per place and word (1 / 0: the one-image value after
seeing / not seeing the word, 2: anything else, e.g. after :meth:`FabMap.update_place`);
places with a code 2 are evaluated from their float models with the same approximation
applied term by term (LUT: each term truncated; FBO: its spread d_q still comes from the
one-image values).
"""
from __future__ import annotations

import logging
import math
import numbers
import os
import threading

import numpy as np

from ._kernels.fast import (
    _fbo_log_likelihood_parallel,
    _fbo_log_likelihood_serial,
    _lut_log_likelihood_parallel,
    _lut_log_likelihood_serial,
    _qlog,
)
from .exceptions import FormatError
from .fabmap import FabMap
from .io import peek_params
from .place_map import PARALLEL_MIN_PLACES

logger = logging.getLogger(__name__)

__all__ = ["FabMapLUT", "FabMapFBO", "load"]

_MAX_PRECISION = 9  # keeps every integer sum far inside int64 (|log p| <= 745 per term)


# ------------------------------------------------------------------------- validation
def _check_precision(precision):
    if isinstance(precision, bool) or not isinstance(precision, numbers.Integral) \
            or not 0 <= precision <= _MAX_PRECISION:
        raise ValueError(f"precision must be an integer in [0, {_MAX_PRECISION}] (decimal "
                         f"digits kept per log term; openFABMAP uses 6), got {precision!r}")
    return int(precision)


def _check_open_unit(value, name, hint):
    if isinstance(value, bool) or not isinstance(value, numbers.Real) \
            or not np.isfinite(value) or not 0.0 < value < 1.0:
        raise ValueError(f"{name} must be a float in (0, 1) ({hint}), got {value!r}")
    return float(value)


def _check_fbo_params(rejection_threshold, psgd, bisection_start, bisection_iterations):
    rt = _check_open_unit(rejection_threshold, "rejection_threshold",
                          "smaller = fewer bail-outs; openFABMAP uses 1e-6")
    ps = _check_open_unit(psgd, "psgd", "probability bound of a wrong bail-out; openFABMAP "
                          "uses 1e-6")
    if isinstance(bisection_start, bool) or not isinstance(bisection_start, numbers.Real) \
            or not np.isfinite(bisection_start) or not bisection_start > 0:
        raise ValueError(f"bisection_start must be a finite float > 0 (upper end of the "
                         f"bisection interval, default 512), got {bisection_start!r}")
    if isinstance(bisection_iterations, bool) \
            or not isinstance(bisection_iterations, numbers.Integral) \
            or not 0 <= bisection_iterations <= 200:
        raise ValueError(f"bisection_iterations must be an integer in [0, 200] (default 9), "
                         f"got {bisection_iterations!r}")
    return rt, ps, float(bisection_start), int(bisection_iterations)


def _one_image_model(prior, z, pzge, pzgne):
    """The location model after one observation z of every word, computed with the same
    operations as :func:`fabplace.place_map.updated_models` (so the map's models compare equal to it); NaN
    where that observation is impossible (no place can then be in this state)."""
    a = pzge if z else 1.0 - pzge
    b = pzgne if z else 1.0 - pzgne
    num = a * prior
    den = num + b * (1.0 - prior)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.ascontiguousarray(np.where(den > 0, num / den, np.nan))


# ------------------------------------------------------------------------- state codes
class _StateCodes:
    """Growing uint8 state codes of a set of location models (see the module docstring).

    ``word_major`` stores them as (V, capacity) for the FBO word loop, else (capacity, V).
    """

    def __init__(self, pi0, pi1, word_major):
        self.pi0 = pi0
        self.pi1 = pi1
        self.word_major = word_major
        V = pi0.size
        self.codes = np.zeros((V, 0) if word_major else (0, V), dtype=np.uint8)
        self.binary = np.zeros(0, dtype=np.uint8)
        self.n = 0

    def _classify(self, models):
        c = np.full(models.shape, 2, dtype=np.uint8)
        c[models == self.pi0] = 0
        c[models == self.pi1] = 1  # pi0 == pi1 (a useless detector): either code is right
        return c, np.all(c < 2, axis=1).astype(np.uint8)

    def _capacity(self):
        return self.codes.shape[1] if self.word_major else self.codes.shape[0]

    def extend(self, models):
        """Classify rows ``self.n ..`` of ``models`` (all earlier rows are unchanged)."""
        m = models.shape[0]
        if m <= self.n:
            return
        c, b = self._classify(models[self.n:])
        if m > self._capacity():
            cap = max(m, 2 * self._capacity(), 16)
            V = self.pi0.size
            codes = np.zeros((V, cap) if self.word_major else (cap, V), dtype=np.uint8)
            binary = np.zeros(cap, dtype=np.uint8)
            if self.word_major:
                codes[:, : self.n] = self.codes[:, : self.n]
            else:
                codes[: self.n] = self.codes[: self.n]
            binary[: self.n] = self.binary[: self.n]
            self.codes, self.binary = codes, binary
        if self.word_major:
            self.codes[:, self.n: m] = c.T
        else:
            self.codes[self.n: m] = c
        self.binary[self.n: m] = b
        self.n = m

    def refresh(self, i, row):
        if i >= self.n:
            return
        c, b = self._classify(row[None, :])
        if self.word_major:
            self.codes[:, i] = c[0]
        else:
            self.codes[i] = c[0]
        self.binary[i] = b[0]

    def arrays(self, n):
        """(codes, binary) for the first n rows, in the layout the kernels take."""
        if self.word_major:
            return self.codes, self.binary[:n]  # the FBO kernel reads n from binary
        return self.codes[:n], self.binary[:n]


# ------------------------------------------------------------------------- shared base
class _ApproxFabMap(FabMap):
    """Plumbing shared by the LUT and FBO maps: state-code caches, save/load, repr."""

    variant: str = ""
    _word_major = False

    def _init_variant(self):
        self._pi1 = _one_image_model(self._prior, 1.0, self._pzge, self._pzgne)
        self._pi0 = _one_image_model(self._prior, 0.0, self._pzge, self._pzgne)
        self._codes_lock = threading.Lock()
        self._map_codes = _StateCodes(self._pi0, self._pi1, self._word_major)
        self._sample_codes = None  # (models array it describes, _StateCodes)
        self._configure()

    def _configure(self):  # variant-specific derived arrays
        raise NotImplementedError

    def _variant_params(self) -> dict:
        raise NotImplementedError

    def _approx(self, Z, models, codes, binary):
        raise NotImplementedError

    def get_params(self) -> dict:
        """Constructor keywords (all but ``tree``), the variant's own included."""
        return {**super().get_params(), **self._variant_params()}

    def __getstate__(self):
        state = self.__dict__.copy()
        del state["_codes_lock"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._codes_lock = threading.Lock()

    def __repr__(self) -> str:
        extra = ", ".join(f"{k}={v!r}" for k, v in self._variant_params().items())
        return (f"{type(self).__name__}(n_words={self._n_words}, n_places={self._n}, "
                f"model={self.model!r}, new_place={self.new_place!r}, {extra})")

    # ----------------------------------------------------------------------------------
    def _codes_for(self, models):
        n = models.shape[0]
        with self._codes_lock:
            # FabMap passes its map as the view self._buf[: n_places] (a pointer comparison
            # would cost more than a small query: ~5 us)
            if n == self._n and models.base is self._buf:
                if self._map_codes.n > n:  # cannot happen through FabMap's API; be safe
                    self._map_codes = _StateCodes(self._pi0, self._pi1, self._word_major)
                self._map_codes.extend(models)
                return self._map_codes.arrays(n)
            if models is self._sample_models:
                if self._sample_codes is None or self._sample_codes[0] is not models:
                    sc = _StateCodes(self._pi0, self._pi1, self._word_major)
                    sc.extend(models)
                    self._sample_codes = (models, sc)
                return self._sample_codes[1].arrays(n)
        sc = _StateCodes(self._pi0, self._pi1, self._word_major)
        sc.extend(models)
        return sc.arrays(n)

    def _kernel(self, Z, models):
        if Z.shape[0] == 0 or models.shape[0] == 0:
            return np.zeros((Z.shape[0], models.shape[0]), dtype=np.float64)
        if models.shape[0] == 1 and models.base is self._prior:
            # mean-field new place: openFABMAP computes it exactly in every variant
            return super()._kernel(Z, models)
        models = np.ascontiguousarray(models, dtype=np.float64)
        codes, binary = self._codes_for(models)
        return self._approx(Z, models, codes, binary)

    def _update_place_model(self, place, Z):
        super()._update_place_model(place, Z)
        with self._codes_lock:
            self._map_codes.refresh(place, self._buf[place])

    # ----------------------------------------------------------------------------------
    def _extra_header_params(self) -> dict:
        # FabMap.save stores these in the header; load() restores the variant from them
        return {"variant": self.variant, "variant_params": self._variant_params()}

    @classmethod
    def load(cls, path: str | os.PathLike):
        """Load a map saved by :meth:`save`; a plain FabMap file gets default variant params.

        Raises
        ------
        FormatError
            Unreadable file, or a file saved by the other variant.
        """
        params = peek_params(path)  # cheap: only the header member; {} if unreadable
        variant = params.get("variant")
        if variant is not None and variant != cls.variant:
            raise FormatError(f"{path}: holds a {str(variant)[:40]!r} map, not a "
                              f"{cls.variant!r} one; use fabplace.fabmap_fast.load(path) (= "
                              "fabplace.maps.load_map) to get the right class")
        fm = super().load(path)
        if variant is None:
            logger.info("%s holds an exact FabMap; loading it as %s with default parameters",
                        path, cls.__name__)
            return fm
        vp = params.get("variant_params")
        if not isinstance(vp, dict):
            raise FormatError(f"{path}: header has no variant_params for variant {variant!r}")
        try:
            fm._set_variant_params(**vp)
        except (TypeError, ValueError) as exc:
            raise FormatError(f"{path}: invalid {variant} parameters ({exc})") from exc
        return fm


# ------------------------------------------------------------------------- LUT
class FabMapLUT(_ApproxFabMap):
    """FAB-MAP 1.0 with openFABMAP's integer look-up table (``FabMapLUT``).

    Each per-word log term ``log p(z_q | z_pq, L_i)`` is replaced by
    ``-trunc(-10^precision * log p) * 10^-precision`` (openFABMAP's ``-(int)(log p *
    10^precision)`` table) and summed in int64, so every place log-likelihood satisfies
    ``0 <= LUT - exact < V * 10^-precision``. One-image places use the precomputed table
    (their location model has two values per word); other places quantise term by term.

    Parameters
    ----------
    tree : ChowLiuTree
        See :class:`~fabplace.fabmap.FabMap`.
    precision : int in [0, 9], default=6
        Decimal digits kept per log term (openFABMAP's ``precision``, 6 in its samples).
    p_obs_given_exists, p_obs_given_absent, model, new_place, n_samples, smoothing,
    random_state
        As in :class:`~fabplace.fabmap.FabMap`.

    Attributes
    ----------
    variant : str
        ``"lut"``.
    Others as in :class:`~fabplace.fabmap.FabMap`.

    Notes
    -----
    The mean-field new place is exact (as in openFABMAP); the sampled one uses the table.
    Above 256 places the ``parallel=True`` kernel is used (identical results: the sums are
    integer). Memory: one extra byte per place and word for the state codes.
    """

    variant = "lut"

    def __init__(self, tree, *, precision=6, p_obs_given_exists=0.39,
                 p_obs_given_absent=0.005, model="chow_liu", new_place="mean_field",
                 n_samples=3000, smoothing=0.99, random_state=None):
        precision = _check_precision(precision)
        super().__init__(tree, p_obs_given_exists=p_obs_given_exists,
                         p_obs_given_absent=p_obs_given_absent, model=model,
                         new_place=new_place, n_samples=n_samples, smoothing=smoothing,
                         random_state=random_state)
        self.precision = precision
        self._init_variant()

    def _variant_params(self):
        return {"precision": self.precision}

    def _set_variant_params(self, *, precision):
        self.precision = _check_precision(precision)
        self._configure()

    def _configure(self):
        self._scale = 10.0 ** self.precision  # C++: pow(10.0, precision)
        self._inv_scale = 10.0 ** -self.precision  # C++: pow(10.0, -precision)
        V = self._n_words
        T = self._tables
        itable = np.zeros((V, 2, 2, 2), dtype=np.int64)
        impossible = np.zeros((V, 2, 2, 2), dtype=np.uint8)
        qlog = _qlog.py_func  # libm log, as the C++ table and the kernel use
        for c, pi in ((0, self._pi0), (1, self._pi1)):
            f = T[..., 0] * (1.0 - pi)[:, None, None] + T[..., 1] * pi[:, None, None]
            flat = f.ravel()
            vals = np.array([qlog(x, self._scale) if x > 0.0 else 0 for x in flat],
                            dtype=np.int64)
            itable[..., c] = vals.reshape(V, 2, 2)
            impossible[..., c] = (f <= 0.0)
        self._itable = itable
        self._impossible = impossible

    def _approx(self, Z, models, codes, binary):
        fn = _lut_log_likelihood_parallel if models.shape[0] > PARALLEL_MIN_PLACES \
            else _lut_log_likelihood_serial
        return fn(Z, self._kernel_parent, self._tables, self._itable, self._impossible,
                  codes, binary, models, self._scale, self._inv_scale)


# ------------------------------------------------------------------------- FBO
class FabMapFBO(_ApproxFabMap):
    """FAB-MAP 1.0 with openFABMAP's fast bail-out (``FabMapFBO``; ALGORITHMS.md section 13).

    Per query, words are sorted by increasing p(z_q | z_pq) (most informative first, ties in
    word order) and added to every surviving place in that order. After each word, with
    V_j = sum over the remaining words (this one included) of 2 d_q^2 p_q (1 - p_q),
    M_j = their max |d_q| and d_q = log p(z_q | z_pq, Lz=1) - log p(z_q | z_pq, Lz=0), the
    places more than ``delta = max(bisect(B(V_j, M_j, .) = psgd), -ln(rejection_threshold))``
    below the best survivor are dropped; they finally get ``best + ln(rejection_threshold)``.
    Surviving places get their log-likelihood summed in that order (equal to the exact one up
    to rounding, ~1e-12).

    Parameters
    ----------
    tree : ChowLiuTree
        See :class:`~fabplace.fabmap.FabMap`.
    rejection_threshold : float in (0, 1), default=1e-6
        Minimum bail-out margin is -ln of it, and bailed-out places get best + ln of it.
    psgd : float in (0, 1), default=1e-6
        Target probability of the Bennett bound (openFABMAP ``PsGd``).
    bisection_start : float > 0, default=512.0
        Upper end of the bisection interval [0, bisection_start].
    bisection_iterations : int in [0, 200], default=9
        Number of halvings; the bound is found to within bisection_start / 2^iterations.
    p_obs_given_exists, p_obs_given_absent, model, new_place, n_samples, smoothing,
    random_state
        As in :class:`~fabplace.fabmap.FabMap`.

    Attributes
    ----------
    variant : str
        ``"fbo"``.
    Others as in :class:`~fabplace.fabmap.FabMap`.

    Notes
    -----
    The bail-out is a heuristic: with the defaults the exact best place can be dropped when
    it trails early and catches up later. The mean-field new place is exact; the sampled one
    is bailed out among the samples, as in openFABMAP. One query runs on one thread (the
    bail-out is sequential); several queries run in parallel. Memory: one extra byte per
    place and word for the state codes.
    """

    variant = "fbo"
    _word_major = True

    def __init__(self, tree, *, rejection_threshold=1e-6, psgd=1e-6, bisection_start=512.0,
                 bisection_iterations=9, p_obs_given_exists=0.39, p_obs_given_absent=0.005,
                 model="chow_liu", new_place="mean_field", n_samples=3000, smoothing=0.99,
                 random_state=None):
        rt, ps, bs, bi = _check_fbo_params(rejection_threshold, psgd, bisection_start,
                                           bisection_iterations)
        super().__init__(tree, p_obs_given_exists=p_obs_given_exists,
                         p_obs_given_absent=p_obs_given_absent, model=model,
                         new_place=new_place, n_samples=n_samples, smoothing=smoothing,
                         random_state=random_state)
        self.rejection_threshold = rt
        self.psgd = ps
        self.bisection_start = bs
        self.bisection_iterations = bi
        self._init_variant()

    def _variant_params(self):
        return {"rejection_threshold": self.rejection_threshold, "psgd": self.psgd,
                "bisection_start": self.bisection_start,
                "bisection_iterations": self.bisection_iterations}

    def _set_variant_params(self, *, rejection_threshold, psgd, bisection_start,
                            bisection_iterations):
        (self.rejection_threshold, self.psgd, self.bisection_start,
         self.bisection_iterations) = _check_fbo_params(rejection_threshold, psgd,
                                                        bisection_start, bisection_iterations)
        self._configure()

    def _configure(self):
        V = self._n_words
        par = self._tree_arrays["parent"]
        p = self._prior
        c1 = np.asarray(self._tree_arrays["p_given_parent_present"], dtype=np.float64)
        c0 = np.asarray(self._tree_arrays["p_given_parent_absent"], dtype=np.float64)
        root = par < 0
        # openFABMAP orders by the tree conditional even under naive Bayes; a root is
        # conditioned on itself with its marginal
        cond = np.stack([np.where(root, p, c0), np.where(root, p, c1)], axis=1)  # [q, b]
        info = np.stack([1.0 - cond, cond], axis=1)  # p(z_q = a | z_pq = b) at [q, a, b]
        qq = np.repeat(np.arange(V, dtype=np.int64), 4)
        ss = np.tile(np.arange(4, dtype=np.int64), V)  # 2 a + b
        flat = info.reshape(-1)
        perm = np.lexsort((qq, flat))  # by informativeness, ties by word: a stable sort
        self._cand_q = np.ascontiguousarray(qq[perm])
        self._cand_s = np.ascontiguousarray(ss[perm])
        T = self._tables
        ltab = np.empty((V, 2, 2, 2))
        for c, pi in ((0, self._pi0), (1, self._pi1)):
            f = T[..., 0] * (1.0 - pi)[:, None, None] + T[..., 1] * pi[:, None, None]
            ltab[..., c] = np.array([math.log(x) if x > 0.0 else -np.inf for x in f.ravel()]
                                    ).reshape(V, 2, 2)  # libm log, as openFABMAP
        valid = ~(np.isnan(self._pi0) | np.isnan(self._pi1))
        with np.errstate(invalid="ignore"):
            dtab = ltab[..., 1] - ltab[..., 0]
        # a one-image state that cannot occur leaves no spread at that word
        self._ltab = ltab
        self._dtab = np.ascontiguousarray(np.where(valid[:, None, None], dtab, 0.0))
        self._pvar = np.ascontiguousarray(p - p * p)
        self._log_rt = math.log(self.rejection_threshold)

    def _approx(self, Z, models, codes, binary):
        nq, n = Z.shape[0], models.shape[0]
        fn = _fbo_log_likelihood_parallel if nq > 1 and nq * n > PARALLEL_MIN_PLACES \
            else _fbo_log_likelihood_serial
        return fn(Z, self._kernel_parent, self._tables, self._ltab, self._dtab, self._cand_q,
                  self._cand_s, self._pvar, codes, binary, models, self._log_rt, self.psgd,
                  self.bisection_start, self.bisection_iterations)


def load(path: str | os.PathLike) -> FabMap:
    """Load a place map as the class it was saved from: :func:`fabplace.maps.load_map`.

    Kept for callers of the former FAB-MAP 1.0 loader; it now opens every variant's file.
    """
    from .maps import load_map

    return load_map(path)
