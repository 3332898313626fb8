"""``fabplace evaluate``: accuracy and precision-recall on a dataset folder (flat or hierarchical)."""
from __future__ import annotations

import logging
from pathlib import Path

from ... import choices
from ..options import (
    NONNEG_INT,
    POS_INT,
    add_common,
    add_compact_options,
    add_config,
    add_image_options,
    add_models,
    compact_inputs,
    config_from_args,
    image_config,
    models_from_args,
    n_clusters_from_args,
)

logger = logging.getLogger("fabplace.cli")

NAME = "evaluate"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", True)]


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="accuracy / precision-recall on a dataset in layout v1",
                       description="Evaluate on a dataset folder (layout v1: dataset.json + images + "
                                   "ground truth). Sequences: online loop closure with a window; traverses: "
                                   "queries localised against the reference run.")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--tolerance", type=NONNEG_INT, help="match tolerance in frames (default: the dataset's)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--report", action="store_true",
                   help="also write OUT/report.html, a self-contained page (thumbnails in OUT/report_files/): "
                        "figures, PR curve, posterior matrix, true / false / missed pairs, top-5 strips")
    p.add_argument("--adapt", action="store_true",
                   help="fit the models to the map: keep the vocabulary, refit the global-descriptor "
                        "binarizers and the Chow-Liu tree on the reference run (never on the queries)")
    p.add_argument("--adapt-after", type=NONNEG_INT, metavar="N",
                   help="sequence datasets: score the first N frames with the models as given, then refit "
                        "the global-descriptor binarizers and the Chow-Liu tree on those N frames only and "
                        "go on with them, as `fabplace run --adapt-after N` (adaptation.after; 0 = off)")
    p.add_argument("--baseline", choices=choices.BASELINES,
                   help="also run a baseline in the same run and show it beside the method: "
                        "thumbnail = 16x12 grey thumbnail, nearest reference by correlation")
    p.add_argument("--hierarchical", action="store_true",
                   help="localise the queries in a compact map of global descriptors (coarse: nearest "
                        "cluster representative, fine: nearest image inside) against flat nearest neighbour; "
                        "options below")
    p.add_argument("--top-k-clusters", type=_top_k_clusters, default="auto",
                   help="with --hierarchical: clusters searched per query, an integer or auto (default): "
                        "every cluster whose representative is at most r times as far as the nearest one, "
                        "r calibrated on the map's own images for --miss-rate")
    p.add_argument("--miss-rate", type=_miss_rate, default=0.1,
                   help="with --hierarchical --top-k-clusters auto: target fraction of the map's own images "
                        "whose nearest other image lies in an unsearched cluster (default 0.1)")
    p.add_argument("--images", metavar="RECORDING",
                   help="sequence datasets: read the frames from a video file or a ROS 1 / ROS 2 / MCAP bag "
                        "instead of DATASET/images/ (loops.csv names them frame_000123, as `fabplace run` "
                        "does); they are written losslessly to OUT/frames/ first")
    p.add_argument("--topic", help="with --images BAG: the image topic (default: the only one)")
    p.add_argument("--every", type=POS_INT, default=1, metavar="N",
                   help="with --images: keep frames 0, N, 2N, ... (loops.csv rows naming other frames are dropped)")
    add_image_options(p, on_bad_image="error")
    add_compact_options(p, seed=False)
    add_models(p)
    add_config(p)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...datasets import load_dataset
    from ...evaluation.run import evaluate_dataset

    recording = getattr(args, "images", None)
    if not recording and (getattr(args, "topic", None) or getattr(args, "every", 1) != 1):
        raise SystemExit("fabplace evaluate: --topic and --every go with --images RECORDING (a video or bag)")
    if args.hierarchical and recording:
        raise SystemExit("fabplace evaluate: --hierarchical reads the dataset's image folders; --images "
                         "RECORDING is for the FAB-MAP protocol")
    if args.hierarchical:
        if args.report:
            raise SystemExit("fabplace evaluate: --report needs the FAB-MAP protocol; it does not go with "
                             "--hierarchical")
        return _cmd_evaluate_hierarchical(args)
    cfg = config_from_args(args)
    if getattr(args, "adapt_after", None) is not None:
        cfg["adaptation"]["after"] = int(args.adapt_after)
    if recording:
        from ..inputs import recording_dataset

        dataset = recording_dataset(args.dataset, recording, args.out, topic=args.topic, every=args.every,
                                    on_bad_image=args.on_bad_image)
    else:
        dataset = load_dataset(args.dataset)
    models = models_from_args(args)
    if int(cfg["adaptation"]["after"]):
        from ...evaluation.online_adapt import check_adapt_after

        if dataset.kind != "sequence":
            raise SystemExit(f"fabplace evaluate: --adapt-after refits the models on an online run's first "
                             f"frames; {dataset.name} is a traverses dataset: use --adapt (its reference run)")
        if args.adapt:
            raise SystemExit("fabplace evaluate: give --adapt (traverses) or --adapt-after N (sequences), not both")
        try:
            check_adapt_after(int(cfg["adaptation"]["after"]), models, cfg)
        except ValueError as exc:
            raise SystemExit(f"fabplace evaluate: --adapt-after: {exc}") from exc
    if args.adapt:
        from ...training import adapt_models

        if dataset.kind != "traverses":
            raise SystemExit("fabplace evaluate: --adapt needs a map side known before the queries (a "
                             f"traverses dataset's reference run); {dataset.name} is a single sequence")
        if cfg["fabmap"]["new_place"] == "sampled":
            raise SystemExit("fabplace evaluate: --adapt with --new-place sampled would sample the new place "
                             "from the map itself; use the mean-field new place")
        models = adapt_models(models, dataset.map_images, progress=not args.quiet, what="reference run")
    metrics = evaluate_dataset(dataset, models, image_config(args, cfg), args.out, progress=not args.quiet,
                               plots=not args.no_plots, baseline=args.baseline, on_bad_image=args.on_bad_image,
                               report=args.report)
    print((Path(args.out) / "metrics.md").read_text())
    print(f"models: {metrics.get('models', models.source)}")
    print(f"outputs in {args.out}: metrics.json, metrics.md, metrics.csv, detections.csv"
          + ("" if args.no_plots else ", pr_curve.png, posterior_matrix.png")
          + (", report.html (images in report_files/)" if args.report else ""))
    return 0










