"""Online adaptation (``--adapt-after N``): models refitted on an online run's first N frames.

The references are built here independently: binarizers fitted from scratch on the first N
frames' raw descriptors, a Chow-Liu tree fitted on their bits, and a plain detector run
with those models; the adapted run must agree with it from frame N on, and with the plain
run on the shipped models before N. A spy records every row any binarizer or tree is fitted
on, and the frames after N are poisoned, so a fit that reads the future is caught.
"""
import csv
import dataclasses
import json
import logging
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace.binarize import DescriptorBinarizer
from fabplace.chow_liu import ChowLiuTree
from fabplace.config import resolve_config
from fabplace.evaluation.online_adapt import (
    FrameParts,
    OnlineAdaptation,
    check_adapt_after,
    compose_bits,
    encode_frame_parts,
    min_adapt_frames,
)
from fabplace.evaluation.protocol import build_detector, build_fabmap, encode_frames, run_frames
from fabplace.features import Features
from fabplace.loop_closure import LoopClosureDetector
from fabplace.training import fit_models_to_frames, load_models
from helpers import demo_revisit_folder

DEMO = Path(str(resources.files("fabplace") / "data" / "demo" / "images"))
N = 16  # the fewest frames the shipped models (4 quantile bins) can be refitted on


@pytest.fixture(scope="module")
def models():
    return load_models()


# ------------------------------------------------------------------------- synthetic route
def _route(models, seed, n_first=30, revisits=range(3, 24)):
    """FrameParts, features and descriptors of a route: n_first places, then revisits of some.

    Words and raw descriptors are random (the shipped vocabulary's ids and descriptor
    lengths); a revisit drops a quarter of the words and jitters the descriptors; its
    keypoints are a translation of the first visit's, so geometric verification passes.
    """
    rng = np.random.default_rng(seed)
    enc = models.encoder
    lengths = [d.size for d in enc.compute_descriptors(np.zeros((120, 160, 3), np.uint8) + 90)]
    first = []
    for _ in range(n_first):
        words = np.unique(rng.integers(0, enc.n_words, 60))
        raw = tuple(rng.gamma(2.0, 1.0, D) for D in lengths)
        kp = rng.uniform(0, 200, (60, 2))
        dsc = rng.integers(0, 256, (60, 128)).astype(np.float32)
        first.append((words, raw, kp, dsc, rng.normal(size=8)))
    parts, feats, descs = [], [], []
    for words, raw, kp, dsc, d in first:
        parts.append(FrameParts(words, raw))
        feats.append(Features(np.column_stack([kp, np.ones((60, 2))]), dsc))
        descs.append(d)
    for j in revisits:
        words, raw, kp, dsc, d = first[j]
        keep = rng.random(words.size) > 0.25
        parts.append(FrameParts(words[keep], tuple(r * rng.uniform(0.9, 1.1, r.size) for r in raw)))
        shifted = kp + np.array([4.0, -2.0]) + rng.normal(0, 0.3, kp.shape)
        feats.append(Features(np.column_stack([shifted, np.ones((60, 2))]), dsc))
        descs.append(d + rng.normal(0, 0.2, d.size))
    return parts, feats, np.array(descs)


def _reference_models(models, parts):
    """Binarizers and tree fitted here from scratch on ``parts`` (no fabplace fitting helper)."""
    enc = models.encoder
    binarizers = [DescriptorBinarizer(**g.binarizer.get_params()).fit(np.vstack([p.raw[k] for p in parts]))
                  for k, g in enumerate(enc.groups)]

    def bits(p):
        wb = np.zeros(enc.n_words, np.uint8)
        wb[p.words] = 1
        return np.concatenate([wb] + [b.transform(r[None])[0].astype(np.uint8) for b, r in zip(binarizers, p.raw)])

    X = np.vstack([bits(p) for p in parts])
    return bits, ChowLiuTree(smoothing_eps=0.01).fit(X), X


def _config(**overrides):
    cfg = resolve_config([])
    cfg["loop_closure"].update({"window": 3, "min_inliers": 15, **overrides.pop("loop_closure", {})})
    cfg["sequence"].update(overrides.pop("sequence", {}))
    cfg["descriptor"].update(overrides.pop("descriptor", {}))
    assert not overrides
    return cfg


def _same(a, b):
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    la, lb = da.pop("log_posterior"), db.pop("log_posterior")
    da.pop("inference_ms"), db.pop("inference_ms")
    assert da == db
    np.testing.assert_array_equal(la, lb)


