"""pyproject's explicit package list names every package of the tree (a non-editable install
would silently leave a missing one out)."""
from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_is_listed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "fabplace").rglob("__init__.py")
             if "__pycache__" not in p.parts}
    assert found, "no packages found: the test is looking in the wrong place"
    missing = found - listed
    assert not missing, f"add to [tool.setuptools] packages in pyproject.toml: {sorted(missing)}"
    assert "fabplace.vocab" in listed  # the shipped models, installed from vocab/
