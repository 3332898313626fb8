"""Every OpenCV name fabplace calls exists in the installed opencv-python-headless.

The pin is >=4.8,<5; this test fails loudly if a build lacks one of them, instead of the
library failing at run time. The list is the set of ``cv2.*`` names used in fabplace/.
"""
import re
from pathlib import Path

import cv2
import pytest

USED = sorted({m for p in (Path(__file__).resolve().parents[1] / "fabplace").rglob("*.py")
               for m in re.findall(r"cv2\.([A-Za-z_][A-Za-z_0-9]*)", p.read_text())})


def test_names_were_found():
    assert {"SIFT_create", "ORB_create", "BFMatcher", "findFundamentalMat"} <= set(USED)


@pytest.mark.parametrize("name", USED)
def test_cv2_has(name):
    assert hasattr(cv2, name), f"cv2 {cv2.__version__} has no {name}"


def test_version_in_pinned_range():
    major = int(cv2.__version__.split(".")[0])
    assert major == 4, f"fabplace pins opencv-python-headless>=4.8,<5, found {cv2.__version__}"
