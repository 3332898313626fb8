"""Evaluation figures: precision-recall curves and posterior / similarity matrices.

matplotlib is imported only inside these functions. Figures are built without pyplot
(``matplotlib.figure.Figure`` on an Agg canvas), so nothing here touches the global
backend or leaks figures; pass ``ax`` to draw into an existing pyplot figure instead.
Every function returns the :class:`~matplotlib.figure.Figure`; write it with
:func:`save_figure`.
"""
from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Mapping

import numpy as np

from ..io import atomic_write
from .metrics import PRCurve

logger = logging.getLogger(__name__)

__all__ = ["new_figure", "save_figure", "plot_pr_curves", "plot_posterior_matrix",
           "plot_score_histogram"]

DPI = 120


def new_figure(figsize=(6.0, 5.0)):
    """A pyplot-free Figure on an Agg canvas and its single Axes.

    Returns
    -------
    (Figure, Axes)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _figure_and_axes(ax, figsize):
    if ax is None:
        return new_figure(figsize)
    return ax.get_figure(), ax


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Write ``fig`` as PNG (dpi 120) through a temporary file, then close it.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    path : path-like
        Destination; parent folders are created. The file appears only when complete.

    Returns
    -------
    Path
        The path written.
    """
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=DPI)
    # only figures created through pyplot are registered there; closing frees them
    plt = sys.modules.get("matplotlib.pyplot")
    if plt is not None:
        plt.close(fig)
    logger.debug("saved figure %s", path)
    return path


def plot_pr_curves(curves: Mapping[str, PRCurve], *, ax=None, title: str | None = None):
    """Precision-recall curves, recall on x and precision on y.

    Parameters
    ----------
    curves : mapping of str to PRCurve
        Label -> curve. The legend gives each curve's recall at 100 % precision and AP; the
        recall at 100 % precision is also marked on the curve with a star.
    ax : matplotlib Axes, optional
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, ax = _figure_and_axes(ax, (6.0, 5.0))
    for label, curve in curves.items():
        if not isinstance(curve, PRCurve):
            raise TypeError(f"curves[{label!r}] must be a PRCurve, got {type(curve).__name__}")
        r100 = curve.recall_at_100_precision
        ap = curve.average_precision
        text = f"{label} (R@100%P {r100:.3f}, AP {ap:.3f})"
        if len(curve) == 0:
            ax.plot([], [], label=text + " - no detection")
            continue
        # start at recall 0 with the first precision so the curve reaches the y axis
        rec = np.r_[0.0, curve.recall]
        prec = np.r_[curve.precision[0], curve.precision]
        (line,) = ax.plot(rec, prec, drawstyle="steps-pre", label=text)
        if np.isfinite(r100) and r100 > 0:
            ax.plot([r100], [1.0], marker="*", markersize=10, color=line.get_color(),
                    linestyle="none")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend(loc="lower left", fontsize="small")
    if title:
        ax.set_title(title)
    return fig


def plot_posterior_matrix(
    matrix,
    gt,
    *,
    detections=None,
    correct=None,
    ax=None,
    title: str | None = None,
    log: bool = False,
):
    """Show a (n_query, n_map) posterior or similarity matrix with the ground truth.

    Parameters
    ----------
    matrix : array_like of float, shape (n_query, n_map)
        Rows = queries (y axis), columns = map places (x axis). Non-finite entries are
        left blank.
    gt : array_like of bool, shape (n_query, n_map)
        True pairs, drawn as small cyan dots.
    detections : array_like of int, shape (n_query,), optional
        Detected map index per query, ``-1`` = none.
    correct : array_like of bool, shape (n_query,), optional
        Whether each detection is correct: green dots if True, red if False (all drawn
        orange when omitted).
    ax : matplotlib Axes, optional
    title : str, optional
    log : bool, default False
        Logarithmic colour scale (non-positive entries left blank).

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.colors import LogNorm

    m = np.asarray(matrix, dtype=float)
    g = np.asarray(gt, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"matrix must be 2-D (n_query, n_map), got shape {m.shape}")
    if g.shape != m.shape:
        raise ValueError(f"gt shape {g.shape} differs from matrix shape {m.shape}")
    mask = ~np.isfinite(m)
    if log:
        mask |= m <= 0
    data = np.ma.masked_array(m, mask=mask)
    norm = None
    if log and data.count():
        norm = LogNorm(vmin=float(data.min()), vmax=float(data.max()))

    fig, ax = _figure_and_axes(ax, (7.0, 6.0))
    im = ax.imshow(data, aspect="auto", interpolation="nearest", origin="upper",
                   cmap="viridis", norm=norm)
    fig.colorbar(im, ax=ax, shrink=0.8)
    qi, mj = np.nonzero(g)
    if qi.size:
        ax.scatter(mj, qi, s=1.5, marker="s", color="cyan", alpha=0.6, linewidths=0,
                   label="ground truth")
    if detections is not None:
        det = np.asarray(detections)
        if det.shape != (m.shape[0],):
            raise ValueError(f"detections must have shape ({m.shape[0]},), got {det.shape}")
        has = det >= 0
        rows = np.flatnonzero(has)
        if correct is None:
            ax.scatter(det[has], rows, s=6, color="orange", linewidths=0, label="detection")
        else:
            ok = np.asarray(correct, dtype=bool)
            if ok.shape != det.shape:
                raise ValueError(f"correct must have shape {det.shape}, got {ok.shape}")
            good = has & ok
            bad = has & ~ok
            ax.scatter(det[good], np.flatnonzero(good), s=6, color="limegreen", linewidths=0,
                       label="correct detection")
            ax.scatter(det[bad], np.flatnonzero(bad), s=6, color="red", linewidths=0,
                       label="wrong detection")
    ax.set_xlim(-0.5, m.shape[1] - 0.5)
    ax.set_ylim(m.shape[0] - 0.5, -0.5)
    ax.set_xlabel("map place")
    ax.set_ylabel("query")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize="small", markerscale=3)
    if title:
        ax.set_title(title)
    return fig


def plot_score_histogram(scores, correct, *, bins: int = 50, ax=None, title: str | None = None):
    """Histogram of detection scores split into correct and wrong detections.

    Parameters
    ----------
    scores : array_like of float, shape (n,)
        Non-finite scores (NaN / ``-inf`` = no detection, and ``+inf``) are dropped.
    correct : array_like of bool, shape (n,)
    bins : int, default 50
    ax : matplotlib Axes, optional
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    s = np.asarray(scores, dtype=float)
    c = np.asarray(correct, dtype=bool)
    if s.shape != c.shape or s.ndim != 1:
        raise ValueError(f"scores and correct must be 1-D of equal length, got {s.shape}, {c.shape}")
    keep = np.isfinite(s)
    s, c = s[keep], c[keep]
    fig, ax = _figure_and_axes(ax, (6.0, 4.0))
    if s.size:
        edges = np.histogram_bin_edges(s, bins=bins)
        ax.hist(s[c], bins=edges, alpha=0.6, color="limegreen", label=f"correct ({c.sum()})")
        ax.hist(s[~c], bins=edges, alpha=0.6, color="red", label=f"wrong ({(~c).sum()})")
        ax.legend(fontsize="small")
    ax.set_xlabel("score")
    ax.set_ylabel("detections")
    if title:
        ax.set_title(title)
    return fig