CONFIGS = {
    "plain": {},
    "no-verification": {"loop_closure": {"geometric_verification": False}},
    "everything": {"loop_closure": {"consistency": 2, "motion_model": True},
                   "sequence": {"length": 3}, "descriptor": {"weight": 1.0}},
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_adapted_run_equals_the_plain_runs_it_is_made_of(models, name):
    """Before N: the plain run with the given models. From N: the plain run, from frame 0,
    with models fitted (here, from scratch) on frames 0..N-1 -- short-term state included."""
    cfg = _config(**CONFIGS[name])
    parts, feats, descs = _route(models, seed=1)
    gv = cfg["loop_closure"]["geometric_verification"]
    fused = cfg["descriptor"]["weight"] not in (None, 0.0)

    def frames(bits_of):
        return [(bits_of(p), f if gv else None, d if fused else None) for p, f, d in zip(parts, feats, descs)]

    run = OnlineAdaptation(models, cfg, N)
    got = run_frames(run, frames(lambda p: p), keep_log_posterior=True)
    assert run.adapted_from_frame == N

    plain = build_detector(build_fabmap(models.tree, cfg), cfg)
    before = run_frames(plain, frames(lambda p: compose_bits(models.encoder, p)), keep_log_posterior=True)
    bits, tree, _ = _reference_models(models, parts[:N])
    adapted = build_detector(build_fabmap(tree, cfg), cfg)
    after = run_frames(adapted, frames(bits), keep_log_posterior=True)
    assert len(got) == len(parts)
    for i, r in enumerate(got):
        _same(r, before[i] if i < N else after[i])
    # the adaptation changed something, or the test above proves nothing
    assert any(not np.array_equal(a.log_posterior, b.log_posterior) for a, b in zip(before[N:], after[N:]))
    assert run.report()["applied"] and run.report()["fitted_on_frames"] == [0, N]
    assert run.report()["n_frames_fitted"] == N and run.report()["adapted_from_frame"] == N


def test_fitting_never_sees_a_frame_after_n(models, monkeypatch):
    """Spy on every binarizer and tree fit; the frames from N on are poisoned (huge values)."""
    parts, feats, descs = _route(models, seed=2)
    poison = 1e9
    parts = parts[:N] + [FrameParts(p.words, tuple(r + poison for r in p.raw)) for p in parts[N:]]
    seen = {"binarizer": [], "tree": []}
    fit_b, fit_t = DescriptorBinarizer.fit, ChowLiuTree.fit

    def spy_b(self, X, y=None):
        seen["binarizer"].append(np.array(X, dtype=np.float64))
        return fit_b(self, X, y)

    def spy_t(self, X, *a, **kw):
        seen["tree"].append(np.array(X))
        return fit_t(self, X, *a, **kw)

    monkeypatch.setattr(DescriptorBinarizer, "fit", spy_b)
    monkeypatch.setattr(ChowLiuTree, "fit", spy_t)
    cfg = _config()
    run = OnlineAdaptation(models, cfg, N)
    run_frames(run, zip(parts, feats, [None] * len(parts)))
    monkeypatch.undo()
    assert run.adapted_from_frame == N
    assert len(seen["binarizer"]) == len(models.encoder.groups) and len(seen["tree"]) == 1
    for k, X in enumerate(seen["binarizer"]):
        assert X.max() < poison
        np.testing.assert_array_equal(X, np.vstack([p.raw[k] for p in parts[:N]]))
    _, _, X_ref = _reference_models(models, parts[:N])
    np.testing.assert_array_equal(seen["tree"][0], X_ref)
    # frames after N are still encoded with the adapted binarizers: the poison lands in the top bins
    assert run.models.training_observations.shape[0] == N


def test_fit_models_to_frames_matches_a_from_scratch_fit(models):
    parts, _, _ = _route(models, seed=3)
    adapted = fit_models_to_frames(models, [p.words for p in parts[:20]], [p.raw for p in parts[:20]], what="x")
    bits, tree, X = _reference_models(models, parts[:20])
    np.testing.assert_array_equal(adapted.training_observations, X)
    for a in ("parent_", "p_", "p_given_parent_present_", "p_given_parent_absent_"):
        np.testing.assert_array_equal(getattr(adapted.tree, a), getattr(tree, a))
    for p in parts:  # later frames too: the adapted encoder binarises them as the reference does
        np.testing.assert_array_equal(compose_bits(adapted.encoder, p), bits(p))
    assert adapted.encoder.vocabulary is models.encoder.vocabulary  # the vocabulary is kept
    assert adapted.adaptation["refitted"] == ["binarizers", "chow_liu_tree"]
    # the given models are untouched
    assert models.encoder.groups[0].binarizer is not adapted.encoder.groups[0].binarizer


def test_frame_parts_encode_as_the_encoder_does(models):
    """encode_frame_parts + compose_bits == encode_frames (the shipped encoder, real images)."""
    paths = sorted(DEMO.glob("*.png"))[:4]
    ref = list(encode_frames(models.encoder, paths))
    got = list(encode_frame_parts(models.encoder, paths))
    for (bits, f_ref, _), (parts, f_got, _) in zip(ref, got):
        np.testing.assert_array_equal(compose_bits(models.encoder, parts), bits)
        np.testing.assert_array_equal(f_got.descriptors, f_ref.descriptors)
        assert parts.words.size == int(bits[: models.encoder.n_words].sum()) > 0


def test_a_run_shorter_than_n_keeps_its_models(models, caplog):
    parts, feats, _ = _route(models, seed=4, n_first=12, revisits=range(2, 8))
    cfg = _config()
    run = OnlineAdaptation(models, cfg, 100)
    got = run_frames(run, zip(parts, feats, [None] * len(parts)), keep_log_posterior=True)
    with caplog.at_level(logging.WARNING, logger="fabplace"):
        run.finish()
    assert "ended after 18 frames, before frame 100" in caplog.text
    plain = build_detector(build_fabmap(models.tree, cfg), cfg)
    ref = run_frames(plain, ((compose_bits(models.encoder, p), f, None) for p, f in zip(parts, feats)),
                     keep_log_posterior=True)
    for a, b in zip(got, ref):
        _same(a, b)
    rep = run.report()
    assert not rep["applied"] and rep["adapted_from_frame"] is None and run.models is models


def test_bad_n_is_refused_in_one_line(models):
    cfg = _config()
    assert min_adapt_frames(models.encoder) == 16
    with pytest.raises(ValueError, match="at least 16"):
        check_adapt_after(15, models, cfg)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="integer >= 0"):
            check_adapt_after(bad, models, cfg)
    cfg["fabmap"]["new_place"] = "sampled"
    with pytest.raises(ValueError, match="mean-field"):
        check_adapt_after(N, models, cfg)
    assert check_adapt_after(0, models, _config()) == 0


