"""Experiment 1 (paper A, Figs 6-15): quality of the clusters of a compact map.

For each dataset's map, each descriptor (FS, HOG, gist) and each clustering method
(spectral clustering, self-organising map), for n_c = 10, 20, ..., 100: the average moment
of inertia (of the descriptors, and of the "points" = frame index proxy), the average
silhouette of the points and of the descriptors, and the clustering time.

    python scripts/compact_exp1_clustering_quality.py --out scripts/results/compact [--quick]

Writes compact_exp1_clustering_quality.{md,csv,png} (+ _extra.png) in --out.
"""
from __future__ import annotations

import compact_common as cc  # noqa: I001  (sets the thread limits before numpy)

import numpy as np

from fabplace.clustering import moment_of_inertia, silhouette
from fabplace.progress import progress_bar

NAME = "compact_exp1_clustering_quality"
METHODS = ("spectral", "som")


def segments_per_cluster(labels: np.ndarray) -> float:
    """Mean number of maximal runs of consecutive map frames per cluster (1 = contiguous)."""
    runs = 1 + int(np.count_nonzero(labels[1:] != labels[:-1]))
    return runs / np.unique(labels).size


def main(argv=None):
    def extra(ap):
        ap.add_argument("--metric", default="cosine", choices=cc.METRICS,
                        help="distance of the spectral affinity and of the descriptor silhouette")

    args = cc.common_args(__doc__.splitlines()[0], argv, extra)
    sw = cc.Stopwatch(NAME)
    grid = (10, 50) if args.quick else cc.NC_GRID
    protos = [cc.load_protocol(n, args.data) for n in cc.DATASETS]
    rows = []
    for p in protos:
        D, _ = cc.protocol_descriptors(p, args.cache, jobs=args.jobs)
        pos = p.map_frames[:, None].astype(float)
        for dn in cc.DESCRIPTOR_NAMES:
            X = D[dn][0]
            for method in METHODS:
                metric = args.metric if method == "spectral" else "euclidean"
                for nc in progress_bar(grid, desc=f"{p.short} {dn} {method}"):
                    if nc >= p.n_map:
                        continue
                    cm, sec = cc.cached_compact_map(X, nc, method=method, metric=metric,
                                                    cache_dir=args.cache, tag=f"{p.short}_{dn}")
                    lab = cm.labels
                    rows.append({
                        "dataset": p.name, "descriptor": dn, "method": method,
                        "affinity_metric": metric if method == "spectral" else "euclidean (SOM)",
                        "n_c": nc, "n_c_effective": cm.n_clusters, "N": p.n_map,
                        "clustering_s": sec,
                        "inertia_points_frames": moment_of_inertia(pos, lab, squared=False),
                        "silhouette_points": silhouette(pos, lab, metric="euclidean"),
                        f"silhouette_desc_{args.metric}": silhouette(X, lab, metric=args.metric),
                        "silhouette_desc_euclidean": silhouette(X, lab, metric="euclidean"),
                        "inertia_desc": moment_of_inertia(X, lab, squared=False),
                        "segments_per_cluster": segments_per_cluster(lab),
                    })
    sil_d = f"silhouette_desc_{args.metric}"
    cols = ["dataset", "descriptor", "method", "n_c", "n_c_effective", "N", "clustering_s",
            "inertia_points_frames", "silhouette_points", sil_d, "silhouette_desc_euclidean",
            "inertia_desc", "segments_per_cluster", "affinity_metric"]

    # ---- summaries
    def mean_of(sel, key):
        v = [r[key] for r in sel if np.isfinite(r[key])]
        return float(np.mean(v)) if v else float("nan")

    summary = []
    for p in protos:
        for dn in cc.DESCRIPTOR_NAMES:
            for method in METHODS:
                sel = [r for r in rows if r["dataset"] == p.name and r["descriptor"] == dn
                       and r["method"] == method]
                if not sel:
                    continue
                summary.append({"dataset": p.short, "descriptor": dn, "method": method,
                                **{k: mean_of(sel, k) for k in (
                                    "inertia_points_frames", "silhouette_points", sil_d,
                                    "segments_per_cluster", "clustering_s")}})
    # spectral vs SOM, paired over (dataset, descriptor, n_c)
    wins = []
    for key, better in (("inertia_points_frames", "lower"), ("silhouette_points", "higher"),
                        (sil_d, "higher"), ("silhouette_desc_euclidean", "higher"),
                        ("clustering_s", "lower")):
        n = w = 0
        for r in rows:
            if r["method"] != "spectral":
                continue
            o = [s for s in rows if s["method"] == "som" and s["dataset"] == r["dataset"]
                 and s["descriptor"] == r["descriptor"] and s["n_c"] == r["n_c"]]
            if not o or not (np.isfinite(r[key]) and np.isfinite(o[0][key])):
                continue
            n += 1
            w += (r[key] < o[0][key]) if better == "lower" else (r[key] > o[0][key])
        wins.append({"measure": key, "better": better, "spectral_wins": w, "pairs": n,
                     "spectral_win_rate": w / n if n else float("nan")})
    # which descriptor clusters best (spectral), per dataset: mean rank over n_c
    best_desc = []
    for p in protos:
        for key, better in (("silhouette_points", "higher"), (sil_d, "higher"),
                            ("inertia_points_frames", "lower")):
            means = {dn: mean_of([r for r in rows if r["dataset"] == p.name and r["method"] == "spectral"
                                  and r["descriptor"] == dn], key) for dn in cc.DESCRIPTOR_NAMES}
            order = sorted(means, key=lambda d: means[d], reverse=(better == "higher"))
            best_desc.append({"dataset": p.short, "measure": key, "best": order[0],
                              **{f"mean_{d}": means[d] for d in cc.DESCRIPTOR_NAMES}})

    notes = [
        f"Spectral clustering: NJW on a kNN graph (k = 10), sigma = median kNN distance, "
        f"affinity distance = {args.metric}, k-means n_init = 10. SOM: 1 x n_c hexagonal grid, "
        "100 epochs, standardised descriptors, Euclidean (its empty neurons are dropped: "
        "`n_c_effective`).",
        "Inertia (ALGORITHMS.md section 17, `normalize='cluster'`) uses the *plain* (not squared) "
        "distance, the reading of paper A's text: mean over clusters of the mean distance of "
        "each member to the cluster mean. `inertia_points_frames` is in frames (position "
        "proxy); `inertia_desc` is in descriptor units and only comparable within one "
        "descriptor (FS magnitudes, L2-normalised HOG bands and gist energies differ in scale).",
        f"Silhouette of points: Euclidean on the frame index; silhouette of descriptors: "
        f"{args.metric} (the affinity metric) and Euclidean (the SOM's own). "
        "`segments_per_cluster`: mean number of runs of consecutive map frames per cluster "
        "(1 = every cluster is one contiguous stretch of the route).",
        "Corridor has N = 111 map images: n_c = 100 leaves clusters of ~1 image, so its "
        "right-hand side of the curves is degenerate (silhouettes of near-singletons are ~0).",
        "Clustering times are wall times on a shared 2-core machine (one thread per process).",
    ]
    md = [cc.header("Compact maps, experiment 1: clustering quality vs n_c (paper A Figs 6-15)",
                    protos, notes, quick=args.quick)]
    md += ["## Spectral vs SOM (paired over dataset x descriptor x n_c)", "",
           cc.table(wins, ["measure", "better", "spectral_wins", "pairs", "spectral_win_rate"]), "",
           "## Best descriptor for spectral clustering (mean over n_c)", "",
           cc.table(best_desc, ["dataset", "measure", "best", *[f"mean_{d}" for d in cc.DESCRIPTOR_NAMES]]), "",
           "## Means over n_c", "",
           cc.table(summary, ["dataset", "descriptor", "method", "inertia_points_frames",
                              "silhouette_points", sil_d, "segments_per_cluster", "clustering_s"]), "",
           "## All rows", "", cc.table(rows, cols), "",
           f"Plots: `{NAME}.png` (inertia and silhouette of points, silhouette of descriptors), "
           f"`{NAME}_extra.png` (descriptor inertia, Euclidean descriptor silhouette, clustering time).", ""]
    cc.write_outputs(args.out, NAME, rows, "\n".join(md), cols)
    _plot(rows, protos, args.out, sil_d)
    sw.done()


