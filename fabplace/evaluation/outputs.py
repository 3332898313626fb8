"""The one writer of an evaluation's outputs: metrics, tables, detections and plots."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from ..io import atomic_write_text
from .report import markdown_table, write_csv, write_json
from .runners import Evaluation

logger = logging.getLogger(__name__)

__all__ = ["TABLE_COLUMNS", "OUTPUT_FILES", "write_evaluation"]

#: Columns of the human-readable table, in order.
TABLE_COLUMNS = [
    "dataset", "method", "tolerance", "recall_at_100_precision", "average_precision",
    "precision_at_threshold", "recall_at_threshold", "accuracy", "recall_at_5", "recall_at_10",
    "median_confidence", "n_queries", "n_positives", "median_ms_per_query",
]

#: What :func:`write_evaluation` writes (the plots only with ``plots=True``).
OUTPUT_FILES = ("metrics.json", "metrics.csv", "metrics.md", "detections.csv", "pr_curve.png",
                "posterior_matrix.png")


def write_evaluation(evaluation: Evaluation, metrics: dict[str, Any], out_dir, *, title: str,
                     plots: bool = True) -> Path:
    """Write an evaluation into ``out_dir``.

    Parameters
    ----------
    evaluation : Evaluation
        Rows, detections, curves and posterior of the run.
    metrics : dict
        The full content of ``metrics.json`` (the run's figures plus what the caller added).
    out_dir : path-like
        Created if missing. Receives ``metrics.json``, ``metrics.csv``, ``metrics.md``,
        ``detections.csv`` and, with ``plots``, ``pr_curve.png`` and ``posterior_matrix.png``.
    title : str
        Title of the plots (the dataset's name).
    plots : bool, default True

    Returns
    -------
    Path
        ``out_dir``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "detections.csv", evaluation.detections)
    if plots:
        if evaluation.posterior is None:
            raise ValueError("plots need the posterior matrix: run with posterior_matrix=True")
        _plots(out, evaluation, title)
    write_json(out / "metrics.json", metrics)
    write_csv(out / "metrics.csv", evaluation.rows)
    atomic_write_text(out / "metrics.md", markdown_table(evaluation.rows, columns=TABLE_COLUMNS) + "\n")
    logger.debug("wrote the outputs of %s into %s", title, out)
    return out


def _plots(out: Path, evaluation: Evaluation, title: str) -> None:
    from .plots import plot_posterior_matrix, plot_pr_curves, save_figure

    save_figure(plot_pr_curves(evaluation.curves, title=f"{title}: precision-recall"), out / "pr_curve.png")
    save_figure(
        plot_posterior_matrix(evaluation.posterior, evaluation.ground_truth,
                              detections=evaluation.plot_detections, correct=evaluation.correct,
                              title=f"{title}: posterior (rows = queries)"),
        out / "posterior_matrix.png",
    )