# ------------------------------------------------------------------------------ command line
RUN_ARGS = ["--window", "3", "-q"]


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """24 demo frames: a first visit and part of its revisit."""
    return demo_revisit_folder(tmp_path_factory.mktemp("images"), 12)


@pytest.fixture(scope="module")
def reference(images, tmp_path_factory):
    from fabplace.cli import main

    out = tmp_path_factory.mktemp("reference")
    assert main(["run", str(images), "--out", str(out), "--adapt-after", str(N), *RUN_ARGS]) == 0
    return out


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_cli_run_reports_the_adaptation(images, reference, tmp_path):
    from fabplace.cli import main

    summary = json.loads((reference / "summary.json").read_text())
    a = summary["adaptation"]
    assert a["applied"] and a["after"] == N and a["fitted_on_frames"] == [0, N] and a["adapted_from_frame"] == N
    assert "adapted to the first 16 frames" in summary["models"]
    # before N the detections are those of the plain run, byte for byte
    plain = tmp_path / "plain"
    assert main(["run", str(images), "--out", str(plain), *RUN_ARGS]) == 0
    got, ref = _rows(reference / "detections.csv"), _rows(plain / "detections.csv")
    assert len(got) == len(ref) == 24
    assert got[:N] == ref[:N]
    assert got[N:] != ref[N:]  # the adapted models score the rest (else nothing was tested)
    # the models saved beside the map are the adapted ones (`fabplace query` encodes with them)
    saved = load_models(reference / "models")
    assert saved.tree.n_words_ == saved.encoder.n_bits
    assert saved.training_observations.shape[0] == N


class _Crash(Exception):
    pass


@pytest.mark.parametrize("crash", [9, 21])  # before and after the adaptation point
def test_cli_resume_across_the_adaptation_point(images, reference, tmp_path, monkeypatch, capsys, crash):
    from fabplace.cli import main

    original = LoopClosureDetector.process

    def process(self, *a, frame_id=None, **kw):
        if frame_id == crash:
            raise _Crash(f"killed at frame {crash}")
        return original(self, *a, frame_id=frame_id, **kw)

    out = tmp_path / "run"
    argv = [str(images), "--out", str(out), "--adapt-after", str(N), "--checkpoint-every", "4", *RUN_ARGS]
    monkeypatch.setattr(LoopClosureDetector, "process", process)
    with pytest.raises(_Crash):
        main(["run", *argv])
    monkeypatch.undo()
    assert (out / "checkpoint.npz").is_file()
    # resuming with another N (or none) is refused in one line
    capsys.readouterr()
    for other in (["--adapt-after", "20"], []):
        assert main(["run", *argv[:3], *other, "--resume", *RUN_ARGS]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and ("--adapt-after 20" in err if other else "other settings" in err)
    assert main(["run", *argv, "--resume"]) == 0
    assert (out / "detections.csv").read_bytes() == (reference / "detections.csv").read_bytes()
    with np.load(out / "map.npz") as a, np.load(reference / "map.npz") as b:
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name])
    assert json.loads((out / "summary.json").read_text())["adaptation"] == \
        json.loads((reference / "summary.json").read_text())["adaptation"]


