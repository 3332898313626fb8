"""The parameter mixin of the small estimator-like classes (Base layer).

:class:`ParamsMixin` gives a class whose ``__init__`` only stores its arguments (the
scikit-learn convention) ``get_params`` / ``set_params``, a ``repr`` built from them, and
equality and hashing by parameters. ``get_params`` returns plain JSON types, so the dict
goes straight into a file header and ``type(obj)(**params)`` rebuilds the object.

The global descriptors (:class:`fabplace.descriptors.base.DescriptorBase`) and the local
feature extractors (:class:`fabplace.features.OpenCVExtractor`) use it. The fitted
estimators (vocabulary, tree, binariser) use :class:`fabplace.estimator.EstimatorBase`
instead, scikit-learn's contract, whose ``get_params`` returns the values as they are (the
clustering classes keep scikit-learn's ``BaseEstimator``); both read the constructor
signature with :func:`fabplace.estimator.init_param_names`.
"""
from __future__ import annotations

from typing import Any

from .estimator import init_param_names
from .validation import to_jsonable

__all__ = ["ParamsMixin"]


def _plain(value):
    # Plain JSON types where possible (numpy scalars, tuples); other objects a caller set
    # are returned as they are rather than refused, as scikit-learn's get_params does.
    try:
        return to_jsonable(value, allow_nan=True)
    except TypeError:
        return value


class ParamsMixin:
    """``get_params`` / ``set_params`` / ``repr`` / equality from the ``__init__`` signature.

    Every ``__init__`` parameter must be stored under its own name (``self.p = p``), and
    ``__init__`` must not take ``*args`` or ``**kwargs``.
    """

    @classmethod
    def _param_names(cls) -> list[str]:
        return init_param_names(cls)  # signature order, so a repr reads like the call

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Constructor parameters as a JSON-serialisable dict.

        Parameters
        ----------
        deep : bool, default True
            Accepted for scikit-learn compatibility; there are no nested estimators.

        Returns
        -------
        dict
            ``{name: value}`` in signature order; ``type(self)(**params)`` rebuilds the
            object (tuples come back as lists, numpy scalars as Python numbers).
        """
        return {p: _plain(getattr(self, p)) for p in self._param_names()}

    def set_params(self, **params):
        """Set constructor parameters (scikit-learn style); returns ``self``.

        Raises
        ------
        ValueError
            A name that is not a constructor parameter (the message lists the valid ones).
        """
        valid = set(self._param_names())
        for k, v in params.items():
            if k not in valid:
                raise ValueError(
                    f"invalid parameter {k!r} for {type(self).__name__}; valid: {sorted(valid)}"
                )
            setattr(self, k, v)
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self.get_params() == other.get_params()

    def __hash__(self) -> int:
        # repr, not a tuple of the values: list-valued parameters are unhashable
        return hash((type(self).__name__, repr(sorted(self.get_params().items()))))
