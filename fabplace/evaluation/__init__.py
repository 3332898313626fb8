"""Evaluation of place recognition: metrics, figures and result files.

Matrices are ``(n_query, n_map)``, one row per query.
"""
from .metrics import (
    PRCurve,
    confidence,
    detection_correct,
    dilate_ground_truth,
    median_confidence,
    n_with_match,
    pr_summary,
    precision_recall,
    recall_at_k,
    top1_accuracy,
)
from .plots import (
    plot_posterior_matrix,
    plot_pr_curves,
    plot_score_histogram,
    save_figure,
)
from .report import markdown_table, to_jsonable, write_csv, write_json

__all__ = [
    "PRCurve",
    "confidence",
    "detection_correct",
    "dilate_ground_truth",
    "median_confidence",
    "n_with_match",
    "pr_summary",
    "precision_recall",
    "recall_at_k",
    "top1_accuracy",
    "plot_posterior_matrix",
    "plot_pr_curves",
    "plot_score_histogram",
    "save_figure",
    "markdown_table",
    "to_jsonable",
    "write_csv",
    "write_json",
]
