"""Experiment 3 (paper A, Fig 20): compact (spectral) vs straightforward (downsampled) maps.

At equal n_c: the spectral compact map (n_c representatives, then the members of the nearest
cluster) against paper A's straightforward model (every floor(N / n_c)-th map image kept,
nearest neighbour among them). Also the downsampled map at *equal cost*: as many kept images
as the compact map's mean number of distance evaluations per query.

    python scripts/compact_exp3_vs_downsampled.py --out scripts/results/compact [--quick]

Writes compact_exp3_vs_downsampled.{md,csv,png} in --out.
"""
from __future__ import annotations

import compact_common as cc  # noqa: I001  (sets the thread limits before numpy)

import numpy as np

from fabplace.progress import progress_bar

from compact_exp2_localisation import evaluate

NAME = "compact_exp3_vs_downsampled"
PLOT_METRIC = "cosine"  # paper A's Fig 20 uses the cosine distance


def main(argv=None):
    args = cc.common_args(__doc__.splitlines()[0], argv)
    sw = cc.Stopwatch(NAME)
    grid = (10, 50) if args.quick else cc.NC_GRID
    metrics = ("cosine",) if args.quick else cc.METRICS
    protos = [cc.load_protocol(n, args.data) for n in cc.DATASETS]
    rows = []
    for p in protos:
        D, _ = cc.protocol_descriptors(p, args.cache, jobs=args.jobs)
        for dn in cc.DESCRIPTOR_NAMES:
            Xm, Xq = D[dn]
            for metric in metrics:
                b = evaluate(p, Xm, Xq, metric, None, args.cache, dn, timing=False)
                b["compared_at"] = "reference"
                rows.append(b)
                for nc in progress_bar(grid, desc=f"{p.short} {dn} {metric}"):
                    if nc >= p.n_map:
                        continue
                    s = evaluate(p, Xm, Xq, metric, nc, args.cache, dn, method="spectral", timing=False)
                    d = evaluate(p, Xm, Xq, metric, nc, args.cache, dn, method="downsample", timing=False)
                    s["compared_at"] = d["compared_at"] = "equal n_c"
                    nc_eq = int(min(p.n_map, round(s["mean_n_eval"])))
                    e = evaluate(p, Xm, Xq, metric, nc_eq, args.cache, dn, method="downsample", timing=False)
                    e["compared_at"] = f"equal cost as spectral n_c={nc}"
                    e["method"] = "downsample (equal cost)"
                    e["paired_n_c"] = s["paired_n_c"] = d["paired_n_c"] = nc
                    rows += [s, d, e]
    cols = ["dataset", "descriptor", "metric", "method", "compared_at", "paired_n_c", "n_c", "N",
            "accuracy", "accuracy_alt", "median_err_frames", "median_err_coarse_frames", "mean_n_eval",
            "accuracy_top3", "mean_n_eval_top3"]

    # ---- paired comparison
    pairs = []
    for p in protos:
        for dn in cc.DESCRIPTOR_NAMES:
            for m in metrics:
                sel = [r for r in rows if r["dataset"] == p.name and r["descriptor"] == dn and r["metric"] == m]
                by = {(r["method"], r.get("paired_n_c")): r for r in sel}
                ncs = sorted({r["paired_n_c"] for r in sel if r.get("paired_n_c")})
                s = np.array([by[("spectral", n)]["accuracy"] for n in ncs])
                d = np.array([by[("downsample", n)]["accuracy"] for n in ncs])
                e = np.array([by[("downsample (equal cost)", n)]["accuracy"] for n in ncs])
                pairs.append({"dataset": p.short, "descriptor": dn, "metric": m,
                              "spectral_mean_acc": float(s.mean()), "downsample_mean_acc": float(d.mean()),
                              "spectral_wins_equal_n_c": f"{int((s > d).sum())}/{len(ncs)}",
                              "ties": int((s == d).sum()),
                              "downsample_equal_cost_mean_acc": float(e.mean()),
                              "spectral_wins_equal_cost": f"{int((s > e).sum())}/{len(ncs)}",
                              "brute_acc": [r for r in sel if r["method"] == "brute force"][0]["accuracy"]})
    tot_s = sum(int(r["spectral_wins_equal_n_c"].split("/")[0]) for r in pairs)
    tot_n = sum(int(r["spectral_wins_equal_n_c"].split("/")[1]) for r in pairs)
    tot_e = sum(int(r["spectral_wins_equal_cost"].split("/")[0]) for r in pairs)
    notes = [
        "Downsample = `build_compact_map(method='downsample')`: images 0, s, 2s, ... with "
        "s = floor(N / n_c), exactly n_c singletons; a query costs n_c distances. The spectral "
        "compact map costs n_c + |C_a*| distances (its `mean_n_eval`), so at equal n_c it does "
        "more work; `downsample (equal cost)` keeps round(mean_n_eval) images instead, the "
        "comparison at equal distance evaluations.",
        "Spectral labels are shared with experiment 2 (same cache, same seed).",
        "For `downsample` the coarse estimate is the kept image itself, so "
        "`median_err_coarse_frames` equals the fine error.",
    ]
    md = [cc.header("Compact maps, experiment 3: clustering vs straightforward downsampling (paper A Fig 20)",
                    protos, notes, quick=args.quick)]
    md += [f"Overall: spectral more accurate than downsampling at equal n_c in {tot_s} of {tot_n} "
           f"(dataset, descriptor, metric, n_c) cases; at equal cost in {tot_e} of {tot_n}.", "",
           "## Paired summary (mean over n_c, main ground truth)", "",
           cc.table(pairs, list(pairs[0])), "",
           "## All rows", "", cc.table(rows, cols), "",
           f"Plot: `{NAME}.png` ({PLOT_METRIC} distance): accuracy vs n_c, spectral (solid), "
           "downsampled at equal n_c (dashed), downsampled at equal cost (dotted, plotted at the "
           "paired n_c), brute force (grey).", ""]
    cc.write_outputs(args.out, NAME, rows, "\n".join(md), cols)
    _plot(rows, protos, args.out, PLOT_METRIC if PLOT_METRIC in metrics else metrics[0])
    sw.done()


def _plot(rows, protos, out, metric):
    plt = cc.plt()
    fig, axes = plt.subplots(len(protos), 3, figsize=(12.5, 3.0 * len(protos)), squeeze=False)
    for i, p in enumerate(protos):
        for j, dn in enumerate(cc.DESCRIPTOR_NAMES):
            ax = axes[i, j]
            sel = [r for r in rows if r["dataset"] == p.name and r["descriptor"] == dn and r["metric"] == metric]
            for meth, style, label in (("spectral", "-o", "spectral"), ("downsample", "--s", "downsample"),
                                       ("downsample (equal cost)", ":^", "downsample, equal cost")):
                s = [r for r in sel if r["method"] == meth]
                ax.plot([r["paired_n_c"] for r in s], [r["accuracy"] for r in s], style, ms=3, label=label)
            bf = [r for r in sel if r["method"] == "brute force"]
            if bf:
                ax.axhline(bf[0]["accuracy"], color="grey", lw=1, label="brute force")
            ax.set_title(f"{p.short} {dn} ({metric}): accuracy, {p.gt_label}", fontsize=9)
            ax.set_xlabel("n_c")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    cc.save_plot(fig, out / f"{NAME}.png")


if __name__ == "__main__":
    main()
