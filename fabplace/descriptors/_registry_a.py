"""Registry entries of the paper-A global descriptors (merged into ``DESCRIPTORS``).

The lead merges ``DESCRIPTORS_A`` into :data:`fabplace.descriptors.DESCRIPTORS`.
"""
from __future__ import annotations

from .fourier import FourierSignature
from .hog import PanoramicHOG, PerspectiveHOG

__all__ = ["DESCRIPTORS_A"]

#: ``{name: class}``; each key equals the class's ``name`` attribute.
DESCRIPTORS_A = {
    "fs": FourierSignature,
    "hog": PanoramicHOG,
    "hog_perspective": PerspectiveHOG,
}
