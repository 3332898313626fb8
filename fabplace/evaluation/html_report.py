"""A self-contained HTML report of an evaluation: the figures, the plots and the image pairs behind them.

:func:`write_html_report` turns the typed outcome of a run (:class:`~fabplace.evaluation.runners.Evaluation`
and the content of ``metrics.json``) into ``OUT/report.html`` and ``OUT/report_files/``:

- the figures table (the numbers of ``metrics.json``), the precision-recall curve and the
  posterior (or score) matrix with the ground truth, as PNG;
- a gallery of image pairs: the most confident true positives, the false positives (accepted
  but wrong) and the missed revisits (a true match exists, nothing was accepted), each with
  its posterior and its inlier count when geometric verification ran;
- for traverses, top-5 strips for a bounded sample of queries.

Nothing is recomputed: the pairs are read from the run's detections, posterior matrix and
ground truth. The page loads nothing from the network (inline CSS and JavaScript, a
Content-Security-Policy that forbids other origins, images as small JPEG thumbnails referenced
relatively) and reads fully without JavaScript, which only adds filters and click-to-enlarge.
Every string from the data (file names, the dataset's name) is HTML-escaped.
"""
from __future__ import annotations

import html
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..exceptions import ImageError
from ..io import atomic_write, atomic_write_text
from ..posterior import top_k
from .outputs import TABLE_COLUMNS
from .runners import Evaluation

logger = logging.getLogger(__name__)

__all__ = ["REPORT_NAME", "FILES_DIR", "Pair", "Strip", "Gallery", "select_gallery", "figure_table",
           "render_report", "write_html_report"]

#: The page, in the output folder.
REPORT_NAME = "report.html"
#: The folder of its images, beside it.
FILES_DIR = "report_files"
#: Longest side of a thumbnail, in pixels.
THUMB_SIDE = 160
_JPEG_QUALITY = 82
#: Sections of ``metrics.json`` that are not figures of the run.
_NOT_FIGURES = ("config", "platform", "descriptor", "extraction", "strict", "baseline", "skipped_images",
                "route_continuity", "adaptation")


@dataclass(frozen=True)
class Pair:
    """One image pair of the gallery.

    Attributes
    ----------
    query : int
        Query index (the frame, for a sequence).
    match : int
        Map index shown beside it (the detection, or for a missed revisit its most probable
        true match).
    posterior : float
        Posterior of ``match`` for this query (the run's posterior matrix: unsmoothed, the
        new place left out).
    inliers : int or None
        RANSAC inliers of the pair; None when it was not geometrically verified.
    correct : bool
        Whether ``match`` is a true match (within the tolerance).
    best : int
        What the run detected for this query (-1: nothing); differs from ``match`` for a
        missed revisit.
    """

    query: int
    match: int
    posterior: float
    inliers: int | None
    correct: bool
    best: int = -1


@dataclass(frozen=True)
class Strip:
    """A query and its most probable references (traverses).

    Attributes
    ----------
    query : int
    references : tuple of int
        Most probable first.
    posteriors : tuple of float
        Posterior of each reference.
    true : tuple of bool
        Whether each reference is a true match (within the tolerance).
    detection : int
        The run's detection for the query (-1: none).
    correct : bool
        Whether the detection is a true match.
    """

    query: int
    references: tuple[int, ...]
    posteriors: tuple[float, ...]
    true: tuple[bool, ...]
    detection: int
    correct: bool


@dataclass(frozen=True)
class Gallery:
    """The pairs and strips a report shows, with the counts behind the capped lists.

    Attributes
    ----------
    true_positives : list of Pair
        The most confident accepted true matches, most probable first.
    false_positives : list of Pair
        Accepted wrong matches, most probable first, at most the cap.
    n_false_positives : int
        All of them (``len(false_positives)`` plus those left out).
    missed : list of Pair
        Queries with a true match and no accepted detection, the most probable true match
        shown, most probable first, at most the cap.
    n_missed : int
    n_true_positives : int
    strips : list of Strip
        Traverses only; empty for a sequence.
    """

    true_positives: list[Pair]
    false_positives: list[Pair]
    n_false_positives: int
    missed: list[Pair]
    n_missed: int
    n_true_positives: int
    strips: list[Strip]


