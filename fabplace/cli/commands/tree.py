"""``fabplace tree``: a Chow-Liu tree from encoded images or an observation matrix."""
from __future__ import annotations

import logging
import time

from ..inputs import frame_range, save_tree, training_images
from ..options import add_common

logger = logging.getLogger("fabplace.cli")

NAME = "tree"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", False), ("observations_out", "--observations-out", False)]


def add_parser(sub) -> None:
    p = sub.add_parser("tree", help="train a Chow-Liu tree from images (with an encoder) or an observation matrix",
                       description="Learn the Chow-Liu tree over the bits of encoded training images, or of "
                                   "a precomputed observation matrix (--observations).")
    p.add_argument("images", nargs="*", help="image files, folders or datasets")
    p.add_argument("--encoder", help="NAME.encoder.npz from `fabplace vocab` (with images)")
    p.add_argument("--observations", metavar="FILE",
                   help="training observation matrix instead of images: .npy (rows = images, columns = "
                        "words, > 0 = observed), fabplace .npz, or openFABMAP BOWImageDescs .yml")
    p.add_argument("--out", required=True, help="NAME.tree.npz, or .yml for openFABMAP's 4 x V ChowLiuTree")
    p.add_argument("--min-mi", type=float, help="drop tree edges with mutual information below this "
                   "(openFABMAP's lower bound, e.g. 0.0005; default: keep the full tree)")
    p.add_argument("--observations-out", help="also write the training observations (NAME.train.npz)")
    p.add_argument("--frames", metavar="A:B", help="only images A..B-1 (sorted order)")
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...chow_liu import ChowLiuTree
    from ...encoder import ObservationEncoder
    from ...io import save_observations

    if args.observations:
        if args.images or args.encoder:
            raise SystemExit("fabplace tree: give either --observations FILE or images with --encoder")
        from ...batch import load_observation_matrix

        X = load_observation_matrix(args.observations)
        images = []
        X = X[frame_range(args.frames, X.shape[0], "--frames")]
    else:
        if not args.images or not args.encoder:
            raise SystemExit("fabplace tree: needs training images and --encoder, or --observations FILE")
        encoder = ObservationEncoder.load(args.encoder)
        images = training_images(args.images, args.frames)
        X, _ = encoder.encode_many(images, progress=not args.quiet)
    if X.shape[0] < 2:
        raise SystemExit(f"fabplace tree: need at least 2 training observations, got {X.shape[0]}")
    t0 = time.perf_counter()
    tree = ChowLiuTree(info_threshold=args.min_mi or 0.0).fit(X)
    path = save_tree(tree, args.out)
    print(f"Chow-Liu tree over {X.shape[1]} bits from {X.shape[0]} images in "
          f"{time.perf_counter() - t0:.1f} s; wrote {path}")
    if args.observations_out:
        print(f"wrote {save_observations(args.observations_out, X, params={'images': [str(p) for p in images]})}")
    return 0
