"""``fabplace evaluate --report``: the page, its files, its numbers and its pairs, and a real browser on it.

Two real runs (module fixtures): corridor (traverses, geometric verification on, ``--no-plots``
so the report draws its own) and the bundled lip6-outdoor sample (a sequence, with
``--baseline`` and without verification). The page is parsed with :mod:`html.parser` and
checked against what the run wrote (``metrics.json``, ``detections.csv``) and the dataset's
ground truth. Debian's headless Chromium then loads it from disk and from a 127.0.0.1
server; the browser tests skip only where ``/usr/bin/chromium`` is absent outside CI.
"""
from __future__ import annotations

import csv
import http.server
import json
import os
import re
import subprocess
import threading
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import SHARED_DATA
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.cli import main
from fabplace.datasets import load_dataset
from fabplace.evaluation.html_report import (
    FILES_DIR,
    REPORT_NAME,
    THUMB_SIDE,
    Gallery,
    Pair,
    Strip,
    render_report,
    select_gallery,
    write_html_report,
)
from fabplace.evaluation.metrics import dilate_ground_truth
from fabplace.evaluation.runners import Evaluation

CORRIDOR = SHARED_DATA / "corridor"
DEMO = Path(__file__).resolve().parents[1] / "fabplace" / "data" / "demo"
CHROMIUM = Path("/usr/bin/chromium")
N_TRUE, MAX_LISTED = 12, 24  # the report's defaults


