"""scikit-learn's estimator contract, without importing scikit-learn (Base layer).

:class:`EstimatorBase` and :class:`TransformerBase` give fabplace's fitted estimators
(:class:`~fabplace.vocabulary.Vocabulary`, :class:`~fabplace.chow_liu.ChowLiuTree`,
:class:`~fabplace.binarize.DescriptorBinarizer`) what ``sklearn.base.BaseEstimator`` and
``TransformerMixin`` gave them, so that loading a model and answering a query never pays
for ``import sklearn.base`` (1-5 s here: it loads scipy.stats, scipy.optimize and
scipy.spatial). scikit-learn's own tools work on them by duck typing:

- ``sklearn.base.clone``, ``Pipeline``, ``GridSearchCV``: :meth:`~EstimatorBase.get_params`
  returns the values *as stored* (``clone`` checks ``new.get_params()[k] is params[k]``),
  with nested ``step__param`` keys, and :meth:`~EstimatorBase.set_params` accepts them;
- ``sklearn.utils.get_tags`` and ``parametrize_with_checks``:
  :meth:`~EstimatorBase.__sklearn_tags__` returns the tags ``BaseEstimator`` returns (plus
  ``TransformerMixin``'s transformer tags for :class:`TransformerBase`). It imports
  ``sklearn.utils`` when called, which only scikit-learn does, with scikit-learn loaded;
- ``Pipeline.set_output`` / ``sklearn.set_config(transform_output=...)``:
  :meth:`TransformerBase.set_output` and :meth:`TransformerBase._wrap_output`.

Not provided (fabplace does not need them): the HTML repr, metadata-routing requests
(``set_fit_request``; scikit-learn's routers treat an object without them as requesting
nothing), the scikit-learn version stamp in pickles, and ``_validate_params`` (each
estimator validates its own parameters in ``fit``).

:class:`fabplace.params.ParamsMixin` is the JSON-valued sibling for the classes that are
not fitted estimators (descriptors, feature extractors); both read the constructor
signature with :func:`init_param_names`.
"""
from __future__ import annotations

import functools
import inspect
import math
import numbers
import sys
from collections import defaultdict
from typing import Any

__all__ = ["EstimatorBase", "TransformerBase", "init_param_names"]

#: ``set_output`` containers, as scikit-learn names them ("default": the method's own output).
OUTPUT_CONTAINERS = ("default", "pandas", "polars")


def init_param_names(cls) -> list[str]:
    """Constructor parameter names of ``cls``, in signature order.

    Parameters
    ----------
    cls : type
        A class whose ``__init__`` stores each argument under its own name.

    Returns
    -------
    list of str
        Without ``self`` and without a ``**kwargs`` catch-all; ``[]`` when the class has
        no ``__init__`` of its own (``object.__init__``).

    Raises
    ------
    RuntimeError
        ``__init__`` takes ``*args`` (its parameters could not be named), as scikit-learn.
    """
    return list(_init_param_names(cls, cls.__init__))


@functools.lru_cache(maxsize=512)
def _init_param_names(cls, init) -> tuple[str, ...]:
    # cached per (class, __init__): inspect.signature costs ~40 us, and get_params runs on
    # per-frame paths (the extractor's detector cache, equality of parameter objects)
    if init is object.__init__:
        return ()
    params = [p for p in inspect.signature(init).parameters.values()
              if p.name != "self" and p.kind != p.VAR_KEYWORD]
    for p in params:
        if p.kind == p.VAR_POSITIONAL:
            raise RuntimeError(f"{cls.__name__}.__init__ takes *{p.name}: an estimator must "
                               f"name each of its parameters in the signature")
    return tuple(p.name for p in params)


