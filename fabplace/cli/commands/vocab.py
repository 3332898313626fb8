"""``fabplace vocab``: a visual vocabulary (encoder file)."""
from __future__ import annotations

import logging
import time

from ... import choices
from ..inputs import training_images
from ..options import NONNEG_INT, add_common, int_at_least

logger = logging.getLogger("fabplace.cli")

NAME = "vocab"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", False)]


def add_parser(sub) -> None:
    p = sub.add_parser("vocab", help="train a visual vocabulary (encoder file)",
                       description="k-means (SIFT) or k-majority in Hamming space (ORB) over descriptors.")
    p.add_argument("images", nargs="+", help="image files, folders or datasets")
    p.add_argument("--out", required=True, help="NAME.encoder.npz")
    p.add_argument("--frames", metavar="A:B", help="only images A..B-1 (sorted order)")
    p.add_argument("--extractor", choices=choices.EXTRACTORS, default="sift")
    p.add_argument("--keypoints", choices=choices.KEYPOINT_MODES, default="detect",
                   help="keypoints: detect (the detector), grid (dense grid, for small images) or auto "
                        "(grid when fewer than 50 are detected; default: detect)")
    p.add_argument("--n-words", type=int_at_least(2), default=1500)
    p.add_argument("--algorithm", choices=choices.VOCABULARY_ALGORITHMS, default="minibatch",
                   help="SIFT vocabularies: MiniBatchKMeans (default) or a k-means tree, much faster for "
                        "thousands of words (1M descriptors -> 10k words in about 4 min)")
    p.add_argument("--seed", type=NONNEG_INT, default=0)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...encoder import ObservationEncoder
    from ...features import make_extractor
    from ...images import read_image
    from ...progress import progress_bar
    from ...vocabulary import Vocabulary

    if args.algorithm == "hierarchical" and args.extractor == "orb":
        raise SystemExit("fabplace vocab: --algorithm hierarchical is for SIFT (float) descriptors; ORB "
                         "vocabularies use k-majority clustering in Hamming space")
    images = training_images(args.images, args.frames)
    ext = make_extractor(args.extractor, keypoints=args.keypoints)
    descs = [ext.extract(read_image(p)).descriptors for p in progress_bar(images, enabled=not args.quiet, desc="features")]
    t0 = time.perf_counter()
    vocab = Vocabulary(args.n_words, algorithm=args.algorithm, random_state=args.seed).fit(
        [d for d in descs if len(d)])
    path = ObservationEncoder(ext, vocab).save(args.out)
    print(f"{args.n_words}-word {ext.name} vocabulary from {len(images)} images in "
          f"{time.perf_counter() - t0:.1f} s; wrote {path}")
    return 0
