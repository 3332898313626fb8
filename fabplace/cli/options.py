"""Options several commands share, and what they resolve to (configuration, models).

Choices come from :mod:`fabplace.choices`, the one declaration of each registry's names.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from .. import choices
from .inputs import training_images

logger = logging.getLogger("fabplace.cli")

__all__ = ["int_at_least", "NONNEG_INT", "POS_INT", "add_common", "add_models", "add_config",
           "add_image_options", "add_compact_options", "image_config", "config_from_args", "models_from_args",
           "compact_inputs", "n_clusters_from_args"]


def int_at_least(low: int):
    """An argparse type: an integer >= ``low`` (argparse turns the error into a usage line)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


NONNEG_INT = int_at_least(0)
POS_INT = int_at_least(1)


def add_common(p):
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")


def add_models(p, *, train=True):
    p.add_argument("--models", metavar="DIR", help="folder with NAME.encoder.npz, NAME.tree.npz, NAME.train.npz "
                   "(default: the shipped vocab/)")
    p.add_argument("--models-name", default="default", metavar="NAME", help="file stem in --models (default: default; shipped: default, bow, orb)")
    if train:
        p.add_argument("--train", nargs="+", metavar="DIR", help="train vocabulary and tree on these image "
                       "folders / datasets first instead of using --models")
        p.add_argument("--train-frames", metavar="A:B", help="use only training images A..B-1 (sorted order)")
        p.add_argument("--extractor", choices=choices.EXTRACTORS, default="sift", help="features for --train")
        p.add_argument("--keypoints", choices=choices.KEYPOINT_MODES, default="detect",
                       help="keypoints for --train: detect, grid (dense, small images) or auto (grid "
                            "when fewer than 50 are detected)")
        p.add_argument("--n-words", type=int_at_least(2), default=1500, help="vocabulary size for --train")
        p.add_argument("--seed", type=NONNEG_INT, default=0, help="random seed for --train")
        p.add_argument("--observations", metavar="PRESET",
                       help="what an observation is made of: bow, colour, edge, gist, hog, fs or a "
                            "'+' combination such as bow+colour+edge (default: what --models encode)")
        p.add_argument("--binarization", choices=choices.BINARIZATION_MODES,
                       default="quantile_onehot", help="global descriptor -> bits (default: quantile_onehot)")
        p.add_argument("--train-groups", nargs="+", metavar="DIR",
                       help="keep the vocabulary of --models, fit the global-descriptor binarizers "
                            "and the Chow-Liu tree on these images")


def add_config(p):
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a configuration value, e.g. --set loop_closure.threshold=0.99 "
                        "(repeatable; see fabplace/config.py)")
    from ..config import SCHEMA  # light: the defaults and choices are declared there once

    p.add_argument("--window", type=NONNEG_INT, help="frames excluded from the hypotheses (default "
                   f"{SCHEMA['loop_closure']['window'].default})")
    p.add_argument("--new-place", choices=choices.NEW_PLACE_MODELS, help="new-place model")
    p.add_argument("--no-geometric", action="store_true", help="turn off geometric verification")
    p.add_argument("--sequence", type=NONNEG_INT, metavar="L",
                   help="sequence matching: score each frame by the best-aligned run of its last L "
                        "frames (causal, SeqSLAM-style; route data only). 0 = single images (default)")
    p.add_argument("--variant", choices=choices.VARIANTS,
                   help="FAB-MAP inference: fabmap1 (exact, default), fabmap2 (inverted index, same "
                        "posteriors for one-image places), lut (openFABMAP's integer look-up table, "
                        "log-likelihoods within V*1e-6), fbo (fast bail-out: approximate, faster on "
                        "revisits)")


def add_image_options(p, *, on_bad_image: str):
    """--on-bad-image and --max-side (run and evaluate)."""
    why = ("an online run keeps going past a bad frame" if on_bad_image == "skip" else
           "the ground truth indexes every frame, so skipping changes what is measured")
    p.add_argument("--on-bad-image", choices=choices.BAD_IMAGE_POLICIES, default=on_bad_image,
                   help="an unreadable or unusable image: error = stop, naming the file (exit 2); skip = "
                        "warn, naming it, keep its frame number, leave it out of the map and mark it "
                        f"'skipped' in detections.csv (default: {on_bad_image}: {why})")
    p.add_argument("--max-side", type=NONNEG_INT, metavar="PIXELS",
                   help="working resolution: shrink images whose longer side exceeds this (aspect kept, "
                        "area interpolation; huge JPEGs are decoded reduced) before any processing. "
                        "Default: the configuration's image.max_side (1600); 0 = never shrink")


