"""Progress bars on stderr (tqdm), silent when disabled."""
from __future__ import annotations

import sys
from typing import Iterable


def progress_bar(iterable: Iterable, *, enabled: bool = True, desc: str | None = None, total=None):
    """Wrap ``iterable`` in a tqdm bar writing to stderr when ``enabled``."""
    if not enabled:
        return iterable
    try:
        from tqdm.auto import tqdm
    except ImportError:  # tqdm is a dependency, but keep the library usable without it
        return iterable
    return tqdm(iterable, desc=desc, total=total, file=sys.stderr, leave=False, dynamic_ncols=True)
