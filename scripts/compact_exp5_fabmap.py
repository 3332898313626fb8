"""Experiment 5: FAB-MAP on a compact map (fabplace's coupling of paper A with FAB-MAP).

Observations = the shipped words-only bundle (``load_models(name="bow")``, 1500 SIFT words).
Map = the protocol's map frames (lip6-outdoor 0..459; corridor reference), queries = the
protocol's queries. Clusters: spectral clustering of the map frames (on gist, cosine; also on
the BoW observations themselves, cosine, for comparison). Each cluster is one FAB-MAP place
(``build_cluster_fabmap``: its location model is updated with every member image);
``HierarchicalFabMap`` scores the clusters, then only the member images of the best (top-1 or
top-3) clusters. Reference: flat FAB-MAP over every map image. No geometric verification.

    python scripts/compact_exp5_fabmap.py --out scripts/results/compact [--quick]

Writes compact_exp5_fabmap.{md,csv,png} in --out.
"""
from __future__ import annotations

import compact_common as cc  # noqa: I001  (sets the thread limits before numpy)

import numpy as np

from fabplace.config import DEFAULT_CONFIG
from fabplace.evaluation.cached_stages import bow_observations
from fabplace.evaluation.metrics import cluster_hit_rate, frame_error
from fabplace.evaluation.protocol import build_fabmap, traverse_metrics
from fabplace.hierarchical import HierarchicalFabMap, build_cluster_fabmap
from fabplace.progress import progress_bar
from fabplace.training import load_models

NAME = "compact_exp5_fabmap"
NC = {"lip6-outdoor": (10, 23, 46, 92), "corridor": (5, 11, 22, 55)}
THRESHOLD = DEFAULT_CONFIG["loop_closure"]["threshold"]


def fabmap_kwargs(config):
    f = config["fabmap"]
    return dict(p_obs_given_exists=f["p_obs_given_exists"], p_obs_given_absent=f["p_obs_given_absent"],
                model=f["model"], new_place=f["new_place"], n_samples=f["n_samples"],
                smoothing=f["smoothing"], random_state=config.get("random_state", cc.SEED))


def scores(ll, p, smoothing):
    m = traverse_metrics(ll, p.ground_truth, smoothing=smoothing, threshold=THRESHOLD)
    a = traverse_metrics(ll, p.alt_ground_truth, smoothing=smoothing, threshold=THRESHOLD)
    return {"accuracy": m["accuracy"], "recall_at_100p": m["recall_at_100_precision"],
            "average_precision": m["average_precision"], "median_log10_conf": m["median_log10_confidence"],
            "accuracy_alt": a["accuracy"], "recall_at_100p_alt": a["recall_at_100_precision"],
            "best": m.best}


