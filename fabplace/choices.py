"""The names of fabplace's interchangeable parts, declared once (Base layer).

Each registry (the place-map variants of :mod:`fabplace.maps`, the extractors of
:mod:`fabplace.features`, the descriptors of :mod:`fabplace.descriptors`, ...) is keyed by
the names here, and the command line offers exactly these names as ``choices``. This module
imports nothing, so ``fabplace --help`` lists every choice without loading OpenCV, numba or
scikit-learn; ``tests/test_choices.py`` checks that each registry holds exactly its names.
"""
from __future__ import annotations

__all__ = [
    "VARIANTS", "NEW_PLACE_MODELS", "EXTRACTORS", "DESCRIPTORS", "BINARIZATION_MODES",
    "VOCABULARY_ALGORITHMS", "CLUSTER_METHODS", "METRICS", "BASELINES", "BAD_IMAGE_POLICIES",
    "CONTRAST_MODES", "KEYPOINT_MODES",
]

#: FAB-MAP inference variants (:func:`fabplace.maps.make_map`).
VARIANTS = ("fabmap1", "fabmap2", "lut", "fbo")
#: New-place models of a place map (``fabmap.new_place``).
NEW_PLACE_MODELS = ("mean_field", "sampled")
#: Local feature extractors (:data:`fabplace.features.EXTRACTORS`).
EXTRACTORS = ("sift", "orb")
#: Where local keypoints come from (:data:`fabplace.features.KEYPOINT_MODES`).
KEYPOINT_MODES = ("detect", "grid", "auto")
#: Whole-image descriptors (:data:`fabplace.descriptors.DESCRIPTORS`).
DESCRIPTORS = ("colour", "edge", "edge_slices", "gist", "gist_panoramic", "gist_paya", "hog",
               "hog_perspective", "fs", "thumbnail")
#: Global descriptor -> bits (:data:`fabplace.binarize.MODES`).
BINARIZATION_MODES = ("quantile_onehot", "median", "nonzero")
#: Vocabulary clustering (:class:`fabplace.vocabulary.Vocabulary` ``algorithm``).
VOCABULARY_ALGORITHMS = ("minibatch", "hierarchical")
#: Compact-map clusterings (:data:`fabplace.compact.METHODS`).
CLUSTER_METHODS = ("spectral", "som", "downsample")
#: Distances between global descriptors (:data:`fabplace.descriptors.distances.METRICS`).
METRICS = ("euclidean", "cosine", "correlation")
#: Baselines run beside the method (:data:`fabplace.evaluation.baseline.BASELINES`).
BASELINES = ("thumbnail",)
#: What to do with an unreadable or unusable image (:data:`fabplace.encoder.BAD_IMAGE_POLICIES`).
BAD_IMAGE_POLICIES = ("error", "skip")
#: How sequence matching uses its contrast window (:data:`fabplace.sequence.CONTRAST_MODES`).
CONTRAST_MODES = ("blend", "local")
