"""Detector state export/import and crash-safe `fabplace run --checkpoint-every/--resume`."""
import dataclasses
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.chow_liu import ChowLiuTree
from fabplace.exceptions import FormatError
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.features import Features
from fabplace.loop_closure import LoopClosureDetector
from fabplace.posterior import top_k
from fabplace.verification_store import VerificationStore
from helpers import demo_revisit_folder

V = 120


@pytest.fixture(scope="module")
def tree():
    rng = np.random.default_rng(1)
    return ChowLiuTree().fit((rng.random((300, V)) < 0.08).astype(np.uint8))


def _route(seed, n_first=40, revisit=range(5, 30)):
    """Observations, features (revisits share translated keypoints) and descriptors."""
    rng = np.random.default_rng(seed)
    obs = (rng.random((n_first, V)) < 0.08).astype(np.uint8)
    kps = [rng.uniform(0, 200, (60, 2)) for _ in range(n_first)]
    dsc = [rng.integers(0, 256, (60, 128)).astype(np.float32) for _ in range(n_first)]
    desc = rng.normal(size=(n_first, 16))
    frames, feats, descs = list(obs), [], list(desc)
    for j in range(n_first):
        feats.append(Features(np.column_stack([kps[j], np.ones((60, 2))]), dsc[j]))
    for j in revisit:
        z = obs[j].copy()
        on = np.flatnonzero(z)
        z[rng.choice(on, size=on.size // 4, replace=False)] = 0
        frames.append(z)
        shifted = kps[j] + np.array([4.0, -2.0]) + rng.normal(0, 0.3, (60, 2))
        feats.append(Features(np.column_stack([shifted, np.ones((60, 2))]), dsc[j]))
        descs.append(desc[j] + rng.normal(0, 0.3, 16))
    return np.array(frames), feats, np.array(descs)


DETECTOR_KW = dict(window=4, geometric_verification=True, min_inliers=15, consistency=2,
                   motion_model=True, descriptor_weight=1.0, sequence_length=3)


def _same(a, b):
    """Two LoopClosureResults agree exactly (timings aside)."""
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    la, lb = da.pop("log_posterior"), db.pop("log_posterior")
    da.pop("inference_ms"), db.pop("inference_ms")
    assert da == db
    np.testing.assert_array_equal(la, lb)


def _run(det, frames, feats, descs, lo, hi):
    return [det.process(frames[i], features=feats[i], descriptor=descs[i], frame_id=i) for i in range(lo, hi)]


@pytest.mark.parametrize("map_cls", [FabMap, FabMap2])
@pytest.mark.parametrize("store", ["ram", "file"])
def test_state_round_trip_continues_exactly(tree, tmp_path, map_cls, store):
    frames, feats, descs = _route(0)
    n = len(frames)

    def detector():
        vs = VerificationStore(tmp_path / f"{map_cls.__name__}.store") if store == "file" else None
        return LoopClosureDetector(map_cls(tree), verification_store=vs, **DETECTOR_KW)

    ref_det = detector()
    ref = _run(ref_det, frames, feats, descs, 0, n)
    assert sum(r.accepted for r in ref) >= 5  # the gates and verification are exercised
    assert any(r.geometric is not None and r.geometric.accepted for r in ref)
    ref_det.flush(keep=0)
    ref_models = ref_det.fabmap.compare(frames[:3])
    for k in (0, 1, 9, 43, n - 1):
        det = detector()
        first = _run(det, frames, feats, descs, 0, k)
        path = det.save_state(tmp_path / "state.npz")
        del det
        resumed = LoopClosureDetector.load_state(path, map_cls(tree))
        rest = _run(resumed, frames, feats, descs, k, n)
        for a, b in zip(ref, first + rest):
            _same(a, b)
        resumed.flush(keep=0)
        np.testing.assert_array_equal(resumed.fabmap.compare(frames[:3]), ref_models)
        assert resumed.fabmap.place_frames_ == ref_det.fabmap.place_frames_


def test_fabmap2_internal_bookkeeping_is_rebuilt_too(tree, tmp_path):
    frames, feats, descs = _route(1)
    a = LoopClosureDetector(FabMap2(tree), **DETECTOR_KW)
    _run(a, frames, feats, descs, 0, 30)
    b = LoopClosureDetector.load_state(a.save_state(tmp_path / "s"), FabMap2(tree))
    a.flush(keep=0), b.flush(keep=0)
    a.fabmap.save(tmp_path / "a.npz"), b.fabmap.save(tmp_path / "b.npz")
    with np.load(tmp_path / "a.npz") as x, np.load(tmp_path / "b.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for name in x.files:
            np.testing.assert_array_equal(x[name], y[name])  # includes the running normaliser


def test_state_without_optional_parts(tree, tmp_path):
    frames, _, _ = _route(2)
    det = LoopClosureDetector(FabMap(tree), window=3)
    ref = [det.process(z) for z in frames]
    det2 = LoopClosureDetector(FabMap(tree), window=3)
    first = [det2.process(z) for z in frames[:20]]
    det3 = LoopClosureDetector.load_state(det2.save_state(tmp_path / "s.npz"), FabMap(tree))
    assert det3.verification_store is None
    for a, b in zip(ref, first + [det3.process(z) for z in frames[20:]]):
        _same(a, b)


def test_verification_off_keeps_no_features_and_on_keeps_them_compact(tree):
    frames, feats, descs = _route(3)
    off = LoopClosureDetector(FabMap(tree), window=4)
    on = LoopClosureDetector(FabMap(tree), window=4, geometric_verification=True)
    for i in range(len(frames)):
        off.process(frames[i], features=feats[i])
        on.process(frames[i], features=feats[i])
    assert off.verification_store is None and all(p[2] is None for p in off._pending)
    n = on.fabmap.n_places
    # one byte per SIFT component plus the keypoint, not 4 bytes (the old Features objects)
    assert on.verification_store.n_places == n
    assert on.verification_store.nbytes == sum(f.n for f in feats[:n]) * (16 + 128)


def test_load_state_refuses_other_maps_and_bad_files(tree, tmp_path):
    frames, feats, descs = _route(4)
    det = LoopClosureDetector(FabMap(tree), **DETECTOR_KW)
    _run(det, frames, feats, descs, 0, 20)
    path = det.save_state(tmp_path / "s.npz")
    with pytest.raises(ValueError, match="another map.*class: 'FabMap' then, 'FabMap2' now"):
        LoopClosureDetector.load_state(path, FabMap2(tree))
    with pytest.raises(ValueError, match="smoothing"):
        LoopClosureDetector.load_state(path, FabMap(tree, smoothing=0.5))
    busy = FabMap(tree)
    busy.add(frames[:2])
    with pytest.raises(ValueError, match="empty map"):
        LoopClosureDetector.load_state(path, busy)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(FormatError):
        LoopClosureDetector.load_state(tmp_path / "junk.npz", FabMap(tree))
    FabMap(tree).save(tmp_path / "map.npz")
    with pytest.raises(FormatError, match="expected a 'loop_closure_state'"):
        LoopClosureDetector.load_state(tmp_path / "map.npz", FabMap(tree))


def test_state_needs_an_integer_seed(tree):
    det = LoopClosureDetector(FabMap(tree), random_state=np.random.RandomState(0))
    with pytest.raises(ValueError, match="integer"):
        det.get_state()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([-np.inf, -2.0, 0.0, 0.5, 3.0]), min_size=0, max_size=30),
       st.integers(1, 8))
def test_top_k_stable_is_the_stable_argsort_prefix(values, k):
    x = np.array(values, dtype=np.float64)
    np.testing.assert_array_equal(top_k(x, k), np.argsort(-x, kind="stable")[:k])


# ----------------------------------------------------------------------------- the CLI
N_IMAGES = 20
RUN_ARGS = ["--window", "3", "-q"]


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """20 demo frames: the first visit and part of its revisit (loop closures happen)."""
    return demo_revisit_folder(tmp_path_factory.mktemp("images"), 10)


@pytest.fixture(scope="module")
def reference(images, tmp_path_factory):
    from fabplace.cli import main

    out = tmp_path_factory.mktemp("reference")
    assert main(["run", str(images), "--out", str(out), *RUN_ARGS]) == 0
    return out


def _same_outputs(out, ref):
    assert (out / "detections.csv").read_bytes() == (ref / "detections.csv").read_bytes()
    with np.load(out / "map.npz") as a, np.load(ref / "map.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for name in a.files:  # the JSON header too
            np.testing.assert_array_equal(a[name], b[name])
    assert not (out / "checkpoint.npz").exists() and not (out / "checkpoint.store").exists()


class _Crash(Exception):
    pass


def _crash_at(monkeypatch, frame):
    """Make the detector die on ``frame`` (after the checkpoints before it were written)."""
    original = LoopClosureDetector.process

    def process(self, *a, frame_id=None, **kw):
        if frame_id == frame:
            raise _Crash(f"killed at frame {frame}")
        return original(self, *a, frame_id=frame_id, **kw)

    monkeypatch.setattr(LoopClosureDetector, "process", process)


def _crashed_run(monkeypatch, frame, argv):
    """``fabplace run ARGV`` killed on ``frame``; the detector is unpatched afterwards."""
    from fabplace.cli import main

    _crash_at(monkeypatch, frame)
    with pytest.raises(_Crash):
        main(["run", *argv])
    monkeypatch.undo()


def test_crash_then_resume_gives_the_uninterrupted_outputs(images, reference, tmp_path, monkeypatch):
    from fabplace.cli import main

    out = tmp_path / "run"
    _crashed_run(monkeypatch, 13, [str(images), "--out", str(out), "--checkpoint-every", "4", *RUN_ARGS])
    assert (out / "checkpoint.npz").is_file() and not (out / "detections.csv").exists()
    # a fresh start over an unfinished run is refused rather than silently discarding it
    with pytest.raises(SystemExit, match="unfinished run.*--resume"):
        main(["run", str(images), "--out", str(out), *RUN_ARGS])
    assert main(["run", str(images), "--out", str(out), "--resume", "--checkpoint-every", "4", *RUN_ARGS]) == 0
    _same_outputs(out, reference)


def test_resume_refuses_another_run(images, tmp_path, monkeypatch, capsys):
    from fabplace.cli import main

    out = tmp_path / "run"
    _crashed_run(monkeypatch, 9, [str(images), "--out", str(out), "--checkpoint-every", "3", *RUN_ARGS])
    fewer = tmp_path / "fewer"
    fewer.mkdir()
    for p in sorted(images.glob("*.png"))[:-1]:
        (fewer / p.name).symlink_to(p.resolve())
    cases = [
        ([str(fewer)], "another image list \\(20 images"),
        ([str(images), "--set", "loop_closure.threshold=0.9"], "other settings"),
        ([str(images), "--models-name", "bow"], "other models"),
    ]
    for argv, message in cases:
        capsys.readouterr()
        assert main(["run", *argv, "--out", str(out), "--resume", *RUN_ARGS]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and err.startswith("fabplace run: error:")
        assert __import__("re").search(message, err), err
    with pytest.raises(SystemExit, match="no checkpoint"):
        main(["run", str(images), "--out", str(tmp_path / "empty"), "--resume", *RUN_ARGS])
    with pytest.raises(SystemExit) as exc:  # argparse's usage error, exit 2
        main(["run", str(images), "--out", str(tmp_path / "neg"), "--checkpoint-every", "-1", *RUN_ARGS])
    assert exc.value.code == 2
    assert "--checkpoint-every: must be >= 0, got -1" in capsys.readouterr().err


def test_sigkill_at_random_moments_then_resume(images, reference, tmp_path):
    """A real `fabplace run` process killed with SIGKILL, then resumed: same outputs."""
    rng = np.random.default_rng(2024)
    cmd = [sys.executable, "-m", "fabplace", "run", str(images), "--checkpoint-every", "2", *RUN_ARGS]
    survived = 0
    for trial in range(3):
        out = tmp_path / f"trial{trial}"
        proc = subprocess.Popen(cmd + ["--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 120
        while not (out / "checkpoint.npz").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(float(rng.uniform(0.0, 0.6)))  # somewhere in the frames after the first checkpoint
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        if proc.returncode == -signal.SIGKILL:
            from fabplace.cli import main

            assert (out / "checkpoint.npz").is_file()  # killed after the first checkpoint
            assert main(["run", str(images), "--out", str(out), "--resume", "--checkpoint-every", "2",
                         *RUN_ARGS]) == 0
            survived += 1
        else:
            assert proc.returncode == 0  # it finished before the kill
        _same_outputs(out, reference)
    assert survived >= 2, f"only {survived} of 3 runs were killed before they finished"


def test_resume_keeps_the_reasons_of_skipped_frames(images, tmp_path, monkeypatch):
    from fabplace.cli import main

    bad = tmp_path / "with_bad"
    bad.mkdir()
    paths = sorted(images.glob("*.png"))
    for p in paths[:12]:
        (bad / p.name).symlink_to(p.resolve())
    (bad / (paths[3].stem + "_x.png")).write_bytes(b"not an image")  # sorts as frame 4
    args = ["--on-bad-image", "skip", "--checkpoint-every", "3", *RUN_ARGS]
    ref = tmp_path / "ref"
    assert main(["run", str(bad), "--out", str(ref), *args]) == 0
    text = (ref / "detections.csv").read_text()
    assert "skipped" in text and "_x.png" in text
    out = tmp_path / "run"
    _crashed_run(monkeypatch, 10, [str(bad), "--out", str(out), *args])
    assert main(["run", str(bad), "--out", str(out), "--resume", *args]) == 0
    _same_outputs(out, ref)


@pytest.mark.parametrize("map_cls", [FabMap, FabMap2])
def test_seeded_places_survive_the_state(tree, tmp_path, map_cls):
    frames, feats, descs = _route(5)
    seed = slice(0, 12)

    def seeded():
        det = LoopClosureDetector(map_cls(tree), **DETECTOR_KW)
        det.add_places(frames[seed], features=feats[seed], descriptors=descs[seed])
        return det

    ref_det = seeded()
    ref = _run(ref_det, frames, feats, descs, 12, len(frames))
    assert ref_det.fabmap.place_frames_[:12] == [[i] for i in range(-12, 0)]
    det = seeded()
    first = _run(det, frames, feats, descs, 12, 30)
    again = LoopClosureDetector.load_state(det.save_state(tmp_path / "s"), map_cls(tree))
    for a, b in zip(ref, first + _run(again, frames, feats, descs, 30, len(frames))):
        _same(a, b)
    ref_det.flush(keep=0), again.flush(keep=0)
    ref_det.fabmap.save(tmp_path / "a.npz"), again.fabmap.save(tmp_path / "b.npz")
    with np.load(tmp_path / "a.npz") as x, np.load(tmp_path / "b.npz") as y:
        for name in x.files:
            np.testing.assert_array_equal(x[name], y[name])
    with pytest.raises(ValueError, match="before the first frame"):
        again.add_places(frames[:2], features=feats[:2], descriptors=descs[:2])
    with pytest.raises(ValueError, match="one Features per seeded place"):
        LoopClosureDetector(map_cls(tree), geometric_verification=True).add_places(frames[:2])