def _check_count(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    return int(value)


def _inliers(row: Mapping[str, Any]) -> int | None:
    v = row.get("n_inliers", "")
    return None if v == "" or v is None else int(v)


def _outcomes(evaluation: Evaluation):
    """Per query, from the detections rows: (detected place, verified place, accepted, inliers).

    The verified place is the one whose inliers the row reports: the detection, or for a
    traverse query whose every candidate failed, its most probable reference.
    """
    out = []
    for row in evaluation.detections:
        if evaluation.kind == "sequence":
            place = verified = int(row["best_frame"])
        else:
            place = int(row["detection"])
            verified = place if place >= 0 else int(row["best_reference"])
        out.append((place, verified, bool(row["accepted"]), _inliers(row)))
    return out


def _evenly(indices: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` of ``indices``, evenly spaced, first and last kept."""
    if indices.size <= n:
        return indices
    if n == 0:
        return indices[:0]
    return indices[np.unique(np.round(np.linspace(0, indices.size - 1, n)).astype(np.int64))]


def select_gallery(evaluation: Evaluation, *, n_true: int = 12, max_listed: int = 24, n_strips: int = 30,
                   max_wrong_strips: int = 30, strip_length: int = 5) -> Gallery:
    """Choose the pairs (and, for traverses, the strips) a report shows.

    Parameters
    ----------
    evaluation : Evaluation
        With its posterior matrix (``posterior_matrix=True``).
    n_true : int, default 12
        True positives shown (the most probable).
    max_listed : int, default 24
        Cap on the false positives and on the missed revisits shown (the count says how
        many more there are).
    n_strips : int, default 30
        Traverses: queries shown evenly spaced over the run, ...
    max_wrong_strips : int, default 30
        ... plus up to this many wrongly answered queries that have a true match (evenly
        spaced among them).
    strip_length : int, default 5
        References per strip.

    Returns
    -------
    Gallery

    Raises
    ------
    ValueError
        Without the posterior matrix, or a count that is not an int >= 0.
    """
    n_true, max_listed = _check_count("n_true", n_true), _check_count("max_listed", max_listed)
    n_strips = _check_count("n_strips", n_strips)
    max_wrong_strips = _check_count("max_wrong_strips", max_wrong_strips)
    strip_length = _check_count("strip_length", strip_length)
    post = evaluation.posterior
    if post is None:
        raise ValueError("the report needs the posterior matrix: evaluate with posterior_matrix=True")
    gt = np.asarray(evaluation.ground_truth, dtype=bool)
    correct = np.asarray(evaluation.correct, dtype=bool)
    outcomes = _outcomes(evaluation)
    tp, fp, missed = [], [], []
    for i, (place, verified, accepted, inliers) in enumerate(outcomes):
        if accepted:
            pair = Pair(i, place, float(post[i, place]), inliers if verified == place else None,
                        bool(correct[i]), place)
            (tp if correct[i] else fp).append(pair)
        elif gt[i].any():
            true_places = np.flatnonzero(gt[i])
            j = int(true_places[np.argmax(post[i, true_places])])  # ties: the first listed
            # inliers belong to the pair that was verified, which may not be the one shown
            missed.append(Pair(i, j, float(post[i, j]), inliers if verified == j else None, True, place))

    def by_posterior(pairs):  # most probable first, ties in query order
        return sorted(pairs, key=lambda p: (-np.nan_to_num(p.posterior, nan=-1.0), p.query))

    strips = []
    if evaluation.kind == "traverses":
        n = len(outcomes)
        wrong = np.flatnonzero(~correct & gt.any(axis=1))
        chosen = np.union1d(_evenly(np.arange(n), n_strips), _evenly(wrong, max_wrong_strips))
        for q in chosen:
            refs = top_k(post[q], strip_length)
            strips.append(Strip(int(q), tuple(int(r) for r in refs), tuple(float(post[q, r]) for r in refs),
                                tuple(bool(gt[q, r]) for r in refs), outcomes[q][0], bool(correct[q])))
    return Gallery(true_positives=by_posterior(tp)[:n_true], false_positives=by_posterior(fp)[:max_listed],
                   n_false_positives=len(fp), missed=by_posterior(missed)[:max_listed], n_missed=len(missed),
                   n_true_positives=len(tp), strips=strips)


# ----------------------------------------------------------------------------- figures table
def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _numeric_leaves(section: Mapping[str, Any], skip=()) -> dict[str, float]:
    """Numbers of a metrics section, nested dicts (``recall_at``) flattened as ``outer.inner``."""
    out = {}
    for k, v in section.items():
        if k in skip:
            continue
        if _is_number(v):
            out[k] = v
        elif isinstance(v, Mapping):
            out.update({f"{k}.{kk}": vv for kk, vv in v.items() if _is_number(vv)})
    return out


def figure_table(metrics: Mapping[str, Any]) -> tuple[list[str], list[tuple[str, dict[str, Any]]]]:
    """The numbers of ``metrics.json`` as a table: one row per figure, one column per scoring.

    Parameters
    ----------
    metrics : mapping
        The content of ``metrics.json``.

    Returns
    -------
    columns : list of str
        ``"run"``, then ``"strict"`` (sequences: tolerance 0) and ``"baseline"`` when present.
    rows : list of (key, {column: value})
        ``key`` is the path in ``metrics.json`` below the column's section (``recall_at.5``);
        the summary table's columns first, then the others in name order.
    """
    sections = {"run": _numeric_leaves(metrics, skip=_NOT_FIGURES)}
    if isinstance(metrics.get("strict"), Mapping):
        sections["strict"] = _numeric_leaves(metrics["strict"])
    base = metrics.get("baseline")
    if isinstance(base, Mapping) and "not_run" not in base:
        sections["baseline"] = _numeric_leaves(base)
    keys = {k for s in sections.values() for k in s}
    order = [k for k in TABLE_COLUMNS if k in keys] + sorted(keys - set(TABLE_COLUMNS))
    return list(sections), [(k, {c: s[k] for c, s in sections.items() if k in s}) for k in order]


def _fmt(v) -> str:
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    x = float(v)
    if math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    if abs(x) >= 1e6:  # a sequence score's confidence ratio can be 1e195
        return f"{x:.3g}"
    return f"{x:.3f}" if abs(x) < 1000 else f"{x:.0f}"


def _data_value(v) -> str:
    """The exact value, for readers of the page (``repr`` round-trips a float)."""
    return str(int(v)) if isinstance(v, (int, np.integer)) else repr(float(v))


# ----------------------------------------------------------------------------- rendering
_E = html.escape  # quote=True: safe inside attribute values too

_CSS = """
:root { --tp: #1a7f37; --fp: #cf222e; --miss: #9a6700; --ink: #1f2328; --muted: #59636e; }
* { box-sizing: border-box; }
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--ink);
       margin: 0 auto; max-width: 1200px; padding: 1rem 1.5rem 3rem; background: #fff; }
h1 { font-size: 1.6rem; margin: .2rem 0; } h2 { border-bottom: 1px solid #d1d9e0; padding-bottom: .2rem;
     margin-top: 2rem; } h3 { margin-bottom: .3rem; }
.muted, figcaption, .note { color: var(--muted); } .note { font-size: .9rem; max-width: 60rem; }
nav a { margin-right: 1rem; }
dl.run { display: grid; grid-template-columns: max-content 1fr; gap: .1rem 1rem; margin: .5rem 0; }
dl.run dt { font-weight: 600; } dl.run dd { margin: 0; overflow-wrap: anywhere; }
table.figures { border-collapse: collapse; font-variant-numeric: tabular-nums; }
table.figures th, table.figures td { padding: .15rem .7rem; border-bottom: 1px solid #eaeef2; }
table.figures td { text-align: right; } table.figures th[scope=row] { text-align: left; font-weight: 500; }
.plots { display: flex; flex-wrap: wrap; gap: 1rem; margin-top: 1rem; }
.plots figure { flex: 1 1 420px; margin: 0; max-width: 560px; }
.plots img { width: 100%; height: auto; border: 1px solid #d1d9e0; }
.grid { display: flex; flex-wrap: wrap; gap: .8rem; }
figure.pair { margin: 0; padding: .4rem; border: 2px solid #d1d9e0; border-radius: 6px; width: 346px; }
figure.pair.tp { border-color: var(--tp); } figure.pair.fp { border-color: var(--fp); }
figure.pair.miss { border-color: var(--miss); }
.imgs { display: flex; gap: 4px; } .imgs > * { flex: 1 1 0; min-width: 0; }
img.thumb { display: block; width: 100%; height: auto; background: #eee; }
.missing { display: flex; align-items: center; justify-content: center; aspect-ratio: 4 / 3;
           background: #eee; font-size: .8rem; color: var(--muted); text-align: center; }
figcaption { font-size: .8rem; margin-top: .3rem; overflow-wrap: anywhere; }
figcaption b { color: var(--ink); }
.tag { font-weight: 700; } .tp .tag { color: var(--tp); } .fp .tag { color: var(--fp); }
.miss .tag { color: var(--miss); }
.more { font-style: italic; color: var(--muted); }
.strip { display: grid; grid-template-columns: repeat(6, minmax(0, 1fr)); gap: 4px; margin: .5rem 0;
         padding: .3rem; border-left: 4px solid var(--tp); background: #f6f8fa; }
.strip.wrong { border-left-color: var(--fp); }
.strip figure { margin: 0; } .strip figure.q img { outline: 2px solid var(--ink); }
.strip figure.true img { outline: 3px solid var(--tp); outline-offset: -3px; }
.strip figcaption { font-size: .72rem; }
.toolbar { position: sticky; top: 0; background: #fffe; padding: .4rem 0; z-index: 2; }
.toolbar label { margin-right: 1rem; }
figure.big { width: 100%; } figure.big .imgs { max-width: 900px; }
.clickable { cursor: zoom-in; } figure.big.clickable { cursor: zoom-out; }
"""

# progressive enhancement only: the page is complete without it
_JS = """
(function () {
  var body = document.body;
  body.setAttribute("data-js", "ready");
  body.setAttribute("data-thumbs", String(document.querySelectorAll("img.thumb").length));
  var groups = document.querySelectorAll("section.pairs[data-kind]");
  if (groups.length) {
    var bar = document.createElement("div");
    bar.className = "toolbar";
    bar.appendChild(document.createTextNode("Show: "));
    groups.forEach(function (g) {
      var label = document.createElement("label"), box = document.createElement("input");
      box.type = "checkbox"; box.checked = true;
      box.addEventListener("change", function () { g.hidden = !box.checked; });
      label.appendChild(box);
      label.appendChild(document.createTextNode(" " + g.getAttribute("data-title")));
      bar.appendChild(label);
    });
    bar.appendChild(document.createTextNode("· click a pair to enlarge it"));
    groups[0].parentNode.insertBefore(bar, groups[0]);
  }
  document.querySelectorAll("figure.pair").forEach(function (f) {
    f.classList.add("clickable");
    f.addEventListener("click", function () { f.classList.toggle("big"); });
  });
  window.addEventListener("load", function () {
    var ok = 0;
    document.querySelectorAll("img.thumb").forEach(function (im) { if (im.naturalWidth > 0) ok += 1; });
    body.setAttribute("data-loaded", String(ok));
  });
})();
"""

# default-src 'none': no request to any other origin (fonts, scripts, frames, fetch)
_CSP = ("default-src 'none'; img-src 'self' file:; style-src 'unsafe-inline'; script-src 'unsafe-inline'; "
        "base-uri 'none'; form-action 'none'")


def _image(src: str | None, label: str) -> str:
    if src is None:
        return f'<div class="missing">{_E(label)}<br>(image unreadable)</div>'
    return f'<img class="thumb" src="{_E(src)}" alt="{_E(label)}">'


def _inliers_text(inliers: int | None) -> str:
    return "not verified" if inliers is None else f"{inliers} inliers"


class _Page:
    """The names and thumbnails a rendering needs, by run (``"query"``/``"map"``) and index."""

    def __init__(self, query_names, map_names, thumbnails: Mapping[tuple[str, int], str | None]):
        self.names = {"query": list(query_names), "map": list(map_names)}
        self.thumbnails = thumbnails

    def label(self, run: str, index: int) -> str:
        return f"{index}: {self.names[run][index]}"

    def image(self, run: str, index: int) -> str:
        return _image(self.thumbnails.get((run, index)), self.label(run, index))


def _pair_html(pair: Pair, kind: str, tag: str, page: _Page) -> str:
    q, m = page.label("query", pair.query), page.label("map", pair.match)
    lines = [f'<span class="tag">{_E(tag)}</span> posterior <b>{_fmt(pair.posterior)}</b> · '
             f"{_E(_inliers_text(pair.inliers))}",
             f"query {_E(q)}", f"{'true match' if kind == 'miss' else 'match'} {_E(m)}"]
    if kind == "miss":
        lines.append("detected: nothing" if pair.best < 0 else f"best guess: {_E(page.label('map', pair.best))}")
    return (f'<figure class="pair {kind}" data-kind="{kind}" data-query="{pair.query}" data-match="{pair.match}">'
            f'<div class="imgs">{page.image("query", pair.query)}{page.image("map", pair.match)}</div>'
            f"<figcaption>{'<br>'.join(lines)}</figcaption></figure>")


def _pairs_section(kind: str, title: str, pairs: Sequence[Pair], total: int, note: str, tag: str,
                   page: _Page) -> str:
    body = "".join(_pair_html(p, kind, tag, page) for p in pairs) or '<p class="muted">None.</p>'
    more = total - len(pairs)
    tail = f'<p class="more" data-more="{more}">… and {more} more.</p>' if more > 0 else ""
    return (f'<section class="pairs" data-kind="{kind}" data-title="{_E(title)}" data-total="{total}">'
            f"<h3>{_E(title)} ({total})</h3><p class=\"note\">{note}</p>"
            f'<div class="grid">{body}</div>{tail}</section>')


def _strip_html(strip: Strip, page: _Page) -> str:
    cells = [f'<figure class="q">{page.image("query", strip.query)}'
             f"<figcaption><b>query {_E(page.label('query', strip.query))}</b></figcaption></figure>"]
    for rank, (r, p, t) in enumerate(zip(strip.references, strip.posteriors, strip.true), 1):
        marks = ("✓ true" if t else "✗") + (" · detected" if r == strip.detection else "")
        cells.append(f'<figure class="{"true" if t else "false"}" data-true="{int(t)}">{page.image("map", r)}'
                     f"<figcaption>#{rank} {_E(page.label('map', r))}<br>p {_fmt(p)} · {marks}</figcaption>"
                     "</figure>")
    verdict = "correct" if strip.correct else "wrong"
    return (f'<div class="strip {"right" if strip.correct else "wrong"}" data-query="{strip.query}" '
            f'title="detection {verdict}">{"".join(cells)}</div>')


def render_report(metrics: Mapping[str, Any], gallery: Gallery, *, query_names: Sequence[str],
                  map_names: Sequence[str], thumbnails: Mapping[tuple[str, int], str | None],
                  figures: Mapping[str, str]) -> str:
    """The report page as HTML text (the images already written).

    Parameters
    ----------
    metrics : mapping
        The content of ``metrics.json`` (``dataset``, ``kind``, ``method``, ``threshold`` ...).
    gallery : Gallery
    query_names, map_names : sequence of str
        File names of the query and map images, by index (the same list twice for a sequence).
    thumbnails : mapping of (run, index) to str or None
        Relative ``src`` of each image the gallery shows, ``run`` in ``{"query", "map"}``;
        None (or absent): the image could not be read.
    figures : mapping of str to str
        Relative ``src`` of the ``"pr_curve"`` and ``"matrix"`` PNGs.

    Returns
    -------
    str
        A complete HTML5 document; every string from the data is escaped.
    """
    page = _Page(query_names, map_names, thumbnails)
    kind = str(metrics.get("kind", ""))
    name = str(metrics.get("dataset", ""))
    threshold = metrics.get("threshold", float("nan"))
    tol = metrics.get("match_tolerance_frames", "?")
    columns, rows = figure_table(metrics)
    head = "".join(f'<th scope="col">{_E(c)}</th>' for c in columns)
    body = "".join(
        f'<tr><th scope="row">{_E(k)}</th>'
        + "".join(f'<td data-key="{_E(k)}" data-column="{_E(c)}" data-value="{_E(_data_value(v[c]))}">'
                  f"{_E(_fmt(v[c]))}</td>" if c in v else "<td></td>" for c in columns)
        + "</tr>" for k, v in rows)
    details = [("dataset", name), ("kind", kind), ("method", metrics.get("method", "")),
               ("models", metrics.get("models", "")), ("dataset path", metrics.get("dataset_path", "")),
               ("acceptance threshold", _fmt(threshold)), ("match tolerance", f"{tol} frames")]
    skipped = metrics.get("skipped_images") or []
    if skipped:
        details.append(("skipped images", ", ".join(f"{s.get('run')} {s.get('index')}: {s.get('image')}"
                                                    for s in skipped)))
    dl = "".join(f"<dt>{_E(str(k))}</dt><dd>{_E(str(v))}</dd>" for k, v in details)
    matrix_what = "posterior matrix" if kind == "sequence" else "score (posterior) matrix"
    verified_note = ("inlier counts are those of geometric verification (RANSAC); “not verified” when it did not "
                "run on that pair")
    g = gallery
    sections = [
        _pairs_section("tp", "True positives", g.true_positives, g.n_true_positives,
                       f"Accepted detections that are true matches (match tolerance {_E(str(tol))} frames), the "
                       f"{len(g.true_positives)} most probable of {g.n_true_positives}; {verified_note}.", "TP", page),
        _pairs_section("fp", "False positives", g.false_positives, g.n_false_positives,
                       f"Every accepted detection (smoothed posterior ≥ {_fmt(threshold)}, verification "
                       "passed when it ran) that is not a true match, most probable first.", "FP", page),
        _pairs_section("miss", "Missed revisits", g.missed, g.n_missed,
                       "Queries that have a true match but got no accepted detection; shown beside their "
                       "most probable true match, most probable first.", "MISSED", page),
    ]
    strips = ""
    if g.strips:
        strips = ('<section id="strips"><h2>Top-5 per query</h2><p class="note">A sample of queries '
                  "(evenly spaced, plus wrongly answered ones): the query, then its most probable "
                  "references; a green frame and ✓ mark a true match.</p>"
                  + "".join(_strip_html(s, page) for s in g.strips) + "</section>")
    nav = '<a href="#figures">Figures</a><a href="#gallery">Pairs</a>' + (
        '<a href="#strips">Top-5 per query</a>' if g.strips else "")
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{_CSP}">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>fabplace report: {_E(name)}</title>
<style>{_CSS}</style>
</head>
<body data-kind="{_E(kind)}">
<header><h1>fabplace report: {_E(name)}</h1><nav>{nav}</nav>
<dl class="run">{dl}</dl></header>
<section id="figures"><h2>Figures</h2>
<p class="note">The numbers of <code>metrics.json</code> (n/a: undefined, e.g. no detection).</p>
<table class="figures"><thead><tr><th scope="col">figure</th>{head}</tr></thead><tbody>{body}</tbody></table>
<div class="plots">
<figure><img src="{_E(figures['pr_curve'])}" alt="precision-recall curve" width="720" height="600">
<figcaption>Precision-recall.</figcaption></figure>
<figure><img src="{_E(figures['matrix'])}" alt="{matrix_what}" width="840" height="720">
<figcaption>The {matrix_what}: rows are queries, columns map places; cyan = ground truth, green / red =
correct / wrong detections.</figcaption></figure>
</div></section>
<section id="gallery"><h2>Image pairs</h2>
<p class="note">Each pair: the query on the left, a map image on the right; the posterior is the pair's
entry in the posterior matrix (unsmoothed, the new place left out).</p>
{"".join(sections)}
</section>
{strips}
<script>{_JS}</script>
</body>
</html>
"""


# ----------------------------------------------------------------------------- writing
class _Thumbnails:
    """Writes each image's JPEG thumbnail once into the files folder; the ``src`` relative to the page."""

    def __init__(self, folder: Path, side: int):
        self.folder, self.side = folder, side
        self.written: dict[tuple[str, int, str], str | None] = {}

    def src(self, prefix: str, index: int, path) -> str | None:
        import cv2

        from ..images import read_image

        key = (prefix, index, str(path))
        if key in self.written:
            return self.written[key]
        name = f"{prefix}{index:06d}.jpg"  # never the data's file name: no escaping, no collisions
        src = None
        try:
            img = read_image(path, max_side=self.side)
            bgr = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
            if not ok:
                raise ImageError(f"could not encode a thumbnail of {path}")
            with atomic_write(self.folder / name, "wb") as fh:
                fh.write(buf.tobytes())
            src = f"{FILES_DIR}/{name}"
        except ImageError as exc:  # e.g. a frame the run skipped: the page says so instead
            logger.warning("report: no thumbnail for %s (%s)", path, exc)
        self.written[key] = src
        return src


def write_html_report(evaluation: Evaluation, metrics: Mapping[str, Any], dataset, out_dir, *,
                      thumb_side: int = THUMB_SIDE, **gallery_options) -> Path:
    """Write ``out_dir/report.html`` and its images in ``out_dir/report_files/``.

    Parameters
    ----------
    evaluation : Evaluation
        The run, with its posterior matrix.
    metrics : mapping
        The content of ``metrics.json``.
    dataset : Dataset
        The images (``map_images``, ``query_images``) the evaluation indexes.
    out_dir : path-like
        Created if missing.
    thumb_side : int, default 160
        Longest side of the thumbnails, in pixels.
    **gallery_options
        Passed to :func:`select_gallery` (``n_true``, ``max_listed``, ``n_strips`` ...).

    Returns
    -------
    Path
        The page. It is written last, atomically, so it never refers to a missing file.

    Raises
    ------
    ValueError
        Without the posterior matrix, or images that do not match the evaluation.
    """
    from .plots import plot_posterior_matrix, plot_pr_curves, save_figure

    n_query, n_map = np.shape(evaluation.ground_truth)
    queries, maps = list(dataset.query_images), list(dataset.map_images)
    if (len(queries), len(maps)) != (n_query, n_map):
        raise ValueError(f"the dataset has {len(queries)} queries and {len(maps)} map images, the evaluation "
                         f"{n_query} and {n_map}")
    gallery = select_gallery(evaluation, **gallery_options)
    out = Path(out_dir)
    files = out / FILES_DIR
    files.mkdir(parents=True, exist_ok=True)
    name = str(metrics.get("dataset", dataset.name))
    save_figure(plot_pr_curves(evaluation.curves, title=f"{name}: precision-recall"), files / "pr_curve.png")
    save_figure(plot_posterior_matrix(evaluation.posterior, evaluation.ground_truth,
                                      detections=evaluation.plot_detections, correct=evaluation.correct,
                                      title=f"{name}: posterior (rows = queries)"),
                files / "matrix.png")
    thumbs = _Thumbnails(files, int(thumb_side))
    # a sequence's queries are its map frames: one thumbnail serves both roles
    q_prefix, m_prefix = ("f", "f") if evaluation.kind == "sequence" else ("q", "r")
    wanted: dict[tuple[str, int], str | None] = {}
    for p in gallery.true_positives + gallery.false_positives + gallery.missed:
        wanted[("query", p.query)] = thumbs.src(q_prefix, p.query, queries[p.query])
        wanted[("map", p.match)] = thumbs.src(m_prefix, p.match, maps[p.match])
    for s in gallery.strips:
        wanted[("query", s.query)] = thumbs.src(q_prefix, s.query, queries[s.query])
        for r in s.references:
            wanted[("map", r)] = thumbs.src(m_prefix, r, maps[r])
    text = render_report(metrics, gallery, query_names=[Path(p).name for p in queries],
                         map_names=[Path(p).name for p in maps], thumbnails=wanted,
                         figures={"pr_curve": f"{FILES_DIR}/pr_curve.png", "matrix": f"{FILES_DIR}/matrix.png"})
    page = atomic_write_text(out / REPORT_NAME, text)
    logger.debug("report of %s: %d thumbnails in %s", name, sum(v is not None for v in thumbs.written.values()),
                 os.fspath(files))
    return page
