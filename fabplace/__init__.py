"""fabplace: probabilistic visual place recognition and loop closure (FAB-MAP).

The public names below are imported lazily (on first attribute access) so that
``import fabplace`` stays cheap and does not load OpenCV or numba until needed.
"""
import importlib
import logging
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("fabplace")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

_EXPORTS = {
    "read_image": "images",
    "SiftExtractor": "features",
    "OrbExtractor": "features",
    "Features": "features",
    "make_extractor": "features",
    "Vocabulary": "vocabulary",
    "ObservationEncoder": "encoder",
    "Observation": "encoder",
    "ChowLiuTree": "chow_liu",
    "mutual_information": "chow_liu",
    "FabMap": "fabmap",
    "FabMap2": "fabmap2",
    "ShardedFabMap2": "sharded",
    "ShardError": "sharded",
    "open_container": "frame_sources",
    "FolderFrames": "frame_sources",
    "FabMapLUT": "fabmap_fast",
    "FabMapFBO": "fabmap_fast",
    "load_map": "maps",
    "make_map": "maps",
    "PlaceMap": "place_map",
    "DescriptorBinarizer": "binarize",
    "DescriptorGroup": "encoder",
    "make_descriptor": "descriptors",
    "DESCRIPTORS": "descriptors",
    "PlaceMatch": "posterior",
    "log_posterior": "posterior",
    "LoopClosureDetector": "loop_closure",
    "LoopClosureResult": "loop_closure",
    "verify_pair": "geometry",
    "SequenceMatcher": "sequence",
    "sequence_scores": "sequence",
    "contrast_normalize": "sequence",
    "route_continuity": "sequence",
    "Thumbnail": "descriptors",
    "DescriptorMap": "fusion",
    "fuse_descriptor_similarity": "fusion",
    "similarity_matrix": "fusion",
    "adapt_models": "training",
    "load_dataset": "datasets",
    "Dataset": "datasets",
    "load_models": "training",
    "train_models": "training",
    "save_models": "training",
    "Models": "training",
    "evaluate_dataset": "evaluation.run",
    "SpectralClustering": "clustering",
    "SelfOrganizingMap": "clustering",
    "CompactMap": "compact",
    "build_compact_map": "compact",
    "HierarchicalLocalizer": "hierarchical",
    "EnvironmentLocalizer": "hierarchical",
    "HierarchicalFabMap": "hierarchical",
    "build_cluster_fabmap": "hierarchical",
    "brute_force_localize": "hierarchical",
    "compare_sequence": "batch",
    "load_observation_matrix": "batch",
    "FabplaceError": "exceptions",
    "FormatError": "exceptions",
    "ImageError": "exceptions",
    "DatasetError": "exceptions",
    "NotFittedError": "exceptions",
    "ConfigError": "config",
    "resolve_config": "config",
    "validate_config": "config",
    "DEFAULT_CONFIG": "config",
    "VerificationStore": "verification_store",
    "compare_to_map": "batch",
    "verify_candidates": "geometry",
    "limit_threads": "threads",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name):
    if name in _EXPORTS:
        module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'fabplace' has no attribute {name!r}")


def __dir__():
    return __all__
