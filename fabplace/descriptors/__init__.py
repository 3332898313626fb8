"""Global appearance descriptors: one image in, one fixed-length float vector out.

Every descriptor is a small class with ``name``, ``compute(image) -> (D,) float64``,
``output_length(image_shape)`` and ``get_params()``; :data:`DESCRIPTORS` maps each name to
its class and :func:`make_descriptor` builds one by name. Modules: ``homomorphic`` (the
pre-treatment filter), ``fourier`` (Fourier signature), ``hog`` (panoramic and perspective
HOG), ``gist`` (LMgist, panoramic bands, Payá-style), ``colour`` (RGB+HSL histogram),
``edge_histogram`` (MPEG-7 EHD, local and slices), ``thumbnail`` (SeqSLAM's
patch-normalised thumbnail and the plain thumbnail baseline), ``distances`` (euclidean, cosine,
correlation).

Panoramic variants (``fs``, ``hog``, ``gist_panoramic``, ``gist_paya``, ``colour``,
``edge_slices``) are invariant to a circular shift of the image columns (a robot rotation).
"""
from __future__ import annotations

from .colour import ColourHistogram
from .distances import nearest, pairwise_distances
from .edge_histogram import EdgeHistogram, EdgeSliceHistogram
from .fourier import FourierSignature
from .gist import Gist, PanoramicGist, PayaGist
from .hog import PanoramicHOG, PerspectiveHOG
from .homomorphic import homomorphic_filter
from .thumbnail import Thumbnail

#: name -> descriptor class (``cls.name == name``; ``cls(**obj.get_params())`` rebuilds obj)
DESCRIPTORS = {
    "colour": ColourHistogram,        # RGB + HSL, 4 bins each (24)
    "edge": EdgeHistogram,            # MPEG-7 local EHD, 4x4 sub-images x 5 (80)
    "edge_slices": EdgeSliceHistogram,  # EHD over 4 full-width slices (20), pan invariant
    "gist": Gist,                     # LMgist 4x4 grid (512)
    "gist_panoramic": PanoramicGist,  # LMgist over 4 bands (128), rotation invariant
    "gist_paya": PayaGist,            # spatial Gabor, 2 levels x 8 x 4 bands (64)
    "hog": PanoramicHOG,              # 8 bands x 8 bins (64), wrap-around gradients
    "hog_perspective": PerspectiveHOG,  # cv2.HOGDescriptor on a 64x64 resize (1764)
    "fs": FourierSignature,           # |row DFT|, first 16 coefficients (rows x 16)
    "thumbnail": Thumbnail,           # SeqSLAM patch-normalised 64x32 grey thumbnail (2048)
}


def make_descriptor(name: str, **params):
    """Build a descriptor by name.

    Parameters
    ----------
    name : str
        A key of :data:`DESCRIPTORS`.
    **params
        Constructor parameters.

    Raises
    ------
    ValueError
        Unknown name.
    """
    try:
        cls = DESCRIPTORS[name]
    except KeyError:
        raise ValueError(f"unknown descriptor {name!r}; choose from {sorted(DESCRIPTORS)}") from None
    return cls(**params)


__all__ = [
    "DESCRIPTORS", "make_descriptor", "ColourHistogram", "EdgeHistogram", "EdgeSliceHistogram",
    "FourierSignature", "Gist", "PanoramicGist", "PayaGist", "PanoramicHOG", "PerspectiveHOG",
    "homomorphic_filter", "Thumbnail", "pairwise_distances", "nearest",
]