def _is_scalar_nan(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isnan(x)


class EstimatorBase:
    """Parameters, ``repr`` and tags of a scikit-learn-style estimator.

    Subclasses follow scikit-learn's rules: ``__init__`` only stores each argument under
    its own name (no ``*args``), validation happens in ``fit``, which returns ``self``, and
    fitted state lives in attributes ending in ``_``.
    """

    @classmethod
    def _get_param_names(cls) -> list[str]:
        """Constructor parameter names, sorted (the order scikit-learn uses)."""
        return sorted(init_param_names(cls))

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Constructor parameters, as stored.

        Parameters
        ----------
        deep : bool, default True
            Also return the parameters of parameter values that have ``get_params``
            (nested estimators), as ``"<name>__<param>"``.

        Returns
        -------
        dict
            ``{name: value}``; each value is the very object stored (no conversion), so
            ``type(self)(**self.get_params(deep=False))`` is an unfitted twin.
        """
        out: dict[str, Any] = {}
        for key in self._get_param_names():
            value = getattr(self, key)
            if deep and hasattr(value, "get_params") and not isinstance(value, type):
                out.update((f"{key}__{k}", v) for k, v in value.get_params().items())
            out[key] = value
        return out

    def set_params(self, **params):
        """Set constructor parameters, nested ones as ``"<name>__<param>"``; returns ``self``.

        Raises
        ------
        ValueError
            A name that is not a parameter of this estimator (or of the nested one).
        """
        if not params:
            return self
        valid = self.get_params(deep=True)
        nested: dict[str, dict[str, Any]] = defaultdict(dict)
        for key, value in params.items():
            name, delim, sub_key = key.partition("__")
            if name not in valid:
                raise ValueError(f"Invalid parameter {name!r} for estimator {self}. Valid "
                                 f"parameters are: {self._get_param_names()!r}.")
            if delim:
                nested[name][sub_key] = value
            else:
                setattr(self, name, value)
                valid[name] = value
        for name, sub_params in nested.items():
            valid[name].set_params(**sub_params)
        return self

    def __repr__(self) -> str:
        # As scikit-learn prints by default: only the parameters that differ from their
        # defaults (compared by repr, NaN equal to NaN), in sorted order, on one line.
        defaults = {name: p.default for name, p in
                    inspect.signature(type(self).__init__).parameters.items()}

        def changed(name, value) -> bool:
            default = defaults.get(name, inspect.Parameter.empty)
            if default is inspect.Parameter.empty:
                return True
            if isinstance(value, EstimatorBase) and type(value) is not type(default):
                return True  # a nested estimator against a None default: skip its repr
            return repr(value) != repr(default) and not (_is_scalar_nan(value)
                                                         and _is_scalar_nan(default))

        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params(deep=False).items()
                         if changed(k, v))
        return f"{type(self).__name__}({args})"

    def __sklearn_tags__(self):
        """The tags of ``sklearn.base.BaseEstimator`` (called only by scikit-learn)."""
        from sklearn.utils import TargetTags, Tags

        return Tags(estimator_type=None, target_tags=TargetTags(required=False),
                    transformer_tags=None, regressor_tags=None, classifier_tags=None)


class TransformerBase(EstimatorBase):
    """:class:`EstimatorBase` for transformers: ``fit`` and ``transform`` take the same X.

    Adds what ``sklearn.base.TransformerMixin`` adds: the transformer tags, a default
    :meth:`fit_transform`, and :meth:`set_output`. For ``set_output`` to take effect, a
    subclass defines ``get_feature_names_out`` and returns ``self._wrap_output(out, X)``
    from ``transform`` (as :class:`~fabplace.binarize.DescriptorBinarizer` does); that
    returns ``out`` itself unless a pandas or polars container was asked for.
    scikit-learn wraps ``transform`` automatically; this is explicit instead.
    """

    def __sklearn_tags__(self):
        """``BaseEstimator``'s tags plus ``TransformerMixin``'s ``TransformerTags()``."""
        from sklearn.utils import TransformerTags

        tags = super().__sklearn_tags__()
        tags.transformer_tags = TransformerTags()
        return tags

    def fit_transform(self, X, y=None, **fit_params):
        """``fit(X, [y], **fit_params).transform(X)``.

        Parameters
        ----------
        X : array-like, shape (n, D)
        y : ignored by unsupervised transformers; passed to ``fit`` when given.
        **fit_params
            Passed to ``fit``.

        Returns
        -------
        ndarray, shape (n, n_features_out)
        """
        if y is None:
            return self.fit(X, **fit_params).transform(X)
        return self.fit(X, y, **fit_params).transform(X)

    def set_output(self, *, transform=None):
        """Choose the container of ``transform``'s output (scikit-learn's ``set_output``).

        Parameters
        ----------
        transform : {"default", "pandas", "polars"} or None
            ``"default"``: the transformer's own ndarray; ``"pandas"`` / ``"polars"``: a
            DataFrame with ``get_feature_names_out()`` as columns; None: unchanged (the
            global ``sklearn.set_config(transform_output=...)`` then applies).

        Returns
        -------
        self
        """
        if transform is None:
            return self
        if transform not in OUTPUT_CONTAINERS:
            raise ValueError(f"set_output(transform=...) must be one of {OUTPUT_CONTAINERS} "
                             f"or None; got {transform!r}")
        # scikit-learn's attribute name: clone() copies it to the clone
        config = dict(getattr(self, "_sklearn_output_config", {}))
        config["transform"] = transform
        self._sklearn_output_config = config
        return self

    def _output_container(self) -> str:
        container = getattr(self, "_sklearn_output_config", {}).get("transform")
        if container is None:
            # the global setting exists only once scikit-learn is loaded: never import it here
            sklearn = sys.modules.get("sklearn")
            container = sklearn.get_config().get("transform_output", "default") if sklearn else "default"
        return container

    def _wrap_output(self, out, X):
        """``out`` in the container :meth:`set_output` chose (as is for ``"default"``).

        Parameters
        ----------
        out : ndarray, shape (n, n_features_out)
            What ``transform`` computed.
        X : array-like, shape (n, D)
            ``transform``'s input: a pandas input lends its index to a pandas output.
        """
        container = self._output_container()
        if container == "default" or not hasattr(self, "get_feature_names_out"):
            return out
        columns = list(self.get_feature_names_out())
        if container == "pandas":
            import pandas as pd

            index = X.index if isinstance(X, (pd.DataFrame, pd.Series)) else None
            return pd.DataFrame(out, index=index, columns=columns)
        if container == "polars":
            import polars as pl

            return pl.DataFrame(out, schema=columns, orient="row")
        raise ValueError(f"unknown transform output container {container!r}; expected one of "
                         f"{OUTPUT_CONTAINERS}")
