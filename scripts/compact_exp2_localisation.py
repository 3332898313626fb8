"""Experiment 2 (paper A, Figs 16-18): localisation in compact maps vs n_c.

For each dataset, descriptor (FS, HOG, gist) and distance (euclidean, cosine, correlation):
a spectral-clustering compact map of the map images for n_c = 10, 20, ..., 100, queries
localised coarse-to-fine (nearest representative, then nearest member image), against the
brute-force reference (n_c = N, every map image compared). Reports the place-match
accuracy, the cluster hit rate, the error in frames (position proxy), the time per query
(wall time and number of distance evaluations), and the same with the top-3 clusters.

    python scripts/compact_exp2_localisation.py --out scripts/results/compact [--quick]

Writes compact_exp2_localisation.{md,csv,png} (+ _time.png) in --out.
"""
from __future__ import annotations

import compact_common as cc  # noqa: I001  (sets the thread limits before numpy)

import numpy as np

from fabplace.evaluation.metrics import cluster_hit_rate, frame_error, top1_accuracy
from fabplace.hierarchical import HierarchicalLocalizer, brute_force_localize
from fabplace.progress import progress_bar

NAME = "compact_exp2_localisation"


def evaluate(p, Xm, Xq, metric, nc, cache, dn, *, method="spectral", timing=True):
    """One row: compact map with nc clusters built by ``method`` (nc = None: brute force)."""
    row = {"dataset": p.name, "descriptor": dn, "metric": metric, "N": p.n_map}
    if nc is None:
        r = brute_force_localize(Xq, Xm, metric)
        row.update(method="brute force", n_c=p.n_map, clustering_s=0.0)
        row["latency_us"] = cc.latency_us(lambda q: brute_force_localize(q, Xm, metric), Xq) if timing else np.nan
        err = frame_error(p.map_frames[r.map_index], p.strict_ground_truth, p.map_frames)
        row.update(accuracy=top1_accuracy(r.map_index, p.ground_truth),
                   accuracy_alt=top1_accuracy(r.map_index, p.alt_ground_truth),
                   cluster_hit=np.nan, median_err_frames=float(np.median(err)),
                   median_err_coarse_frames=np.nan, mean_n_eval=float(r.n_distance_evaluations.mean()),
                   accuracy_top3=top1_accuracy(r.map_index, p.ground_truth), cluster_hit_top3=np.nan,
                   mean_n_eval_top3=float(p.n_map))
        return row
    cm, sec = cc.cached_compact_map(Xm, nc, method=method, metric=metric, cache_dir=cache,
                                    tag=f"{p.short}_{dn}", positions=p.map_frames[:, None].astype(float))
    loc1, loc3 = HierarchicalLocalizer(cm, top_k=1), HierarchicalLocalizer(cm, top_k=3)
    r1, r3 = loc1.localize(Xq), loc3.localize(Xq)
    err = frame_error(p.map_frames[r1.map_index], p.strict_ground_truth, p.map_frames)
    err_c = frame_error(cm.cluster_positions[r1.clusters[:, 0], 0], p.strict_ground_truth, p.map_frames)
    row.update(method=method, n_c=nc, clustering_s=sec,
               latency_us=cc.latency_us(loc1.localize, Xq) if timing else np.nan,
               accuracy=top1_accuracy(r1.map_index, p.ground_truth),
               accuracy_alt=top1_accuracy(r1.map_index, p.alt_ground_truth),
               cluster_hit=cluster_hit_rate(r1.clusters, cm.labels, p.ground_truth),
               median_err_frames=float(np.median(err)),
               median_err_coarse_frames=float(np.median(err_c)),
               mean_n_eval=float(r1.n_distance_evaluations.mean()),
               accuracy_top3=top1_accuracy(r3.map_index, p.ground_truth),
               cluster_hit_top3=cluster_hit_rate(r3.clusters, cm.labels, p.ground_truth),
               mean_n_eval_top3=float(r3.n_distance_evaluations.mean()))
    return row