def main(argv=None):
    args = cc.common_args(__doc__.splitlines()[0], argv)
    sw = cc.Stopwatch(NAME)
    config = DEFAULT_CONFIG
    smoothing = config["fabmap"]["smoothing"]
    models = load_models(name="bow")
    names = ("corridor",) if args.quick else ("lip6-outdoor", "corridor")
    protos = [cc.load_protocol(n, args.data) for n in names]
    rows = []
    for p in protos:
        Zm = bow_observations(p.map_images, args.cache, tag=f"{p.short}_map", jobs=args.jobs)
        Zq = bow_observations(p.query_images, args.cache, tag=f"{p.short}_query", jobs=args.jobs)
        D, _ = cc.protocol_descriptors(p, args.cache, jobs=args.jobs)
        flat = build_fabmap(models.tree, config)
        flat.add(Zm, frame_ids=list(range(p.n_map)))
        ll = flat.compare(Zq)
        s = scores(ll, p, smoothing)
        err = frame_error(p.map_frames[s.pop("best")], p.strict_ground_truth, p.map_frames)
        rows.append({"dataset": p.name, "method": "flat FAB-MAP", "clusters_from": "", "n_c": p.n_map,
                     "top_k": "", "N": p.n_map, **s, "median_err_frames": float(np.median(err)),
                     "cluster_hit": np.nan, "mean_place_evals": float(p.n_map),
                     "latency_us": cc.latency_us(flat.compare, Zq)})
        grid = NC[p.name][:2] if args.quick else NC[p.name]
        for source in ("gist", "bow"):
            X = D["gist"][0] if source == "gist" else Zm.astype(np.float64)
            for nc in progress_bar(grid, desc=f"{p.short} {source}"):
                cm, sec = cc.cached_compact_map(X, nc, method="spectral", metric="cosine",
                                                cache_dir=args.cache, tag=f"{p.short}_{source}")
                cf = build_cluster_fabmap(models.tree, Zm, cm.labels, **fabmap_kwargs(config))
                for k in (1, 3):
                    hf = HierarchicalFabMap(cf, flat, cm.labels, top_k=k)
                    comp = hf.compare_hierarchical(Zq)
                    s = scores(comp.log_likelihood, p, smoothing)
                    best = s.pop("best")
                    err = frame_error(p.map_frames[best], p.strict_ground_truth, p.map_frames)
                    rows.append({"dataset": p.name, "method": "hierarchical FAB-MAP",
                                 "clusters_from": f"spectral on {source} (cosine)", "n_c": cm.n_clusters,
                                 "top_k": k, "N": p.n_map, **s, "median_err_frames": float(np.median(err)),
                                 "cluster_hit": cluster_hit_rate(comp.clusters, cm.labels, p.ground_truth),
                                 "mean_place_evals": float(comp.n_place_evaluations.mean()),
                                 "latency_us": cc.latency_us(hf.compare_hierarchical, Zq),
                                 "clustering_s": sec})
    cols = ["dataset", "method", "clusters_from", "n_c", "top_k", "N", "accuracy", "recall_at_100p",
            "average_precision", "accuracy_alt", "recall_at_100p_alt", "median_log10_conf",
            "median_err_frames", "cluster_hit", "mean_place_evals", "latency_us", "clustering_s"]
    notes = [
        "FAB-MAP settings: fabplace DEFAULT_CONFIG (FAB-MAP 1.0, Chow-Liu model, p(z|e) = 0.39, "
        "p(z|~e) = 0.005, mean-field new place, smoothing 0.99). The shipped bow bundle was "
        "trained on lip6 frames 0-459 (= this map; never the query frames); for corridor it is "
        "an unseen-domain vocabulary.",
        "This is localisation against a fixed map (every query compared with the whole map, no "
        "insertion, no temporal window, no geometric verification), so the numbers are not the "
        "online loop-closure figures of the project README.",
        "Scores as `fabplace.evaluation.protocol.traverse_metrics`: `accuracy` = the most "
        "probable place is a true match; the precision-recall ranking uses each query's "
        "best-place log-odds (monotone in its posterior, no ties at p = 1.0); every query has a "
        "true match, so precision only drops for confidently wrong answers. `_alt` = the "
        "alternative ground truth (lip6 strict +-0, corridor strict k<->k).",
        "Hierarchical: coarse = likelihood of the query under each cluster place (location model "
        "p(e|L) updated with all members), fine = exact FAB-MAP likelihood of the members of the "
        "top-k clusters; places outside them get -inf. `mean_place_evals` = n_c + members "
        "searched (flat = N); `latency_us` = median wall time of one query (150 queries, one "
        "thread). `cluster_hit` = a searched cluster contains a true match. "
        "`median_log10_conf` = median of log10 P(best true place) / P(best wrong hypothesis, new "
        "place included); -inf when for over half of the queries no true place was evaluated "
        "(outside the searched clusters).",
        "Clusters from gist: paper A found spectral clustering on gist gives the most compact "
        "clusters, and gist (a whole-image descriptor) groups views of one stretch of road; "
        "clustering the BoW bits themselves is the alternative that needs no second descriptor "
        "(cosine on binary vectors = shared words / sqrt(|a||b|)). Both are reported. n_c for "
        "lip6: 10, 23, 46, 92 (~46, 20, 10, 5 images per cluster); corridor: 5, 11, 22, 55.",
    ]
    md = [cc.header("Compact maps, experiment 5: hierarchical FAB-MAP on a compact map", protos, notes,
                    quick=args.quick)]
    md += ["Main ground truth: " + "; ".join(f"{p.short}: {p.gt_label}" for p in protos), "",
           cc.table(rows, cols), "",
           f"Plot: `{NAME}.png`: accuracy and recall at 100% precision vs n_c (flat FAB-MAP dashed).", ""]
    cc.write_outputs(args.out, NAME, rows, "\n".join(md), cols)
    _plot(rows, protos, args.out)
    sw.done()


def _plot(rows, protos, out):
    plt = cc.plt()
    fig, axes = plt.subplots(len(protos), 3, figsize=(12.5, 3.1 * len(protos)), squeeze=False)
    for i, p in enumerate(protos):
        sel = [r for r in rows if r["dataset"] == p.name]
        flat = [r for r in sel if r["method"] == "flat FAB-MAP"][0]
        for j, (key, label) in enumerate((("accuracy", "top-1 accuracy"), ("recall_at_100p", "recall @ 100% P"),
                                          ("mean_place_evals", "place likelihoods per query"))):
            ax = axes[i, j]
            for src, c in (("gist", "tab:green"), ("bow", "tab:purple")):
                for k, st in ((1, "-o"), (3, ":s")):
                    s = [r for r in sel if r["clusters_from"].startswith(f"spectral on {src}") and r["top_k"] == k]
                    ax.plot([r["n_c"] for r in s], [r[key] for r in s], st, color=c, ms=3,
                            label=f"clusters: {src}, top-{k}")
            ax.axhline(flat[key], ls="--", color="black", lw=1, label="flat FAB-MAP")
            ax.set_title(f"{p.short}: {label} ({p.gt_label})" if j < 2 else f"{p.short}: {label}", fontsize=9)
            ax.set_xlabel("n_c")
            ax.grid(alpha=0.3)
        axes[i, 0].legend(fontsize=7)
    cc.save_plot(fig, out / f"{NAME}.png")


if __name__ == "__main__":
    main()
