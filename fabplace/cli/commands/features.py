"""``fabplace features``: local features of images."""
from __future__ import annotations

import logging

import numpy as np

from ... import choices
from ..inputs import list_images
from ..options import add_common

logger = logging.getLogger("fabplace.cli")

NAME = "features"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", False)]


def add_parser(sub) -> None:
    p = sub.add_parser("features", help="extract local features from images",
                       description="Extract SIFT or ORB features; optionally save them.")
    p.add_argument("images", nargs="+", help="image files or folders")
    p.add_argument("--extractor", choices=choices.EXTRACTORS, default="sift")
    p.add_argument("--keypoints", choices=choices.KEYPOINT_MODES, default="detect",
                   help="where keypoints come from: detect (the detector), grid (a dense grid, for "
                        "small images) or auto (the grid when fewer than 50 are detected)")
    p.add_argument("--out", help="write features to this .npz")
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...features import make_extractor
    from ...images import read_image
    from ...io import save_npz
    from ...progress import progress_bar

    ext = make_extractor(args.extractor, keypoints=args.keypoints)
    images = list_images(args.images)
    counts, kps, descs = [], [], []
    for p in progress_bar(images, enabled=not args.quiet, desc="features"):
        f = ext.extract(read_image(p))
        counts.append(f.n)
        kps.append(f.keypoints)
        descs.append(f.descriptors)
    if args.out:
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        save_npz(args.out, "features", {
            "offsets": offsets,
            "keypoints": np.concatenate(kps) if kps else np.zeros((0, 4), np.float32),
            "descriptors": np.concatenate(descs) if descs else np.zeros((0, ext.descriptor_size), ext.descriptor_dtype),
        }, format_version=1, params={"extractor": ext.name, "extractor_params": ext.get_params(),
                                     "images": [str(p) for p in images]})
    print(f"{len(images)} images, {int(np.sum(counts))} {ext.name} features "
          f"(median {int(np.median(counts)) if counts else 0} per image, keypoints {args.keypoints})")
    if args.out:
        print(f"wrote {args.out}")
    return 0