def main(argv=None):
    args = cc.common_args(__doc__.splitlines()[0], argv)
    sw = cc.Stopwatch(NAME)
    grid = (10, 50) if args.quick else cc.NC_GRID
    metrics = ("cosine",) if args.quick else cc.METRICS
    protos = [cc.load_protocol(n, args.data) for n in cc.DATASETS]
    rows, desc_ms = [], []
    for p in protos:
        D, ms = cc.protocol_descriptors(p, args.cache, jobs=args.jobs)
        desc_ms.append({"dataset": p.short, **{f"{d}_ms_per_image": ms[d] for d in cc.DESCRIPTOR_NAMES}})
        for dn in cc.DESCRIPTOR_NAMES:
            Xm, Xq = D[dn]
            for metric in metrics:
                rows.append(evaluate(p, Xm, Xq, metric, None, args.cache, dn))
                for nc in progress_bar(grid, desc=f"{p.short} {dn} {metric}"):
                    if nc < p.n_map:
                        rows.append(evaluate(p, Xm, Xq, metric, nc, args.cache, dn))
    cols = ["dataset", "descriptor", "metric", "method", "n_c", "N", "accuracy", "accuracy_alt",
            "cluster_hit", "median_err_frames", "median_err_coarse_frames", "mean_n_eval",
            "latency_us", "accuracy_top3", "cluster_hit_top3", "mean_n_eval_top3", "clustering_s"]

    # ---- summaries
    brute = [r for r in rows if r["method"] == "brute force"]
    keep = []
    for b in brute:
        sel = [r for r in rows if r["method"] == "spectral" and r["dataset"] == b["dataset"]
               and r["descriptor"] == b["descriptor"] and r["metric"] == b["metric"]]
        ok = [r for r in sel if r["accuracy"] >= 0.95 * b["accuracy"]]
        first = min(ok, key=lambda r: r["n_c"]) if ok else None
        keep.append({"dataset": cc.SHORT[b["dataset"]], "descriptor": b["descriptor"], "metric": b["metric"],
                     "brute_accuracy": b["accuracy"], "brute_n_eval": b["mean_n_eval"],
                     "brute_latency_us": b["latency_us"],
                     "best_compact_accuracy": max((r["accuracy"] for r in sel), default=np.nan),
                     "mean_compact_accuracy": float(np.mean([r["accuracy"] for r in sel])) if sel else np.nan,
                     "smallest_n_c_95pct": first["n_c"] if first else None,
                     "its_n_eval": first["mean_n_eval"] if first else None,
                     "its_latency_us": first["latency_us"] if first else None})
    best = []
    for p in protos:
        for label, sel_fn in (("brute force", lambda r: r["method"] == "brute force"),
                              ("compact, mean over n_c", lambda r: r["method"] == "spectral")):
            acc = {}
            for dn in cc.DESCRIPTOR_NAMES:
                for m in metrics:
                    s = [r["accuracy"] for r in rows if r["dataset"] == p.name and r["descriptor"] == dn
                         and r["metric"] == m and sel_fn(r)]
                    acc[(dn, m)] = float(np.mean(s)) if s else np.nan
            b = max(acc, key=lambda k: acc[k])
            per_desc = {dn: max(acc[(dn, m)] for m in metrics) for dn in cc.DESCRIPTOR_NAMES}
            best.append({"dataset": p.short, "setting": label, "best": f"{b[0]} {b[1]}",
                         "best_accuracy": acc[b], **{f"{dn}_best_metric_acc": per_desc[dn]
                                                     for dn in cc.DESCRIPTOR_NAMES}})
    notes = [
        "Compact maps: spectral clustering (`build_compact_map(method='spectral')`, kNN k = 10, "
        "sigma = median kNN distance) with the *same* distance for the affinity and for localising; "
        "representatives = member means. Localisation is coarse-to-fine "
        "(`HierarchicalLocalizer`): nearest representative (top-1 cluster; top-3 in the "
        "`*_top3` columns), then the nearest member image; the chosen image is scored with the "
        "place-match ground truth. `method = brute force` is the n_c = N reference.",
        "Paper A's own estimate is the coarse one (the chosen cluster's mean position); its "
        "analogue here is `median_err_coarse_frames` (distance in frames from the chosen "
        "cluster's mean frame index to the nearest listed match) and `cluster_hit` (the chosen "
        "cluster contains a true match, main ground truth = the best the fine step can do).",
        "`median_err_frames`: |chosen map frame - nearest listed (strict) match| in frames "
        "(position proxy; lip6 listed matches, corridor k, nordland the same frame).",
        "Time per query: `mean_n_eval` = descriptor distances computed (n_c + members of the "
        "searched cluster, N for brute force); `latency_us` = median wall time of one query "
        "(150 queries spread over the traverse, one at a time, NumPy/SciPy on one thread; "
        "excludes computing the query descriptor, whose time per image is in the table below). "
        "At these map sizes the wall time is dominated by per-call overhead (validation, "
        "representative distances, one small distance matrix per searched cluster; for cosine "
        "and correlation `pairwise_distances` also re-normalises the map rows on every call, "
        "which is why brute-force cosine costs ~4x brute-force Euclidean), so `mean_n_eval` is "
        "the cleaner cost measure.",
        "`smallest_n_c_95pct`: smallest n_c whose accuracy is >= 95% of brute force's.",
    ]
    md = [cc.header("Compact maps, experiment 2: localisation vs n_c (paper A Figs 16-18)",
                    protos, notes, quick=args.quick)]
    md += ["Main ground truth per dataset: " + "; ".join(f"{p.short}: {p.gt_label} (alt: {p.gt_alt_label})"
                                                       for p in protos), "",
           "## Descriptor computing time (ms per image, this machine, shared)", "",
           cc.table(desc_ms, list(desc_ms[0])), "",
           "## Best descriptor / distance per dataset (accuracy, main ground truth)", "",
           cc.table(best, list(best[0])), "",
           "## Compact vs brute force", "",
           cc.table(keep, list(keep[0])), "",
           "## All rows", "", cc.table(rows, cols), "",
           f"Plots: `{NAME}.png` (accuracy vs n_c; dashed = brute force), `{NAME}_time.png` "
           "(distance evaluations and wall time per query).", ""]
    cc.write_outputs(args.out, NAME, rows, "\n".join(md), cols)
    _plot(rows, protos, metrics, args.out)
    sw.done()


