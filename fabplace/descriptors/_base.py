"""Shared private helpers of the global descriptors: parameter checks and the
get_params / set_params / repr / equality base class."""
from __future__ import annotations

import inspect
import numbers
from typing import Any

import numpy as np


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer; got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}; got {value}")
    return int(value)


def _check_float(name: str, value, low: float | None = None, *, strict: bool = False) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number; got {value!r}")
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite; got {value}")
    if low is not None and (value < low or (strict and value == low)):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {low}; got {value}")
    return value


def _check_bool(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False; got {value!r}")
    return bool(value)


def _check_choice(name: str, value, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {choices}; got {value!r}")
    return value


def _image_hw(image_shape) -> tuple[int, int]:
    """(H, W) of an image shape ``(H, W)`` or ``(H, W, C)``, validated."""
    try:
        shape = tuple(int(s) for s in image_shape)
    except TypeError as exc:
        raise TypeError(f"image_shape must be a tuple like (H, W); got {image_shape!r}") from exc
    if len(shape) not in (2, 3) or (len(shape) == 3 and shape[2] not in (1, 3, 4)):
        raise ValueError(f"image_shape must be (H, W) or (H, W, C); got {image_shape!r}")
    if shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"image_shape has a zero size: {image_shape!r}")
    return shape[0], shape[1]


def _jsonable(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, numbers.Real):
        return float(v)
    if isinstance(v, (tuple, list)):
        return [_jsonable(x) for x in v]
    return v


class _DescriptorBase:
    """get_params / set_params / repr / equality shared by the descriptors.

    Attributes
    ----------
    name : str
        Registry name.
    needs_colour : bool
        True for descriptors that only take RGB images; the observation encoder then gives
        them a grey frame as the neutral image R = G = B (``fabplace.encoder.descriptor_input``).
    """

    name: str = ""
    needs_colour: bool = False

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return [p for p in sig.parameters if p != "self"]

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Constructor parameters as a JSON-serialisable dict.

        Returns
        -------
        dict
            ``{name: value}``; ``type(self)(**params)`` rebuilds the descriptor
            (tuples come back as lists, which the constructor accepts too).
        """
        return {p: _jsonable(getattr(self, p)) for p in self._param_names()}

    def set_params(self, **params):
        """Set constructor parameters (scikit-learn style); returns ``self``."""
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
        return hash((type(self).__name__, repr(sorted(self.get_params().items()))))
