"""Open any saved place map as the class that saved it."""
from __future__ import annotations

import os

from .exceptions import FormatError
from .io import peek_header

__all__ = ["load_map"]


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
        Unreadable file, or not a place map.
    """
    kind = peek_header(path).get("kind")
    if kind == "fabmap2_map":
        from .fabmap2 import FabMap2

        return FabMap2.load(path)
    if kind == "place_map":
        from .fabmap_fast import load

        return load(path)
    from .fabmap import FabMap

    FabMap.load(path)  # reports what is wrong with the file (missing, corrupt, other kind)
    raise FormatError(f"{path}: not a place map")  # pragma: no cover - load raised already
