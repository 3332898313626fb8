"""Experiment 4 (paper A, Fig 19): choosing the right map among several environments.

Each environment is a spectral compact map (cosine, as paper A uses for this test). A query
picks the environment of its nearest representative over all maps
(``EnvironmentLocalizer``), then is localised coarse-to-fine inside it. Two settings:

- "4 maps": lip6 first half (frames 0-229), lip6 second half (230-459), corridor, nordland;
- "3 maps": lip6 (0-459), corridor, nordland.

Queries: every query of the three protocols. Every image is resized to one common size first
(grey, 64x32 = nordland's own size) so the descriptors of all environments are comparable.

    python scripts/compact_exp4_environment_selection.py --out scripts/results/compact [--quick]

Writes compact_exp4_environment_selection.{md,csv,png} in --out.
"""
from __future__ import annotations

import compact_common as cc  # noqa: I001  (sets the thread limits before numpy)

import numpy as np

from fabplace.compact import CompactMap
from fabplace.hierarchical import EnvironmentLocalizer, HierarchicalLocalizer
from fabplace.progress import progress_bar

NAME = "compact_exp4_environment_selection"
HALF = 230


def build_envs(protos, D, setting):
    """Environments: list of (name, dataset name, map columns of that dataset)."""
    envs = []
    for p in protos:
        if p.name == "lip6-outdoor" and setting == "4 maps":
            envs.append(("lip6 0-229", p.name, np.arange(0, HALF)))
            envs.append(("lip6 230-459", p.name, np.arange(HALF, p.n_map)))
        else:
            envs.append((p.short, p.name, np.arange(p.n_map)))
    return envs


def true_envs(p, envs):
    """Per query of protocol p: boolean (n_q, n_env) of acceptable environments.

    An environment is acceptable when it holds a listed (strict) match of the query; for lip6
    split in two halves, a query whose listed matches straddle frame 229/230 accepts both.
    """
    ok = np.zeros((p.n_query, len(envs)), dtype=bool)
    for e, (_, ds, cols) in enumerate(envs):
        if ds == p.name:
            ok[:, e] = p.alt_ground_truth[:, cols].any(axis=1) if p.name == "lip6-outdoor" else True
    return ok