def test_cli_refuses_bad_combinations(images, tmp_path, capsys):
    from fabplace.cli import main

    for argv, why in ((["--adapt-after", "5"], "at least 16"),
                      (["--adapt-after", "16", "--new-place", "sampled"], "mean-field"),
                      (["--adapt-after", "16", "--observations", "x.npy"], "--map-observations M --adapt")):
        with pytest.raises(SystemExit, match=why) as exc:
            main(["run", *([] if "--observations" in argv else [str(images)]), "--out", str(tmp_path / "a"),
                  *argv, *RUN_ARGS])
        assert str(exc.value).count("\n") == 0
    corridor = Path(__file__).resolve().parents[2] / "shared" / "data" / "corridor"
    if (corridor / "dataset.json").exists():  # traverses: --adapt fits the reference run instead
        with pytest.raises(SystemExit, match="traverses dataset: use --adapt") as exc:
            main(["evaluate", str(corridor), "--out", str(tmp_path / "c"), "--adapt-after", "16", "-q"])
        assert str(exc.value).count("\n") == 0


def _sequence_dataset(root: Path, images: Path) -> Path:
    root.mkdir()
    (root / "images").mkdir()
    names = sorted(p.name for p in images.glob("*.png"))
    for n in names:
        (root / "images" / n).symlink_to((images / n).resolve())
    (root / "dataset.json").write_text(json.dumps({"name": "demo-seq", "kind": "sequence", "layout_version": 1,
                                                   "match_tolerance_frames": 2}))
    pairs = [(names[12 + k], names[k]) for k in range(12)]
    (root / "loops.csv").write_text("query,match\n" + "".join(f"{q},{m}\n" for q, m in pairs))
    return root


def test_cli_evaluate_adapt_after(images, reference, tmp_path):
    """evaluate --adapt-after N on a sequence dataset gives `run --adapt-after N`'s detections."""
    from fabplace.cli import main

    root = _sequence_dataset(tmp_path / "seq", images)
    out = tmp_path / "eval"
    assert main(["evaluate", str(root), "--out", str(out), "--adapt-after", str(N), "--no-plots",
                 "--window", "3", "-q"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["adaptation"]["applied"] and m["adaptation"]["fitted_on_frames"] == [0, N]
    assert m["config"]["adaptation"]["after"] == N and "adapted after 16" in m["method"]
    got = _rows(out / "detections.csv")
    ref = _rows(reference / "detections.csv")
    for g, r in zip(got, ref):
        assert (g["best_frame"], g["accepted"]) == (r["best_frame"], r["accepted"])
        assert float(g["probability"]) == float(r["probability"])
    # N beyond the run: the plain evaluation's figures
    plain, late = tmp_path / "plain", tmp_path / "late"
    assert main(["evaluate", str(root), "--out", str(plain), "--no-plots", "--window", "3", "-q"]) == 0
    assert main(["evaluate", str(root), "--out", str(late), "--adapt-after", "99", "--no-plots",
                 "--window", "3", "-q"]) == 0
    p, l_ = (json.loads((d / "metrics.json").read_text()) for d in (plain, late))
    assert p["average_precision"] == l_["average_precision"] and p["accuracy"] == l_["accuracy"]
    assert _rows(plain / "detections.csv") == _rows(late / "detections.csv")
    assert not l_["adaptation"]["applied"] and l_["adaptation"]["reason"] == "the run ended before frame N"
    assert p["adaptation"] is None


def test_words_only_models_refit_the_tree_alone():
    """The ``bow`` bundle has no binarizers: only the tree is refitted, from 2 frames on."""
    bow = load_models(name="bow")
    assert not bow.encoder.groups and min_adapt_frames(bow.encoder) == 2
    parts, _, _ = _route(bow, seed=5, n_first=10, revisits=range(2, 6))
    cfg = _config(loop_closure={"geometric_verification": False})
    run = OnlineAdaptation(bow, cfg, 4)
    got = run_frames(run, ((p, None, None) for p in parts), keep_log_posterior=True)
    assert run.models.adaptation["refitted"] == ["chow_liu_tree"]
    bits, tree, _ = _reference_models(bow, parts[:4])
    ref = run_frames(build_detector(build_fabmap(tree, cfg), cfg), ((bits(p), None, None) for p in parts),
                     keep_log_posterior=True)
    for a, b in zip(got[4:], ref[4:]):
        _same(a, b)