def _plot(rows, protos, metrics, out):
    plt = cc.plt()
    colours = {"euclidean": "tab:blue", "cosine": "tab:red", "correlation": "tab:green"}
    for fname, keys in ((f"{NAME}.png", ("accuracy",)), (f"{NAME}_time.png", ("mean_n_eval", "latency_us"))):
        nr = len(protos) * len(keys)
        fig, axes = plt.subplots(nr, 3, figsize=(12.5, 2.9 * nr), squeeze=False)
        for i, p in enumerate(protos):
            for k, key in enumerate(keys):
                for j, dn in enumerate(cc.DESCRIPTOR_NAMES):
                    ax = axes[i * len(keys) + k, j]
                    for m in metrics:
                        sel = [r for r in rows if r["dataset"] == p.name and r["descriptor"] == dn
                               and r["metric"] == m]
                        comp = [r for r in sel if r["method"] == "spectral"]
                        bf = [r for r in sel if r["method"] == "brute force"]
                        ax.plot([r["n_c"] for r in comp], [r[key] for r in comp], "-o", ms=3,
                                color=colours[m], label=m)
                        if key == "accuracy":
                            ax.plot([r["n_c"] for r in comp], [r["cluster_hit"] for r in comp], ":",
                                    color=colours[m], lw=1)
                        if bf:
                            ax.axhline(bf[0][key], ls="--", color=colours[m], lw=1)
                    ax.set_title(f"{p.short} {dn}: {key}" + (f" ({p.gt_label})" if key == "accuracy" else ""),
                                 fontsize=9)
                    ax.set_xlabel("n_c (dashed: brute force n_c = N; dotted: cluster hit)"
                                  if key == "accuracy" else "n_c (dashed: brute force)", fontsize=8)
                    if key == "latency_us":
                        ax.set_yscale("log")
                    ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        cc.save_plot(fig, out / fname)


if __name__ == "__main__":
    main()