def _plot(rows, protos, out, sil_d):
    plt = cc.plt()
    colours = {"fs": "tab:blue", "hog": "tab:red", "gist": "tab:green"}
    styles = {"spectral": "-", "som": "--"}

    def grid_plot(measures, fname, logy=()):
        fig, axes = plt.subplots(len(measures), len(protos), figsize=(4.2 * len(protos), 3.0 * len(measures)),
                                 squeeze=False)
        for j, p in enumerate(protos):
            for i, (key, label) in enumerate(measures):
                ax = axes[i, j]
                for dn in cc.DESCRIPTOR_NAMES:
                    for m in METHODS:
                        sel = [r for r in rows if r["dataset"] == p.name and r["descriptor"] == dn
                               and r["method"] == m]
                        if sel:
                            ax.plot([r["n_c"] for r in sel], [r[key] for r in sel], styles[m],
                                    color=colours[dn], marker="o", ms=3, label=f"{dn} {m}")
                if key in logy:
                    ax.set_yscale("log")
                ax.set_title(f"{p.short}: {label}", fontsize=9)
                ax.set_xlabel("n_c")
                ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        fig.suptitle("frame index = position proxy (no metric positions)", fontsize=9)
        cc.save_plot(fig, out / fname)

    grid_plot([("inertia_points_frames", "inertia of points [frames]"),
               ("silhouette_points", "silhouette of points (frame idx)"),
               (sil_d, sil_d.replace("_", " "))], f"{NAME}.png")
    grid_plot([("inertia_desc", "inertia of descriptors"),
               ("silhouette_desc_euclidean", "silhouette desc euclidean"),
               ("clustering_s", "clustering time [s]")], f"{NAME}_extra.png",
              logy=("inertia_desc", "clustering_s"))


if __name__ == "__main__":
    main()
