"""The README's library example runs, and does what the README says it does.

The code block under "## As a library" in README.md is extracted and executed as it
stands, so the front page cannot show code that no longer works.
"""
from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_EXAMPLE_LINES = 12  # the front page promises a ~10-line example

# the demo sample: frames 24..47 revisit frames 0..23 (fabplace/data/demo/loops.csv), and
# its ground truth accepts a match within 3 frames (dataset.json match_tolerance_frames)
N_FIRST_PASS = 24
TOLERANCE = 3


def readme_example(text: str) -> str:
    """The first ```python block after the "## As a library" heading."""
    section = text.split("\n## As a library\n", 1)
    assert len(section) == 2, "README.md has no '## As a library' section"
    m = re.search(r"^```python\n(.*?)^```", section[1], re.S | re.M)
    assert m, "README.md's '## As a library' section has no ```python block"
    return m.group(1)


def test_readme_example_is_short():
    code = readme_example(README.read_text(encoding="utf-8"))
    lines = [ln for ln in code.splitlines() if ln.strip()]
    assert 3 <= len(lines) <= MAX_EXAMPLE_LINES, f"the README example has {len(lines)} lines"


def test_readme_example_runs_and_finds_the_revisits():
    code = readme_example(README.read_text(encoding="utf-8"))
    out = io.StringIO()
    namespace: dict = {"__name__": "readme_example"}
    with contextlib.redirect_stdout(out):
        exec(compile(code, f"{README}:As a library", "exec"), namespace)
    # "frame 25 (...) closes a loop with frame 2, p = 0.991"
    found = [(int(a), int(b), float(p)) for a, b, p in
             re.findall(r"frame (\d+) .*? frame (\d+), p = ([0-9.]+)", out.getvalue())]
    assert len(found) >= N_FIRST_PASS // 2, f"only {len(found)} loop closures:\n{out.getvalue()}"
    for query, match, p in found:
        # a loop closure only on the second pass, pointing back at the same stretch of street
        assert query >= N_FIRST_PASS, (query, match)
        assert abs(match - (query - N_FIRST_PASS)) <= TOLERANCE, (query, match)
        assert p >= 0.98
    assert namespace["detector"].threshold == 0.98  # the default the README describes
