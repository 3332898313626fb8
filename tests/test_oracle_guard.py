"""The conftest guard that turns a skipped openFABMAP oracle test into a failure.

Each case runs pytest in a subprocess on a small synthetic test module, with a copy of this
directory's conftest.py, and reads the per-test outcomes from its JUnit XML report.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

MODULE = '''
import pytest

@pytest.mark.oracle
def test_oracle_skips_inside():
    pytest.skip("pretend the data are absent")

@pytest.mark.oracle("no-such-file.npy")
def test_oracle_missing_file():
    pass

@pytest.mark.oracle
def test_oracle_passes():
    assert 1 + 1 == 2

@pytest.mark.oracle
def test_oracle_fails():
    assert 1 + 1 == 3

@pytest.mark.oracle
@pytest.mark.xfail(reason="a known failure stays an xfail")
def test_oracle_xfail():
    assert False

def test_plain_skip():
    pytest.skip("not an oracle: a skip stays a skip")
'''


def _run(tmp_path: Path, allow: str | None) -> tuple[int, dict[str, str], str]:
    """Run the synthetic module; return (exit code, {test name: outcome}, output)."""
    shutil.copy(TESTS / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_synthetic.py").write_text(MODULE)
    env = {k: v for k, v in os.environ.items() if k != "FABPLACE_ALLOW_ORACLE_SKIP"}
    if allow is not None:
        env["FABPLACE_ALLOW_ORACLE_SKIP"] = allow
    # conftest imports helpers (and helpers imports naive) from this directory
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TESTS), env.get("PYTHONPATH")]))
    xml = tmp_path / "report.xml"
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
         "-W", "ignore::pytest.PytestUnknownMarkWarning", str(tmp_path / "test_synthetic.py")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    outcomes = {}
    for case in ET.parse(xml).getroot().iter("testcase"):
        kinds = [child.tag for child in case if child.tag in {"failure", "error", "skipped"}]
        # a setup failure is reported as <error>; an xfail as <skipped type="pytest.xfail">
        if kinds == ["skipped"] and case.find("skipped").get("type") == "pytest.xfail":
            kinds = ["xfail"]
        outcomes[case.get("name")] = kinds[0] if kinds else "passed"
    return proc.returncode, outcomes, proc.stdout + proc.stderr


@pytest.mark.parametrize("allow", [None, "0", ""])
def test_skipped_oracle_fails_the_run(tmp_path, allow):
    code, outcomes, out = _run(tmp_path, allow)
    assert code == 1, out
    assert outcomes == {
        "test_oracle_skips_inside": "failure",   # skipped in the call: a failure
        "test_oracle_missing_file": "error",     # skipped in setup: an error
        "test_oracle_passes": "passed",
        "test_oracle_fails": "failure",
        "test_oracle_xfail": "xfail",
        "test_plain_skip": "skipped",
    }, out
    assert out.count("oracle test skipped") >= 2, out
    assert "no-such-file.npy" in out and "FABPLACE_ALLOW_ORACLE_SKIP=1" in out, out


def test_opt_out_lets_oracles_skip(tmp_path):
    code, outcomes, out = _run(tmp_path, "1")
    assert outcomes == {
        "test_oracle_skips_inside": "skipped",
        "test_oracle_missing_file": "skipped",
        "test_oracle_passes": "passed",
        "test_oracle_fails": "failure",  # the opt-out allows skips, not failures
        "test_oracle_xfail": "xfail",
        "test_plain_skip": "skipped",
    }, out
    assert code == 1 and "oracle test skipped" not in out, out


def test_repository_oracles_are_marked():
    """The test files that read the vendored fixture mark their oracle tests."""
    readers = [p for p in sorted(TESTS.glob("test_*.py"))
               if p.name != Path(__file__).name
               and any(s in p.read_text() for s in ("OPENFABMAP_FIXTURE", "load_fixture"))]
    assert len(readers) >= 5, readers
    unmarked = [p.name for p in readers if "pytest.mark.oracle" not in p.read_text()]
    assert not unmarked, f"read the openFABMAP fixture without an oracle mark: {unmarked}"