def main(argv=None):
    def extra(ap):
        ap.add_argument("--metrics", nargs="+", default=["cosine"], choices=cc.METRICS)

    args = cc.common_args(__doc__.splitlines()[0], argv, extra)
    sw = cc.Stopwatch(NAME)
    grid = (10, 50) if args.quick else cc.NC_GRID
    protos = [cc.load_protocol(n, args.data) for n in cc.DATASETS]
    D, size_of = {}, {}
    for p in protos:
        # nordland is natively 64x32 (R = G = B): its native descriptors are the resized ones
        native = p.name == "nordland-64x32"
        size_of[p.name] = None if native else cc.COMMON_SIZE
        D[p.name], _ = cc.protocol_descriptors(p, args.cache, size=size_of[p.name], jobs=args.jobs)
    lengths = {(p.short, dn): D[p.name][dn][0].shape[1] for p in protos for dn in cc.DESCRIPTOR_NAMES}
    rows, detail = [], []
    for setting in ("4 maps", "3 maps"):
        envs = build_envs(protos, D, setting)
        for dn in cc.DESCRIPTOR_NAMES:
            Q = np.vstack([D[p.name][dn][1] for p in protos])
            src = np.concatenate([np.full(p.n_query, k) for k, p in enumerate(protos)])
            ok_env = np.vstack([true_envs(p, envs) for p in protos])
            for metric in args.metrics:
                for nc in progress_bar([*grid, None], desc=f"{setting} {dn} {metric}"):
                    maps = []
                    for name, ds, cols in envs:
                        p = next(q for q in protos if q.name == ds)
                        X = D[ds][dn][0][cols]
                        if nc is None:
                            maps.append(CompactMap.from_labels(X, np.arange(X.shape[0]), metric=metric))
                            continue
                        suffix = "" if size_of[ds] is None else "_%dx%d" % cc.COMMON_SIZE
                        tag = (name.replace(" ", "_") if name != p.short else p.short) + f"_{dn}{suffix}"
                        maps.append(cc.cached_compact_map(X, min(nc, X.shape[0] - 1), method="spectral",
                                                          metric=metric, cache_dir=args.cache, tag=tag)[0])
                    res = EnvironmentLocalizer(maps, top_k=1).localize(Q)
                    env = res.environment
                    sel_ok = ok_env[np.arange(Q.shape[0]), env]
                    loc_ok = np.zeros(Q.shape[0], dtype=bool)
                    known_ok = np.zeros(Q.shape[0], dtype=bool)
                    start = 0
                    for k, p in enumerate(protos):
                        qs = slice(start, start + p.n_query)
                        start += p.n_query
                        for i_local, i in enumerate(range(qs.start, qs.stop)):
                            name, ds, cols = envs[env[i]]
                            if ds == p.name:
                                loc_ok[i] = p.ground_truth[i_local, cols[res.result.map_index[i]]]
                        # the environment known: localise in the query's (first) true environment
                        first_true = np.argmax(ok_env[qs], axis=1)
                        for e in np.unique(first_true):
                            m = np.flatnonzero(first_true == e)
                            r = HierarchicalLocalizer(maps[e], top_k=1).localize(Q[qs][m])
                            cols = envs[e][2]
                            known_ok[qs.start + m] = p.ground_truth[m, cols[r.map_index]]
                    row = {"setting": setting, "descriptor": dn, "metric": metric,
                           "n_c_per_map": "N (all images)" if nc is None else nc,
                           "n_maps": len(envs), "reps_compared": int(sum(m.n_clusters for m in maps))}
                    per = []
                    for k, p in enumerate(protos):
                        s = src == k
                        row[f"select_{p.short}"] = float(sel_ok[s].mean())
                        row[f"loc_{p.short}"] = float(loc_ok[s].mean())
                        row[f"loc_known_env_{p.short}"] = float(known_ok[s].mean())
                        per.append(sel_ok[s].mean())
                    row["select_macro"] = float(np.mean(per))
                    row["select_micro"] = float(sel_ok.mean())
                    row["loc_macro"] = float(np.mean([row[f"loc_{p.short}"] for p in protos]))
                    row["loc_known_env_macro"] = float(np.mean([row[f"loc_known_env_{p.short}"] for p in protos]))
                    rows.append(row)
                    # confusion: where did each dataset's queries go?
                    for k, p in enumerate(protos):
                        s = src == k
                        counts = np.bincount(env[s], minlength=len(envs))
                        detail.append({"setting": setting, "descriptor": dn, "metric": metric,
                                       "n_c_per_map": row["n_c_per_map"], "queries_of": p.short,
                                       **{f"to {envs[e][0]}": int(counts[e]) for e in range(len(envs))}})
    cols = ["setting", "descriptor", "metric", "n_c_per_map", "n_maps", "reps_compared",
            *[f"select_{p.short}" for p in protos], "select_macro", "select_micro",
            *[f"loc_{p.short}" for p in protos], "loc_macro",
            *[f"loc_known_env_{p.short}" for p in protos], "loc_known_env_macro"]
    straddle = int((true_envs(protos[0], build_envs(protos, D, "4 maps")).sum(axis=1) > 1).sum())
    notes = [
        f"Common size: every lip6 and corridor image is converted to grey and resized to "
        f"{cc.COMMON_SIZE[0]}x{cc.COMMON_SIZE[1]} (w x h, cv2.INTER_AREA) before computing the "
        "descriptors (nordland is natively 64x32 grey, used as it is). With the preset "
        "parameters the descriptor *lengths* would agree at native sizes too (FS 16x8, HOG 8x8, "
        f"gist 32x2x2; here: {sorted(set(lengths.values()))}), but their *values* would not be "
        "comparable (FS magnitudes grow with the image width, gist's frequency bands are relative "
        "to the image size, colour vs grey), so a common size is used. This also changes the "
        "within-environment localisation numbers relative to experiment 2 (smaller images; "
        "lip6 and corridor aspect ratios are squeezed to 2:1).",
        "Environments: spectral compact maps (cosine affinity and localisation distance, kNN k = 10, "
        "seeded), each with the same n_c; `n_c_per_map = N` compares against every image of every "
        "map. Selection: e* = argmin_e min_a d(q, r_ea) (`EnvironmentLocalizer`).",
        f"True environment: corridor / nordland queries -> their own map. lip6 queries in the "
        f"4-map setting: the half (0-229 or 230-459) holding their listed (strict) matches; "
        f"{straddle} of the 599 lip6 queries have listed matches in both halves and accept either. "
        "Splitting one route in two makes the halves visually similar (same city, same camera): "
        "the lip6 half-vs-half choice is the hard part of this test, the cross-dataset choice is easy.",
        "`loc_*`: the query picked the right dataset and the chosen frame is a true match (main "
        "ground truth of that dataset, map columns of the chosen half mapped back to lip6 frames), "
        "so a lip6 query sent to the other half can still be correct if the match lies within "
        "+-10 frames across the boundary. `loc_known_env_*`: localisation in the (first) true "
        "environment, no selection: the upper bound.",
        "Query counts: lip6 599, corridor 111, nordland 842; `select_macro` averages the three "
        "datasets' rates, `select_micro` pools all 1552 queries.",
    ]
    md = [cc.header("Compact maps, experiment 4: environment selection among several maps (paper A Fig 19)",
                    protos, notes, quick=args.quick)]
    md += ["## Selection and localisation", "", cc.table(rows, cols), "",
           "## Where the queries went (counts per chosen environment)", "",
           cc.table(detail, list(dict.fromkeys(k for d in detail for k in d))), "",
           f"Plot: `{NAME}.png`: selection accuracy per query dataset (solid) and localisation "
           "after selection (dashed) vs n_c per map.", ""]
    cc.write_outputs(args.out, NAME, rows, "\n".join(md), cols)
    _plot(rows, protos, args.out, args.metrics[0])
    sw.done()


def _plot(rows, protos, out, metric):
    plt = cc.plt()
    colours = {"lip6": "tab:blue", "corridor": "tab:orange", "nordland": "tab:green", "macro": "black"}
    fig, axes = plt.subplots(2, 3, figsize=(12.5, 6.2), squeeze=False)
    for i, setting in enumerate(("4 maps", "3 maps")):
        for j, dn in enumerate(cc.DESCRIPTOR_NAMES):
            ax = axes[i, j]
            sel = [r for r in rows if r["setting"] == setting and r["descriptor"] == dn and r["metric"] == metric
                   and r["n_c_per_map"] != "N (all images)"]
            x = [r["n_c_per_map"] for r in sel]
            for k in [p.short for p in protos] + ["macro"]:
                ax.plot(x, [r[f"select_{k}"] for r in sel], "-o", ms=3, color=colours[k], label=f"select {k}")
                ax.plot(x, [r[f"loc_{k}"] for r in sel], "--", color=colours[k], lw=1)
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"{setting}, {dn} ({metric})", fontsize=9)
            ax.set_xlabel("n_c per map (dashed: localisation after selection)", fontsize=8)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    cc.save_plot(fig, out / f"{NAME}.png")


if __name__ == "__main__":
    main()
