"""Where the time of one ORB frame goes, end to end, against OpenCV's extraction alone.

Runs the shipped ORB bundle (``--models-name orb``) online over the first N lip6-outdoor
frames, as ``fabplace run IMAGES`` does, and times every stage of every frame:

* ``decode``: reading the file and bringing it to the working resolution;
* ``extract``: fabplace's ORB extraction (grey, 2x upsample, OpenCV, keypoint conversion);
* ``words``: the word lookup (nearest of the vocabulary's words, Hamming) and the bits;
* ``fabmap``: FAB-MAP likelihoods and posterior (the detector's ``inference_ms``);
* ``verify_match`` / ``verify_ransac``: geometric verification, split into the ratio-test
  matching and the rest (RANSAC fundamental matrix and its bookkeeping);
* ``other``: the rest of ``LoopClosureDetector.process`` (adding places, gates, result).

The baseline, measured in the same run on the same frames: OpenCV's bare
``detectAndCompute`` with the same settings on the same upsampled grey pixels, once after the
online pass (:func:`fabplace.evaluation.frame_timing.time_extraction`, what ``summary.json``
reports) and once interleaved, each frame right after its own pipeline (``interleaved_*``:
the host's speed drifts by 20-40 % between the two passes here, and the interleaved ratio
does not move with it). The end-to-end figure is decode + extract + words + ``process``;
the ratio is its median over the baseline's median. ``without_decode_*`` starts from the
decoded frame, as a camera hands it over and as the baseline does. The ratio-test matching is also timed with OpenCV's
``BFMatcher.knnMatch`` (the previous implementation) on the same pairs, as a second baseline.

    python benchmarks/bench_orb_frame.py --frames 300 --json benchmarks/results/orb_frame.json
    python benchmarks/bench_orb_frame.py --frames 1063 --lazy   # the online setting, ~1k places
    python benchmarks/bench_orb_frame.py --frames 1063 --lazy --variant fabmap1 fabmap2

Stage medians are per frame over the frames (a stage a frame skips counts 0 ms for it);
``*_mean`` are means, which show the rare expensive frames (verification) a median hides.
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from fabplace import geometry, loop_closure
from fabplace.config import resolve_config
from fabplace.evaluation.frame_timing import detector_input, opencv_detector, time_extraction
from fabplace.evaluation.protocol import build_detector, build_fabmap
from fabplace.training import load_models

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "lip6-outdoor" / "images"
STAGES = ("decode", "extract", "words", "fabmap", "verify_match", "verify_ransac", "other")


class _Timed:
    """Wraps a function and adds the seconds of each call to ``self.seconds``."""

    def __init__(self, fn):
        self.fn = fn
        self.seconds = 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0

    def take(self) -> float:
        s, self.seconds = self.seconds, 0.0
        return s


def opencv_ratio_matches(da, db, ratio):
    """The previous matcher (the baseline): OpenCV's Hamming k=2 matches, then Lowe's test."""
    q, t = [], []
    for pair in cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            q.append(pair[0].queryIdx)
            t.append(pair[0].trainIdx)
    return np.asarray(q, dtype=np.int64), np.asarray(t, dtype=np.int64)


def run(paths, *, lazy: bool, min_inliers: int, variant: str = "fabmap1"):
    models = load_models(None, "orb")
    enc = models.encoder
    overrides = [f"loop_closure.min_inliers={min_inliers}",
                 f"loop_closure.lazy_verification={'true' if lazy else 'false'}",
                 f"fabmap.variant={variant}"]
    cfg = resolve_config(overrides)
    fabmap = build_fabmap(models.tree, cfg, models.training_observations)
    det = build_detector(fabmap, cfg)
    # instrument verification (module globals: the detector and verify_pair call through them)
    verify = _Timed(loop_closure.verify_candidates)
    match = _Timed(geometry.ratio_matches_hamming)
    pairs = []
    real_match = geometry.ratio_matches_hamming

    def keep_pair(da, db, ratio=0.8):
        pairs.append((da, db, ratio))
        return real_match(da, db, ratio)

    match.fn = keep_pair
    loop_closure.verify_candidates, geometry.ratio_matches_hamming = verify, match
    rows = {s: [] for s in STAGES}
    total, after_decode, images, n_accepted = [], [], [], 0
    bare, bare_seconds, prep_seconds = opencv_detector(enc.extractor), [], []
    try:
        # warm-up (numba compilation or cache load, OpenCV buffers) on a throwaway detector
        warm = build_detector(build_fabmap(models.tree, cfg, models.training_observations), cfg)
        for p in paths[:3]:
            f = enc.extractor.extract(enc.load_image(p)[0])
            warm.process(enc.encode_features(f).bits, features=f)
        verify.take(), match.take()
        pairs.clear()
        for p in paths:
            t0 = time.perf_counter()
            img = enc.load_image(p)[0]
            t1 = time.perf_counter()
            feats = enc.extractor.extract(img)
            t2 = time.perf_counter()
            obs = enc.encode_features(feats)
            t3 = time.perf_counter()
            res = det.process(obs.bits, features=feats)
            t4 = time.perf_counter()
            v, m = verify.take(), match.take()
            rows["decode"].append(t1 - t0)
            rows["extract"].append(t2 - t1)
            rows["words"].append(t3 - t2)
            rows["fabmap"].append(res.inference_ms / 1e3)
            rows["verify_match"].append(m)
            rows["verify_ransac"].append(v - m)
            rows["other"].append((t4 - t3) - res.inference_ms / 1e3 - v)
            total.append(t4 - t0)
            after_decode.append(t4 - t1)
            n_accepted += bool(res.accepted)
            images.append(img)
            # the baseline interleaved: OpenCV alone on this frame's pixels, right after it,
            # so a change in the host's speed during the run moves both sides alike
            t5 = time.perf_counter()
            grey = detector_input(enc.extractor, img)  # OpenCV's grey conversion and upsample
            t6 = time.perf_counter()
            bare.detectAndCompute(grey, None)
            bare_seconds.append(time.perf_counter() - t6)
            prep_seconds.append(t6 - t5)
    finally:
        loop_closure.verify_candidates, geometry.ratio_matches_hamming = verify.fn, real_match
    # baselines, same run, same frames: OpenCV's extraction alone, OpenCV's matcher
    extract_alone = time_extraction(enc.extractor, images)
    ocv, ours = [], []
    for da, db, ratio in pairs[:300]:
        t0 = time.perf_counter()
        a = opencv_ratio_matches(da, db, ratio)
        t1 = time.perf_counter()
        b = real_match(da, db, ratio)
        t2 = time.perf_counter()
        if not (np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])):
            raise SystemExit("bench_orb_frame: the Hamming matcher disagrees with OpenCV's")
        ocv.append(t1 - t0)
        ours.append(t2 - t1)
    ms = {s: 1e3 * np.asarray(v) for s, v in rows.items()}
    end_to_end = 1e3 * np.median(total)
    base = 1e3 * np.median(extract_alone)
    return {
        "lazy_verification": lazy, "min_inliers": min_inliers, "variant": variant, "n_frames": len(paths),
        "n_places_at_end": int(det.fabmap.n_places), "n_accepted": n_accepted,
        "stage_ms_median": {s: float(np.median(v)) for s, v in ms.items()},
        "stage_ms_mean": {s: float(np.mean(v)) for s, v in ms.items()},
        "end_to_end_ms_median": float(end_to_end),
        "end_to_end_ms_mean": float(1e3 * np.mean(total)),
        "opencv_extract_ms_median": float(base),
        "end_to_end_over_extract": float(end_to_end / base),
        # the frame already in memory (a camera's frame): what the encode + FAB-MAP +
        # verification counts, against the baseline, which also starts from decoded pixels
        "without_decode_ms_median": float(1e3 * np.median(after_decode)),
        "without_decode_over_extract": float(1e3 * np.median(after_decode) / base),
        "interleaved_extract_ms_median": float(1e3 * np.median(bare_seconds)),
        "end_to_end_over_interleaved_extract": float(np.median(total) / np.median(bare_seconds)),
        "without_decode_over_interleaved_extract": float(np.median(after_decode) / np.median(bare_seconds)),
        # the baseline counting OpenCV's own grey conversion and 2x upsample too (cvtColor +
        # resize: what OpenCV alone does to extract ORB at this setting from the RGB frame)
        "interleaved_prep_ms_median": float(1e3 * np.median(prep_seconds)),
        "without_decode_over_interleaved_prep_and_extract": float(
            np.median(after_decode) / np.median(np.add(bare_seconds, prep_seconds))),
        "n_verified_pairs": len(pairs),
        "match_pairs_timed": len(ocv),
        "match_ms_median": float(1e3 * np.median(ours)) if ours else None,
        "opencv_knnmatch_ms_median": float(1e3 * np.median(ocv)) if ocv else None,
        "match_speedup_vs_opencv": float(np.median(ocv) / np.median(ours)) if ours else None,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="first N lip6 frames (default 300)")
    ap.add_argument("--lazy", action="store_true", help="only the lazy-verification run")
    ap.add_argument("--eager", action="store_true", help="only the default (eager) verification run")
    ap.add_argument("--min-inliers", type=int, default=20,
                    help="loop_closure.min_inliers (default 20, the shipped default)")
    ap.add_argument("--variant", nargs="+", default=["fabmap1"], choices=["fabmap1", "fabmap2"],
                    help="FAB-MAP variant(s) to run, each in turn in the same process (default fabmap1)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        raise SystemExit(f"bench_orb_frame: needs the lip6-outdoor images in {DATA}")
    if args.frames < 4:
        raise SystemExit(f"bench_orb_frame: --frames must be >= 4, got {args.frames}")
    paths = sorted(DATA.glob("*.png"))[: args.frames]
    modes = [True] if args.lazy else [False] if args.eager else [False, True]
    results = []
    for variant, lazy in [(v, lz) for v in args.variant for lz in modes]:
        r = run(paths, lazy=lazy, min_inliers=args.min_inliers, variant=variant)
        results.append(r)
        print(f"{variant}, lazy_verification={lazy}: {r['n_frames']} frames, {r['n_places_at_end']} places at the end, "
              f"{r['n_verified_pairs']} pairs verified")
        for s in STAGES:
            print(f"  {s:14s} median {r['stage_ms_median'][s]:7.3f} ms   mean {r['stage_ms_mean'][s]:7.3f} ms")
        print(f"  end to end     median {r['end_to_end_ms_median']:7.3f} ms   mean {r['end_to_end_ms_mean']:7.3f} ms")
        print(f"  OpenCV ORB extraction alone: median {r['opencv_extract_ms_median']:.3f} ms -> "
              f"end to end / extraction = {r['end_to_end_over_extract']:.2f}; "
              f"without decoding {r['without_decode_ms_median']:.3f} ms = {r['without_decode_over_extract']:.2f}")
        print(f"  OpenCV ORB extraction interleaved (each frame right after its pipeline): median "
              f"{r['interleaved_extract_ms_median']:.3f} ms -> end to end {r['end_to_end_over_interleaved_extract']:.2f}, "
              f"without decoding {r['without_decode_over_interleaved_extract']:.2f}; with OpenCV's grey + upsample "
              f"({r['interleaved_prep_ms_median']:.3f} ms) in the baseline "
              f"{r['without_decode_over_interleaved_prep_and_extract']:.2f}")
        if r["match_ms_median"] is not None:
            print(f"  ratio-test matching: {r['match_ms_median']:.3f} ms vs OpenCV knnMatch "
                  f"{r['opencv_knnmatch_ms_median']:.3f} ms ({r['match_speedup_vs_opencv']:.1f}x)")
    out = {"benchmark": "orb_frame", "data": str(DATA), "platform": platform.platform(),
           "opencv": cv2.__version__, "results": results}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")
    return out


if __name__ == "__main__":
    main()