# ----------------------------------------------------------------------------- parsing
class _Page(HTMLParser):
    """Every start tag with its attributes, the text inside each <figure> and <script>."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict]] = []
        self.figures: list[tuple[dict, str]] = []
        self.strips: list[dict] = []
        self.scripts: list[str] = []
        self.styles: list[str] = []
        self.text: list[str] = []
        self._figure_depth = 0
        self._figure: list = []
        self._in = None

    def handle_starttag(self, tag, attrs):
        a = {k: (v or "") for k, v in attrs}
        self.tags.append((tag, a))
        if tag == "figure":
            self._figure_depth += 1
            if self._figure_depth == 1:
                self._figure = [a, []]
        if tag in ("script", "style"):
            self._in = (tag, [])

    def handle_endtag(self, tag):
        if tag == "figure":
            self._figure_depth -= 1
            if self._figure_depth == 0:
                self.figures.append((self._figure[0], " ".join(self._figure[1])))
        if tag in ("script", "style") and self._in:
            (self.scripts if tag == "script" else self.styles).append("".join(self._in[1]))
            self._in = None

    def handle_data(self, data):
        if self._in:
            self._in[1].append(data)
            return
        self.text.append(data)
        if self._figure_depth:
            self._figure[1].append(data)

    def all(self, tag, cls=None):
        return [a for t, a in self.tags if t == tag and (cls is None or cls in a.get("class", "").split())]

    def pairs(self, kind):
        return [(a, text) for a, text in self.figures if "pair" in a.get("class", "").split()
                and a.get("data-kind") == kind]


def parse(text: str) -> _Page:
    p = _Page()
    p.feed(text)
    p.close()
    return p


def _read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ----------------------------------------------------------------------------- real runs
def _evaluate(out: Path, dataset: Path, *extra: str) -> dict:
    rc = main(["evaluate", str(dataset), "--out", str(out), "--report", "-q", *extra])
    assert rc == 0
    page_text = (out / REPORT_NAME).read_text(encoding="utf-8")
    return {"out": out, "dataset": load_dataset(dataset), "html": page_text, "page": parse(page_text),
            "metrics": json.loads((out / "metrics.json").read_text()),
            "detections": _read_csv(out / "detections.csv")}


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    if not (CORRIDOR / "dataset.json").is_file():
        pytest.skip(f"shared dataset not found at {CORRIDOR}")
    # --no-plots: the report must draw its own figures (and keep the posterior matrix)
    return _evaluate(tmp_path_factory.mktemp("corridor") / "out", CORRIDOR, "--no-plots")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return _evaluate(tmp_path_factory.mktemp("demo") / "out", DEMO, "--baseline", "thumbnail",
                     "--no-geometric", "--window", "10")


@pytest.fixture(params=["corridor", "demo"])
def run(request):
    return request.getfixturevalue(request.param)


def _ground_truth(r) -> np.ndarray:
    """The ground truth the run scored against: traverses dilate by the tolerance, sequences do not."""
    ds, tol = r["dataset"], r["metrics"]["match_tolerance_frames"]
    gt = np.asarray(ds.ground_truth, dtype=bool)
    return dilate_ground_truth(gt, tol) if ds.kind == "traverses" and tol else gt


def _detected(row, kind) -> int:
    return int(row["best_frame"] if kind == "sequence" else row["detection"])


# ----------------------------------------------------------------------------- files and links
def test_every_image_is_a_small_local_file_under_report_files(run):
    out, page = run["out"], run["page"]
    imgs = page.all("img")
    assert imgs, "the page shows no image"
    files = (out / FILES_DIR).resolve()
    for a in imgs:
        src = a["src"]
        path = (out / src).resolve()
        assert path.parent == files and path.is_file(), src
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert img is not None, f"{src} is not a readable image"
        if "thumb" in a.get("class", "").split():
            assert src.endswith(".jpg") and max(img.shape[:2]) <= THUMB_SIDE, (src, img.shape)
    # both figures are there, whatever --no-plots said
    assert {Path(a["src"]).name for a in imgs} >= {"pr_curve.png", "matrix.png"}


def test_nothing_on_the_page_points_off_the_machine(run):
    page = run["page"]
    remote = re.compile(r"^\s*(?:[a-z][a-z0-9+.-]*:|//)", re.I)  # any scheme, or protocol-relative
    for tag, a in page.tags:
        for attr in ("src", "href", "srcset", "poster", "action", "data", "formaction"):
            if attr in a and not a[attr].startswith("#"):
                assert not remote.match(a[attr]), (tag, attr, a[attr])
        assert not (tag == "link" and "stylesheet" in a.get("rel", "")), "external stylesheet"
        assert not (tag == "script" and "src" in a), "external script"
    css = "".join(page.styles)
    assert "@import" not in css and "url(" not in css and "@font-face" not in css
    # and the page forbids the browser any other origin
    csp = [a["content"] for a in page.all("meta") if a.get("http-equiv", "").lower() == "content-security-policy"]
    assert csp and "default-src 'none'" in csp[0]


# ----------------------------------------------------------------------------- the numbers
def _numeric_leaves(section, skip=()):
    out = {}
    for k, v in section.items():
        if k in skip:
            continue
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[k] = v
        elif isinstance(v, dict):
            for kk, vv in v.items():
                if isinstance(vv, (int, float)) and not isinstance(vv, bool):
                    out[f"{k}.{kk}"] = vv
    return out


def test_figures_table_holds_the_numbers_of_metrics_json(run):
    m, page = run["metrics"], run["page"]
    cells = {(a["data-column"], a["data-key"]): a for a in page.all("td") if "data-key" in a}
    sections = {"run": m, "strict": m.get("strict"), "baseline": m.get("baseline")}
    skip = {"config", "platform", "descriptor", "extraction", "strict", "baseline", "skipped_images",
            "route_continuity", "adaptation"}
    expected = {("run", k): v for k, v in _numeric_leaves(m, skip).items()}
    for col in ("strict", "baseline"):
        if isinstance(sections[col], dict):
            expected.update({(col, k): v for k, v in _numeric_leaves(sections[col]).items()})
    # JSON writes NaN as null: those figures are missing from the leaves above, shown as n/a
    shown = {key: a for key, a in cells.items() if a["data-value"] != "nan"}
    assert set(shown) == set(expected)
    for key, a in shown.items():
        assert float(a["data-value"]) == expected[key], key
    assert run["dataset"].kind != "sequence" or ("strict", "accuracy") in cells
    if run["dataset"].kind == "sequence":
        assert ("baseline", "accuracy") in cells  # the demo ran --baseline


def test_gallery_counts_equal_those_of_the_detections(run):
    rows, page, kind = run["detections"], run["page"], run["dataset"].kind
    gt = _ground_truth(run)
    accepted = np.array([r["accepted"] == "True" for r in rows])
    correct = np.array([r["correct"] == "True" for r in rows])
    expected = {"tp": int((accepted & correct).sum()), "fp": int((accepted & ~correct).sum()),
                "miss": int((~accepted & gt.any(axis=1)).sum())}
    # the accepted column is the one metrics.json counted
    assert int(accepted.sum()) == run["metrics"]["n_accepted"]
    caps = {"tp": N_TRUE, "fp": MAX_LISTED, "miss": MAX_LISTED}
    sections = {a["data-kind"]: a for a in page.all("section", "pairs")}
    for k in caps:
        assert int(sections[k]["data-total"]) == expected[k], k
        assert len(page.pairs(k)) == min(expected[k], caps[k]), k
    # every "and M more" closes a capped list, with the rest of its count
    more = sorted(int(a["data-more"]) for a in page.all("p", "more"))
    assert more == sorted(expected[k] - caps[k] for k in caps if expected[k] > caps[k])
    # the false positives are the accepted wrong detections, as detections.csv lists them
    for a, _ in page.pairs("fp"):
        r = rows[int(a["data-query"])]
        assert r["accepted"] == "True" and r["correct"] == "False"
        assert int(a["data-match"]) == _detected(r, kind)
    for a, _ in page.pairs("tp"):
        r = rows[int(a["data-query"])]
        assert r["accepted"] == r["correct"] == "True" and int(a["data-match"]) == _detected(r, kind)
    for a, _ in page.pairs("miss"):
        q, j = int(a["data-query"]), int(a["data-match"])
        assert rows[q]["accepted"] == "False" and gt[q, j], (q, j)


def test_corridor_has_false_positives_to_count(corridor):
    # the count test above is only as good as its data: corridor's run has some
    assert len(corridor["page"].pairs("fp")) > 0 and len(corridor["page"].pairs("miss")) > 0


def test_each_pair_shows_the_inliers_of_its_detection(run):
    rows, kind = run["detections"], run["dataset"].kind
    for k in ("tp", "fp"):
        for a, text in run["page"].pairs(k):
            n = rows[int(a["data-query"])]["n_inliers"]
            assert (f"{n} inliers" if n != "" else "not verified") in text, text
    verified = any(r["n_inliers"] != "" for r in rows)
    assert verified == (kind == "traverses")  # corridor verifies, the demo ran --no-geometric


def test_traverse_strips_rank_the_references_and_mark_the_true_ones(corridor):
    page_text, rows = corridor["html"], corridor["detections"]
    gt = _ground_truth(corridor)
    strips = re.findall(r'<div class="strip (right|wrong)" data-query="(\d+)"[^>]*>(.*?)</div>', page_text, re.S)
    n = len(rows)
    wrong = [i for i, r in enumerate(rows) if r["correct"] == "False" and gt[i].any()]
    queries = [int(q) for _, q, _ in strips]
    assert queries == sorted(set(queries)) and {0, n - 1} <= set(queries)
    assert len(queries) <= 30 + 30 and len(set(queries) & set(wrong)) >= min(len(wrong), 30)
    for verdict, q, body in strips:
        q = int(q)
        assert (verdict == "right") == (rows[q]["correct"] == "True")
        refs = [int(r) for r in re.findall(r"#\d+ (\d+): ", body)]
        probs = [float(p) for p in re.findall(r"p ([0-9.]+) ·", body)]
        trues = [int(t) for t in re.findall(r'data-true="([01])"', body)]
        assert len(refs) == len(probs) == len(trues) == 5
        assert all(a >= b for a, b in zip(probs, probs[1:])), "not most probable first"
        assert trues == [int(gt[q, r]) for r in refs]
        det = int(rows[q]["detection"])
        assert body.count("· detected") == (det in refs)


# ----------------------------------------------------------------------------- renderer, unit level
def _tiny_gallery():
    return Gallery(true_positives=[Pair(1, 0, 0.99, 31, True, 0)], false_positives=[Pair(2, 0, 0.985, None, False, 0)],
                   n_false_positives=1, missed=[], n_missed=0, n_true_positives=1,
                   strips=[Strip(2, (0, 1), (0.6, 0.4), (False, True), 0, False)])


def test_names_from_the_data_are_escaped():
    evil = '<script>alert("x")</script>&.png'
    metrics = {"dataset": '<img src=x onerror=alert(1)>', "kind": "traverses", "method": "m", "threshold": 0.98,
               "accuracy": 0.5, "skipped_images": [{"run": "query", "index": 0, "image": evil}]}
    text = render_report(metrics, _tiny_gallery(), query_names=["q0.png", evil, evil], map_names=[evil, "r1.png"],
                         thumbnails={("query", 1): "report_files/q000001.jpg"},
                         figures={"pr_curve": "report_files/pr_curve.png", "matrix": "report_files/matrix.png"})
    page = parse(text)
    assert len(page.all("script")) == 1 and "alert" not in page.scripts[0]  # only the report's own
    assert not [a for a in page.all("img") if "onerror" in a]
    assert "<script>alert" not in text and "<img src=x" not in text
    words = " ".join(page.text)
    assert evil in words and '<img src=x onerror=alert(1)>' in words  # shown literally, as text
    # the unreadable images (no thumbnail) are said to be so, not dropped
    assert len(page.all("img", "thumb")) == 1 and "image unreadable" in words


def _synthetic_evaluation(rng, n, kind, geometric):
    gt = rng.random((n, n)) < 0.15
    post = rng.random((n, n))
    post /= post.sum(axis=1, keepdims=True)
    det = rng.integers(-1, n, n)
    correct = np.array([d >= 0 and gt[i, d] for i, d in enumerate(det)])
    accepted = (det >= 0) & (rng.random(n) < 0.6)
    inliers = rng.integers(0, 60, n)
    best = np.where(det >= 0, det, rng.integers(0, n, n))
    rows = []
    for i in range(n):
        n_in = int(inliers[i]) if geometric else ""
        if kind == "sequence":
            rows.append({"frame": i, "best_frame": int(det[i]), "accepted": bool(accepted[i]),
                         "correct": bool(correct[i]), "n_inliers": n_in if det[i] >= 0 else ""})
        else:
            rows.append({"query": i, "best_reference": int(best[i]), "detection": int(det[i]),
                         "accepted": bool(accepted[i]), "correct": bool(correct[i]), "n_inliers": n_in})
    ev = Evaluation(kind=kind, metrics={}, rows=[], detections=rows, skipped_images=[], curves={},
                    posterior=post, ground_truth=gt, plot_detections=det, correct=correct)
    return ev, post, gt, det, accepted, correct, best


@settings(max_examples=40)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 40), kind=st.sampled_from(["sequence", "traverses"]),
       geometric=st.booleans(), cap=st.integers(0, 6))
def test_select_gallery_matches_a_brute_force_reference(seed, n, kind, geometric, cap):
    rng = np.random.default_rng(seed)
    ev, post, gt, det, accepted, correct, best = _synthetic_evaluation(rng, n, kind, geometric)
    g = select_gallery(ev, n_true=cap, max_listed=cap, n_strips=3, max_wrong_strips=2, strip_length=3)
    tp, fp, miss = [], [], []
    for i in range(n):
        verified = det[i] if (kind == "sequence" or det[i] >= 0) else best[i]
        n_in = ev.detections[i]["n_inliers"]
        if accepted[i]:
            (tp if correct[i] else fp).append((i, int(det[i]), post[i, det[i]],
                                               n_in if n_in != "" and verified == det[i] else None))
        elif gt[i].any():
            cands = [j for j in range(n) if gt[i, j]]
            j = max(cands, key=lambda c: (post[i, c], -c))  # most probable, then the first listed
            miss.append((i, j, post[i, j], n_in if n_in != "" and verified == j else None))

    def order(pairs):
        return sorted(pairs, key=lambda p: (-p[2], p[0]))[:cap]

    def got(pairs):
        return [(p.query, p.match, p.posterior, p.inliers) for p in pairs]

    assert got(g.true_positives) == order(tp) and got(g.false_positives) == order(fp)
    assert got(g.missed) == order(miss)
    assert (g.n_true_positives, g.n_false_positives, g.n_missed) == (len(tp), len(fp), len(miss))
    if kind == "sequence":
        assert g.strips == []
    else:
        qs = [s.query for s in g.strips]
        wrong = [i for i in range(n) if not correct[i] and gt[i].any()]
        assert qs == sorted(set(qs)) and qs[0] == 0 and qs[-1] == n - 1
        assert len(qs) <= 3 + 2 and (not wrong or wrong[0] in qs)
        for s in g.strips:
            ranked = sorted(range(n), key=lambda j: (-post[s.query, j], j))[:3]
            assert list(s.references) == ranked
            assert list(s.true) == [bool(gt[s.query, j]) for j in ranked]


def test_the_report_refuses_a_run_without_its_posterior(tmp_path):
    ev, *_ = _synthetic_evaluation(np.random.default_rng(0), 4, "sequence", False)
    ev.posterior = None
    with pytest.raises(ValueError, match="posterior matrix"):
        select_gallery(ev)
    with pytest.raises(ValueError, match="n_true must be an int >= 0"):
        select_gallery(_synthetic_evaluation(np.random.default_rng(0), 4, "sequence", False)[0], n_true=-1)


def test_the_report_refuses_images_that_are_not_the_runs(tmp_path):
    ev, *_ = _synthetic_evaluation(np.random.default_rng(0), 4, "traverses", False)
    ds = load_dataset(DEMO)  # 48 frames, not 4
    with pytest.raises(ValueError, match="the dataset has 48 queries"):
        write_html_report(ev, {}, ds, tmp_path)
    assert not (tmp_path / REPORT_NAME).exists()


def test_report_does_not_go_with_hierarchical(tmp_path):
    with pytest.raises(SystemExit, match="--report .* --hierarchical"):
        main(["evaluate", str(DEMO), "--out", str(tmp_path / "o"), "--report", "--hierarchical", "-q"])


# ----------------------------------------------------------------------------- a real browser
def _chromium() -> str:
    if CHROMIUM.is_file():
        return str(CHROMIUM)
    if os.environ.get("CI"):
        pytest.fail(f"{CHROMIUM} is missing: CI must install Debian's chromium (apt-get install -y chromium)")
    pytest.skip(f"{CHROMIUM} not installed (Debian: apt-get install -y chromium); CI runs this test")


def _browse(tmp_path, url, *flags, timeout=90):
    """Headless Chromium on ``url``; nothing it does may reach beyond 127.0.0.1."""
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-default-apps", "--disable-extensions",
           # the browser's own background requests (updates, accounts) must not leave the machine either
           "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", *flags, url]
    proc = subprocess.run(cmd, capture_output=True, timeout=timeout, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def _expected_thumbs(page: _Page) -> int:
    return len(page.all("img", "thumb"))


def test_chromium_renders_the_report_from_disk(corridor, tmp_path):
    out, page = corridor["out"], corridor["page"]
    dom = _browse(tmp_path, (out / REPORT_NAME).resolve().as_uri(), "--dump-dom")
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', body.group(1)))
    n = _expected_thumbs(page)
    # every pair and strip thumbnail (2 per pair, 6 per strip) was decoded by the browser
    assert n == 2 * sum(len(page.pairs(k)) for k in ("tp", "fp", "miss")) + 6 * len(page.all("div", "strip"))
    assert attrs.get("data-js") == "ready" and attrs.get("data-thumbs") == str(n)
    assert attrs.get("data-loaded") == str(n), attrs
    assert 'class="toolbar"' in dom  # the filters exist only where the script ran
    shot = tmp_path / "shot.png"
    _browse(tmp_path, (out / REPORT_NAME).resolve().as_uri(), f"--screenshot={shot}", "--window-size=1280,2400")
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2400, 1280)
    assert img.std() > 20  # not a blank page


class _LoggingHandler(http.server.SimpleHTTPRequestHandler):
    requests: list = []

    def log_message(self, fmt, *args):  # keep the test output quiet; the log is the list
        pass

    def log_request(self, code="-", size="-"):
        type(self).requests.append((self.path, int(code) if str(code).isdigit() else code))


def test_chromium_requests_nothing_beyond_the_report_folder(corridor, tmp_path):
    out = corridor["out"]
    handler = type("Handler", (_LoggingHandler,), {"requests": []})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0),
                                             lambda *a, **k: handler(*a, directory=str(out), **k))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    netlog = tmp_path / "netlog.json"
    try:
        port = server.server_address[1]
        _browse(tmp_path, f"http://127.0.0.1:{port}/{REPORT_NAME}", "--dump-dom", f"--log-net-log={netlog}")
    finally:
        server.shutdown()
        server.server_close()
    paths = [p for p, _ in handler.requests if p != "/favicon.ico"]  # the browser's own guess
    assert f"/{REPORT_NAME}" in paths
    for p, code in handler.requests:
        assert p == "/favicon.ico" or (code == 200 and (p == f"/{REPORT_NAME}" or p.startswith(f"/{FILES_DIR}/"))), p
    assert len({p for p in paths if p.startswith(f"/{FILES_DIR}/")}) == len(
        {a["src"] for a in corridor["page"].all("img")})
    # the browser's own record: every request made for the page went to the 127.0.0.1 server
    text = netlog.read_text()
    try:
        log = json.loads(text)
    except json.JSONDecodeError:  # a log cut short at exit lacks its closing brackets
        log = json.loads(text.rstrip().rstrip(",") + "]}")
    start = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    jobs = [e["params"] for e in log["events"] if e["type"] == start and "url" in e.get("params", {})]
    for_page = [j for j in jobs if "127.0.0.1" in j.get("network_isolation_key", "")]
    assert for_page and all(j["url"].startswith(f"http://127.0.0.1:{port}/") for j in for_page), for_page


def test_report_cells_write_huge_numbers_in_scientific_notation():
    from fabplace.evaluation.html_report import _fmt

    assert _fmt(5.966e66) == "5.97e+66" and _fmt(1234.4) == "1234" and _fmt(0.12345) == "0.123"
    assert _fmt(float("inf")) == "∞" and _fmt(3) == "3"
