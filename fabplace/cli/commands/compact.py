"""``fabplace compact``: a compact two-layer map of a map's global descriptors."""
from __future__ import annotations

import logging
import time
from pathlib import Path

from ..inputs import list_images
from ..options import add_common, add_compact_options, compact_inputs, n_clusters_from_args

logger = logging.getLogger("fabplace.cli")

NAME = "compact"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", True)]


def add_parser(sub) -> None:
    p = sub.add_parser("compact", help="cluster a map's global descriptors into a compact two-layer map",
                       description="Build a compact map (paper A): global descriptors of the map images, "
                                   "clustered by spectral clustering, a SOM or plain downsampling; writes "
                                   "compact_map.npz, clusters.csv, clusters.png and summary.json. For a dataset "
                                   "folder the map is its reference traverse (or, for a sequence, the frames "
                                   "before the first revisit); any other folder is used whole.")
    p.add_argument("dataset", help="dataset folder (layout v1) or image folder")
    p.add_argument("--out", required=True, help="output folder")
    add_compact_options(p)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...compact import build_compact_map
    from ...evaluation.compact_eval import cluster_summary, compute_descriptors, plot_clusters
    from ...evaluation.report import write_csv, write_json

    split = compact_inputs(args)
    images = split.map_images if split is not None else list_images([args.dataset])
    t0 = time.perf_counter()
    X = compute_descriptors(images, args.descriptor, progress=not args.quiet)
    t_desc = time.perf_counter() - t0
    n_c = n_clusters_from_args(args, len(images))
    t0 = time.perf_counter()
    cm = build_compact_map(X, n_c, method=args.method, metric=args.metric, random_state=args.seed)
    t_build = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cm.save(out / "compact_map.npz")
    write_csv(out / "clusters.csv", [{"frame": i, "image": Path(p).name, "cluster": int(cm.labels[i])}
                                     for i, p in enumerate(images)])
    summary = {"descriptor": args.descriptor, "descriptor_seconds": t_desc, "build_seconds": t_build,
               **cluster_summary(cm)}
    if split is not None:
        summary["protocol"] = split.protocol
    write_json(out / "summary.json", summary)
    plot_clusters(cm, out / "clusters.png", title=f"{args.descriptor} / {args.method}: {cm.n_clusters} clusters "
                                                   f"of {cm.n_images} map images")
    print(f"{cm.n_images} map images -> {cm.n_clusters} clusters ({args.method}, {args.descriptor}, {args.metric}); "
          f"silhouette of descriptors {summary['silhouette_descriptors']:.3f}, of frame positions "
          f"{summary['silhouette_points']:.3f}")
    print(f"wrote compact_map.npz, clusters.csv, clusters.png, summary.json to {out}/")
    return 0