def image_config(args, cfg: dict) -> dict:
    """The configuration with ``--max-side`` applied (``image.max_side``)."""
    if getattr(args, "max_side", None) is None:
        return cfg
    return {**cfg, "image": {**(cfg.get("image") or {}), "max_side": args.max_side}}


def add_compact_options(p, *, seed=True):
    p.add_argument("--descriptor", default="gist", choices=choices.DESCRIPTORS,
                   help="global descriptor (default: gist)")
    p.add_argument("--method", default="spectral", choices=choices.CLUSTER_METHODS,
                   help="clustering (default: spectral); downsample = keep every k-th image")
    p.add_argument("--n-clusters", type=POS_INT, help="clusters n_c (default: round(sqrt(N)) for N map images)")
    p.add_argument("--metric", default="euclidean", choices=choices.METRICS,
                   help="distance for clustering and localisation (default: euclidean)")
    if seed:  # `evaluate` already has --seed (for --train)
        p.add_argument("--seed", type=NONNEG_INT, default=0, help="random seed (default: 0)")


def config_from_args(args) -> dict:
    from ..config import resolve_config

    overrides = list(getattr(args, "set", None) or [])
    cfg = resolve_config(overrides)
    if getattr(args, "tolerance", None) is not None:
        cfg["evaluation"]["match_tolerance_frames"] = args.tolerance
    if getattr(args, "window", None) is not None:
        cfg["loop_closure"]["window"] = args.window
    if getattr(args, "no_geometric", False):
        cfg["loop_closure"]["geometric_verification"] = False
    if getattr(args, "new_place", None):
        cfg["fabmap"]["new_place"] = args.new_place
    if getattr(args, "variant", None):
        cfg["fabmap"]["variant"] = args.variant
    if getattr(args, "sequence", None) is not None:
        if args.sequence < 0:
            raise SystemExit(f"fabplace: --sequence must be >= 0 frames (0 = single images), got {args.sequence}")
        cfg["sequence"]["length"] = args.sequence
    return cfg


def models_from_args(args):
    from ..training import extend_models, load_models, train_models

    observations = getattr(args, "observations", None)
    binarization = getattr(args, "binarization", None) or "quantile_onehot"
    if getattr(args, "train", None):
        images = training_images(args.train, getattr(args, "train_frames", None), "--train-frames")
        logger.info("training models (%s) on %d images", observations or "bow", len(images))
        return train_models(images, observations=observations or "bow", binarization=binarization,
                            extractor=args.extractor,
                            extractor_params={"keypoints": getattr(args, "keypoints", "detect")},
                            n_words=args.n_words, random_state=args.seed, progress=not args.quiet)
    models = load_models(getattr(args, "models", None) or None, getattr(args, "models_name", "default"))
    if getattr(args, "train_groups", None):
        images = training_images(args.train_groups, getattr(args, "train_frames", None), "--train-frames")
        return extend_models(models, images, observations=observations or models.encoder.preset,
                             binarization=binarization, progress=not args.quiet)
    if observations and observations != models.encoder.preset:
        raise SystemExit(
            f"fabplace: the models in {models.source} encode {models.encoder.preset!r}, not "
            f"{observations!r}; --observations {observations} needs training images for its "
            "binarizers and Chow-Liu tree: add --train-groups DIR (keeps the vocabulary) or "
            "--train DIR, e.g. --train-groups ../shared/data/lip6-outdoor --train-frames 0:460"
        )
    return models


def compact_inputs(args):
    """Map (and query) images of ``args.dataset``: a dataset folder or a plain image folder."""
    from ..datasets import load_dataset
    from ..evaluation.compact_eval import localization_split

    root = Path(args.dataset)
    if (root / "dataset.json").exists():
        return localization_split(load_dataset(root), tolerance=getattr(args, "tolerance", None))
    return None


def n_clusters_from_args(args, n_map: int) -> int:
    if args.n_clusters is not None:
        return args.n_clusters
    from ..hierarchical import default_n_clusters

    return default_n_clusters(max(n_map, 1))  # round(sqrt(N)): coarse and fine step balanced