def _top_k_clusters(text: str):
    """argparse type of --top-k-clusters: "auto" or an integer >= 1."""
    return "auto" if text == "auto" else POS_INT(text)


def _miss_rate(text: str) -> float:
    """argparse type of --miss-rate: a number in (0, 1)."""
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {value}")
    return value


def _cmd_evaluate_hierarchical(args) -> int:
    from ...evaluation.compact_eval import compute_descriptors, evaluate_compact, plot_clusters
    from ...evaluation.report import markdown_table, write_csv, write_json
    from ...io import atomic_write

    split = compact_inputs(args)
    if split is None:
        raise SystemExit(f"fabplace evaluate --hierarchical: {args.dataset} is not a dataset folder (dataset.json)")
    X = compute_descriptors(split.map_images, args.descriptor, progress=not args.quiet)
    Q = compute_descriptors(split.query_images, args.descriptor, progress=not args.quiet)
    cm, m = evaluate_compact(split, X, Q, n_clusters=n_clusters_from_args(args, len(split.map_images)),
                             method=args.method, metric=args.metric, top_k=args.top_k_clusters,
                             miss_rate=args.miss_rate, random_state=args.seed)
    m["descriptor"] = args.descriptor
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cm.save(out / "compact_map.npz")
    write_json(out / "metrics.json", m)
    keys = ["accuracy", "accuracy_strict", "cluster_hit_rate", "clusters_searched_mean",
            "distance_evaluations_per_query", "ms_per_query"]
    rows = [{"localisation": "hierarchical", **{k: m[k] for k in keys}},
            {"localisation": "flat", "accuracy": m["flat_accuracy"], "accuracy_strict": m["flat_accuracy_strict"],
             "cluster_hit_rate": None, "clusters_searched_mean": None,
             "distance_evaluations_per_query": m["flat_distance_evaluations_per_query"],
             "ms_per_query": m["flat_ms_per_query"]}]
    write_csv(out / "metrics.csv", rows)
    md = (f"# Hierarchical localisation: {args.descriptor}, {args.method}, {cm.n_clusters} clusters, "
          f"{args.metric}, top {args.top_k_clusters}"
          + (f" (gap ratio {m['gap_ratio']:.3g}, miss rate {m['miss_rate']:g})" if m["gap_ratio"] else "")
          + f"\n\n{m['protocol']}; tolerance ±{m['tolerance']} frames. "
          "No metric positions: accuracy is place-match accuracy under the dataset's ground truth. "
          f"Hierarchical / flat: accuracy {m['accuracy_ratio']:.3f}, wall time {m['time_ratio']:.3f} "
          f"({m['timing']}).\n\n"
          + markdown_table(rows))
    with atomic_write(out / "metrics.md", "w") as fh:
        fh.write(md)
    plot_clusters(cm, out / "clusters.png")
    print(md, end="")
    print(f"outputs in {out}: metrics.json, metrics.md, metrics.csv, compact_map.npz, clusters.png")
    return 0
