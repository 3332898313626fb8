"""Tests of fabplace.evaluation.plots and fabplace.evaluation.report."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from fabplace.evaluation.metrics import precision_recall
from fabplace.evaluation.plots import (
    plot_posterior_matrix,
    plot_pr_curves,
    plot_score_histogram,
    save_figure,
)
from fabplace.evaluation.report import markdown_table, to_jsonable, write_csv, write_json

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG_MAGIC


# ----------------------------------------------------------------------------- plots


def test_plot_pr_curves(tmp_path):
    from matplotlib.figure import Figure

    a = precision_recall([3, 2, 1], [True, True, False], 3)
    b = precision_recall([3, 2, 1], [False, True, True], 3)
    empty = precision_recall([np.nan], [False], 3)
    fig = plot_pr_curves({"a": a, "b": b, "none": empty}, title="PR")
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0].startswith("a (R@100%P 0.667")
    assert labels[1].startswith("b (R@100%P 0.000")
    assert ax.get_xlabel() == "recall" and ax.get_ylabel() == "precision"
    out = save_figure(fig, tmp_path / "sub" / "pr.png")
    assert _is_png(out)
    assert not list((tmp_path / "sub").glob(".*tmp"))  # no temporary file left


def test_plot_pr_curves_type_check():
    with pytest.raises(TypeError, match="PRCurve"):
        plot_pr_curves({"x": [1, 2]})


def test_plot_posterior_matrix(tmp_path):
    rng = np.random.default_rng(0)
    m = rng.random((20, 15))
    m[0, 0] = -np.inf
    gt = np.zeros((20, 15), bool)
    gt[np.arange(15) + 5, np.arange(15)] = True
    det = rng.integers(-1, 15, 20)
    ok = np.array([d >= 0 and gt[i, d] for i, d in enumerate(det)])
    fig = plot_posterior_matrix(m, gt, detections=det, correct=ok, title="posterior")
    ax = fig.axes[0]
    # ground truth + correct + wrong scatter layers
    assert len(ax.collections) == 3
    offsets = ax.collections[0].get_offsets()
    assert len(offsets) == gt.sum()
    # scatter is (x = map index, y = query index)
    assert {tuple(map(int, xy)) for xy in offsets} == {(j, i) for i, j in zip(*np.nonzero(gt))}
    assert _is_png(save_figure(fig, tmp_path / "post.png"))
    fig = plot_posterior_matrix(m, gt, log=True)
    assert _is_png(save_figure(fig, tmp_path / "post_log.png"))


def test_plot_posterior_matrix_into_axes(tmp_path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure()
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    out = plot_posterior_matrix(np.eye(4), np.eye(4, dtype=bool), ax=ax2)
    assert out is fig
    assert ax2.images and not ax1.images
    with pytest.raises(ValueError, match="differs"):
        plot_posterior_matrix(np.eye(4), np.eye(3, dtype=bool))


def test_plot_score_histogram(tmp_path):
    rng = np.random.default_rng(1)
    s = rng.normal(size=50)
    s[0] = np.nan
    fig = plot_score_histogram(s, rng.random(50) < 0.5)
    assert _is_png(save_figure(fig, tmp_path / "hist.png"))


# ----------------------------------------------------------------------------- report


def test_write_json_numpy_and_nan(tmp_path):
    obj = {
        "a": np.float32(0.5),
        "b": np.int64(7),
        "c": np.array([1.0, np.nan, np.inf]),
        "d": float("nan"),
        "e": np.bool_(True),
        "f": (1, 2),
        "g": tmp_path / "x.png",
        3: np.arange(4).reshape(2, 2),
        "nested": [{"z": np.float64(-np.inf)}],
    }
    out = write_json(tmp_path / "r" / "res.json", obj)
    text = out.read_text()
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text)
    assert back["a"] == 0.5 and back["b"] == 7 and back["e"] is True
    assert back["c"] == [1.0, None, None] and back["d"] is None
    assert back["f"] == [1, 2] and back["g"] == str(tmp_path / "x.png")
    assert back["3"] == [[0, 1], [2, 3]]
    assert back["nested"] == [{"z": None}]
    assert not list((tmp_path / "r").glob(".*tmp"))


def test_write_json_refuses_unknown(tmp_path):
    with pytest.raises(TypeError, match=r"obj\['k'\]: cannot write object"):
        write_json(tmp_path / "x.json", {"k": object()})
    assert not (tmp_path / "x.json").exists()


def test_to_jsonable_dataclass():
    curve = precision_recall([2.0, 1.0], [True, False], 1)
    d = to_jsonable(curve)
    assert d["precision"] == [1.0, 0.5] and d["n_positives"] == 1


def test_write_csv(tmp_path):
    rows = [
        {"method": "fabmap", "recall": 0.5, "n": np.int64(3)},
        {"method": "bow", "recall": float("nan"), "extra": "x,y"},
    ]
    out = write_csv(tmp_path / "t.csv", rows)
    with out.open(newline="") as fh:
        back = list(csv.reader(fh))
    assert back[0] == ["method", "recall", "n", "extra"]
    assert back[1] == ["fabmap", "0.5", "3", ""]
    assert back[2] == ["bow", "", "", "x,y"]
    out = write_csv(tmp_path / "t2.csv", rows, columns=["recall", "method"])
    assert out.read_text().splitlines()[0] == "recall,method"
    assert float(out.read_text().splitlines()[1].split(",")[0]) == 0.5


def test_markdown_table():
    rows = [
        {"method": "fabmap", "ap": 0.12345, "n": 10},
        {"method": "a|b", "ap": float("nan"), "n": np.int64(2)},
    ]
    text = markdown_table(rows)
    lines = text.strip().split("\n")
    assert lines[0] == "| method | ap | n |"
    assert lines[1] == "|---|---:|---:|"
    assert lines[2] == "| fabmap | 0.123 | 10 |"
    assert lines[3] == "| a\\|b | n/a | 2 |"
    text = markdown_table(rows, columns=["ap"], floatfmt=".1%")
    assert text.split("\n")[2] == "| 12.3% |"
    assert markdown_table([]) == ""
    assert markdown_table([], columns=["a"]).strip().split("\n") == ["| a |", "|---|"]


def test_markdown_table_writes_huge_floats_in_scientific_notation():
    """A sequence score's confidence ratio can be 1e195: three significant digits, not 196."""
    from fabplace.evaluation.report import markdown_table

    table = markdown_table([{"big": 5.966e66, "small": 0.5, "edge": 999_999.5, "neg": -2.5e7, "inf": float("inf")}])
    row = table.splitlines()[2]
    assert "| 5.97e+66 | 0.500 | 999999.500 | -2.5e+07 | inf |" == row
