"""The registry of place-map variants: build one by name, open any saved one as its class.

Every variant implements :class:`fabplace.place_map.PlaceMap` (same methods, same meaning of
the scores); the names are those of the ``fabmap.variant`` configuration key and of the CLI's
``--variant``:

========== =========================================== ==========================
name       class                                        file (kind / variant)
========== =========================================== ==========================
fabmap1    :class:`fabplace.fabmap.FabMap` (exact)      place_map / none
fabmap2    :class:`fabplace.fabmap2.FabMap2`            fabmap2_map
lut        :class:`fabplace.fabmap_fast.FabMapLUT`      place_map / "lut"
fbo        :class:`fabplace.fabmap_fast.FabMapFBO`      place_map / "fbo"
========== =========================================== ==========================

The classes are imported on first use (numba compiles their kernels), so importing this
module stays cheap.
"""
from __future__ import annotations

import importlib
import os

from .exceptions import FormatError
from .io import peek_header, peek_params

__all__ = ["VARIANTS", "map_class", "make_map", "load_map"]

# name -> (module, class); the order is the one users see (CLI choices, docs)
_REGISTRY = {
    "fabmap1": ("fabmap", "FabMap"),
    "fabmap2": ("fabmap2", "FabMap2"),
    "lut": ("fabmap_fast", "FabMapLUT"),
    "fbo": ("fabmap_fast", "FabMapFBO"),
}
#: Names of the place-map variants, for ``make_map`` and the ``--variant`` choices.
VARIANTS = tuple(_REGISTRY)


def map_class(variant: str) -> type:
    """The class of a variant name.

    Parameters
    ----------
    variant : {"fabmap1", "fabmap2", "lut", "fbo"}

    Returns
    -------
    type
        A :class:`fabplace.place_map.PlaceMap` subclass.

    Raises
    ------
    ValueError
        An unknown name.
    """
    if not isinstance(variant, str) or variant not in _REGISTRY:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    module, name = _REGISTRY[variant]
    return getattr(importlib.import_module(f".{module}", __package__), name)


def make_map(variant: str, tree, **params):
    """An empty place map of the named variant.

    Parameters
    ----------
    variant : {"fabmap1", "fabmap2", "lut", "fbo"}
    tree : ChowLiuTree
        Fitted tree over the V observation bits.
    **params
        Constructor keywords of the class (detector model, ``model``, ``new_place``, ...;
        ``precision`` for lut, ``rejection_threshold`` etc. for fbo).

    Returns
    -------
    PlaceMap
    """
    return map_class(variant)(tree, **params)


def load_map(path: str | os.PathLike):
    """Load a map saved by ``FabMap``, ``FabMapLUT``, ``FabMapFBO`` or ``FabMap2``.

    Parameters
    ----------
    path : path-like
        A ``.npz`` written by one of the maps' ``save``.

    Returns
    -------
    FabMap or FabMapLUT or FabMapFBO or FabMap2
        The class named by the file's header (kind and variant), so a loaded map gives
        the same answers as the saved one.

    Raises
    ------
    FormatError
        Unreadable file, not a place map, or an unknown variant.
    """
    kind = peek_header(path).get("kind")
    if kind == "fabmap2_map":
        return map_class("fabmap2").load(path)
    if kind == "place_map":
        variant = peek_params(path).get("variant")  # absent: an exact FAB-MAP 1.0 map
        if variant is None:
            return map_class("fabmap1").load(path)
        if not isinstance(variant, str) or variant not in ("lut", "fbo"):
            raise FormatError(f"{path}: unknown FAB-MAP variant {str(variant)[:40]!r}; known: "
                              "['fbo', 'lut']")
        return map_class(variant).load(path)
    # reports what is wrong with the file (missing, corrupt, other kind)
    map_class("fabmap1").load(path)
    raise FormatError(f"{path}: not a place map")  # pragma: no cover - load raised already
