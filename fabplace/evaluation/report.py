"""Writing evaluation results: JSON, CSV and Markdown tables.

Files are written through a temporary file in the destination folder and ``os.replace``,
so an interrupted run never leaves a truncated result in place of a complete one.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..io import atomic_write_text
from ..validation import to_jsonable  # re-exported: the evaluation writers' converter

logger = logging.getLogger(__name__)

__all__ = ["to_jsonable", "write_json", "write_csv", "markdown_table"]


def write_json(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> Path:
    """Write ``obj`` as JSON atomically (see :func:`fabplace.validation.to_jsonable`).

    Parameters
    ----------
    path : path-like
    obj : JSON-like object, possibly holding numpy scalars/arrays, NaN, paths
    indent : int, default 2

    Returns
    -------
    Path
    """
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False) + "\n"
    out = atomic_write_text(path, text)
    logger.debug("wrote %s", out)
    return out


def _columns(rows: Sequence[Mapping], columns: Sequence[str] | None) -> list[str]:
    if columns is not None:
        return list(columns)
    seen: dict[str, None] = {}
    for row in rows:
        for k in row:
            seen.setdefault(k, None)
    return list(seen)


def _csv_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        x = float(v)
        return "" if math.isnan(x) else repr(x)  # repr: shortest round-tripping form
    return str(v)


def write_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]],
              columns: Sequence[str] | None = None) -> Path:
    """Write rows (dicts) as a CSV table atomically.

    Parameters
    ----------
    path : path-like
    rows : iterable of mapping
        One dict per row; a missing key leaves the cell empty.
    columns : sequence of str, optional
        Column order; default: the keys in order of first appearance.

    Returns
    -------
    Path

    Notes
    -----
    Floats are written at full precision (``repr``); NaN and None as an empty cell (read
    back as NaN by pandas).
    """
    rows = list(rows)
    cols = _columns(rows, columns)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    if cols:
        writer.writerow(cols)
    for row in rows:
        writer.writerow([_csv_cell(row.get(c)) for c in cols])
    return atomic_write_text(path, buf.getvalue())


#: Floats at least this large are written in scientific notation (3 significant digits).
_SCIENTIFIC_FROM = 1e6


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None,
                   floatfmt: str = ".3f") -> str:
    """Format rows (dicts) as a GitHub Markdown table.

    Parameters
    ----------
    rows : sequence of mapping
    columns : sequence of str, optional
        Column order; default: keys in order of first appearance.
    floatfmt : str, default ".3f"
        Format spec for floats; NaN prints as ``n/a``, magnitudes of 1e6 and more as ``.3g``
        (e.g. ``5.97e+66``), integers unchanged.

    Returns
    -------
    str
        Header, separator (numeric columns right-aligned) and one line per row, ending with
        a newline; ``""`` if there are no columns.
    """
    rows = list(rows)
    cols = _columns(rows, columns)
    if not cols:
        return ""

    def fmt(v: Any) -> str:
        if v is None:
            return ""
        if isinstance(v, (float, np.floating)):
            x = float(v)
            if math.isnan(x):
                return "n/a"
            # a confidence ratio of a sequence score can be 1e195: 196 digits say nothing
            return format(x, ".3g") if math.isfinite(x) and abs(x) >= _SCIENTIFIC_FROM else format(x, floatfmt)
        if isinstance(v, (np.integer, np.bool_)):
            v = v.item()
        return str(v).replace("|", "\\|").replace("\n", " ")

    numeric = [
        bool(rows) and all(_is_number(r.get(c)) or r.get(c) is None for r in rows)
        and any(_is_number(r.get(c)) for r in rows)
        for c in cols
    ]
    lines = ["| " + " | ".join(fmt(c) for c in cols) + " |",
             "|" + "|".join("---:" if n else "---" for n in numeric) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(c)) for c in cols) + " |")
    return "\n".join(lines) + "\n"
