"""``fabplace train``: vocabulary, tree and training observations in one go."""
from __future__ import annotations

import logging
import time

from ... import choices
from ..inputs import training_images
from ..options import NONNEG_INT, add_common, int_at_least

logger = logging.getLogger("fabplace.cli")

NAME = "train"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", True)]


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="vocabulary + tree + training observations in one go",
                       description="Train the three model files `--models` expects.")
    p.add_argument("images", nargs="+", help="image files, folders or datasets")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--name", default="default", help="file stem (default: default)")
    p.add_argument("--observations", default="bow", metavar="PRESET",
                   help="observation preset, e.g. bow or bow+colour+edge (default: bow)")
    p.add_argument("--binarization", choices=choices.BINARIZATION_MODES,
                   default="quantile_onehot")
    p.add_argument("--frames", metavar="A:B", help="only images A..B-1 (sorted order)")
    p.add_argument("--extractor", choices=choices.EXTRACTORS, default="sift")
    p.add_argument("--keypoints", choices=choices.KEYPOINT_MODES, default="detect",
                   help="keypoints: detect (the detector), grid (dense grid, for small images) or auto "
                        "(grid when fewer than 50 are detected; default: detect)")
    p.add_argument("--n-words", type=int_at_least(2), default=1500)
    p.add_argument("--seed", type=NONNEG_INT, default=0)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...training import save_models, train_models

    images = training_images(args.images, args.frames)
    t0 = time.perf_counter()
    models = train_models(images, observations=args.observations, binarization=args.binarization,
                          extractor=args.extractor, extractor_params={"keypoints": args.keypoints},
                          n_words=args.n_words,
                          random_state=args.seed, progress=not args.quiet)
    paths = save_models(models, args.out, args.name, params={"observations": args.observations,
        "images": [str(p) for p in images], "extractor": args.extractor, "keypoints": args.keypoints, "n_words": args.n_words,
        "seed": args.seed})
    print(f"trained {args.n_words}-word {args.extractor} vocabulary and Chow-Liu tree on "
          f"{len(images)} images in {time.perf_counter() - t0:.1f} s")
    for p in paths:
        print(f"wrote {p}")
    return 0
