"""Build the embedded demo sample (fabplace/data/demo) from ../shared/data/lip6-outdoor.

Every 3rd frame of frames 0-69 (first visit) and 460-529 (the revisit of the same
streets), 48 frames in all, with the loop ground truth restricted to them. Run once;
the output is committed.

    python scripts/make_demo_sample.py [--source ../shared/data/lip6-outdoor]
"""
import argparse
import csv
import json
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", default=str(ROOT.parent / "shared" / "data" / "lip6-outdoor"))
    ap.add_argument("--out", default=str(ROOT / "fabplace" / "data" / "demo"))
    ap.add_argument("--step", type=int, default=3)
    args = ap.parse_args()
    src, out = Path(args.source), Path(args.out)
    frames = list(range(0, 70, args.step)) + list(range(460, 530, args.step))
    names = sorted(p.name for p in (src / "images").iterdir())
    chosen = [names[i] for i in frames]
    if out.exists():
        shutil.rmtree(out)
    (out / "images").mkdir(parents=True)
    for n in chosen:
        shutil.copy2(src / "images" / n, out / "images" / n)
    keep = set(chosen)
    with open(src / "loops.csv") as fh:
        pairs = [(r["query"], r["match"]) for r in csv.DictReader(fh) if r["query"] in keep and r["match"] in keep]
    with open(out / "loops.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["query", "match"])
        w.writerows(pairs)
    meta = json.loads((src / "dataset.json").read_text())
    meta.update({
        "name": "lip6-outdoor-demo",
        "description": f"lip6-outdoor sample: every {args.step}rd frame of frames 0-69 and of their revisit 460-529 "
                       f"({len(chosen)} frames, 240x192 RGB)",
        "match_tolerance_frames": max(1, round(10 / args.step)),
        "demo_window": 10,
        "ground_truth": "loops.csv of lip6-outdoor restricted to the chosen frames; tolerance scaled to the subsampling",
    })
    (out / "dataset.json").write_text(json.dumps(meta, indent=2) + "\n")
    (out / "PROVENANCE.md").write_text(
        "# Demo sample\n\n"
        f"Copied unchanged from `shared/data/lip6-outdoor` (see its PROVENANCE.md: Angeli et al., IEEE T-RO 2008; "
        f"no licence stated, research data, cite the paper) by `scripts/make_demo_sample.py`.\n\n"
        f"Frames (original indices): {frames}\n\n"
        f"Ground truth: the {len(pairs)} pairs of the original loops.csv between these frames.\n"
    )
    print(f"{len(chosen)} frames, {len(pairs)} pairs -> {out}")


if __name__ == "__main__":
    main()
