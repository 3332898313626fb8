"""Reading frames ahead in a background thread (``encode_frames(prefetch=N)``, ``image.prefetch``).

Prefetching moves only *when* an image is decoded: every yield, every skipped image and its
reason, and the downscaled list must equal the run without it; the source is read at most
N + 1 frames ahead of the consumer; closing the run early leaves no thread behind.
"""
from __future__ import annotations

import csv
import threading
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace.cli import main
from fabplace.evaluation.protocol import encode_frames
from fabplace.exceptions import ImageError
from fabplace.frame_sources import FolderFrames
from fabplace.training import load_models

from helpers import demo_revisit_folder

DEMO = Path(str(resources.files("fabplace") / "data" / "demo" / "images"))


@pytest.fixture(scope="module")
def encoder():
    return load_models(None, "default").encoder


def _folder_with_bad_images(tmp_path: Path) -> Path:
    """Eight demo frames, one of them a big one (downscaled), with a corrupt and an empty file."""
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    paths = sorted(DEMO.glob("*.png"))[:8]
    for p in paths:
        (folder / p.name).symlink_to(p)
    big = cv2.resize(cv2.imread(str(paths[0])), None, fx=8, fy=8)  # > image.max_side
    cv2.imwrite(str(folder / (paths[2].stem + "_big.png")), big)
    (folder / (paths[3].stem + "_corrupt.png")).write_bytes(b"\x89PNG not really")
    (folder / (paths[5].stem + "_empty.png")).write_bytes(b"")
    return folder


def _encode_all(encoder, items, **kw):
    skipped, downscaled = {}, []
    out = list(encode_frames(encoder, items, skipped=skipped, downscaled=downscaled, **kw))
    return out, skipped, downscaled


def _same(a, b):
    assert len(a) == len(b)
    for (bits_a, feats_a, desc_a), (bits_b, feats_b, desc_b) in zip(a, b):
        if bits_a is None:
            assert bits_b is None and feats_b is None
            continue
        np.testing.assert_array_equal(bits_a, bits_b)
        np.testing.assert_array_equal(feats_a.keypoints, feats_b.keypoints)
        np.testing.assert_array_equal(feats_a.descriptors, feats_b.descriptors)
        assert (desc_a is None) == (desc_b is None)


@pytest.mark.parametrize("prefetch", [1, 3])
@pytest.mark.parametrize("start", [0, 2])
def test_prefetching_changes_no_yield_no_skip_and_no_reason(encoder, tmp_path, prefetch, start):
    folder = _folder_with_bad_images(tmp_path)
    paths = sorted(folder.iterdir())
    plain = _encode_all(encoder, paths, on_bad_image="skip", start=start)
    ahead = _encode_all(encoder, paths, on_bad_image="skip", start=start, prefetch=prefetch)
    _same(plain[0], ahead[0])
    assert plain[1] == ahead[1] and len(plain[1]) == 2  # the corrupt and the empty file
    assert plain[2] == ahead[2] and len(plain[2]) == 1  # the big one was shrunk
    # frames of a folder source (Frame objects, read through Frame.load) too
    frames = list(FolderFrames(paths).frames())
    _same(plain[0], _encode_all(encoder, frames, on_bad_image="skip", start=start, prefetch=prefetch)[0])


def test_a_bad_image_read_ahead_raises_the_same_one_line_error(encoder, tmp_path):
    folder = _folder_with_bad_images(tmp_path)
    paths = sorted(folder.iterdir())
    errors = []
    for prefetch in (0, 2):
        with pytest.raises(ImageError) as info:
            list(encode_frames(encoder, paths, prefetch=prefetch))
        errors.append(str(info.value))
    assert errors[0] == errors[1] and "_corrupt.png" in errors[0] and "\n" not in errors[0]


def test_the_source_is_read_at_most_prefetch_plus_one_frames_ahead(encoder):
    paths = sorted(DEMO.glob("*.png"))[:10]
    pulled = []

    def source():
        for p in paths:
            pulled.append(p)
            yield p

    frames = encode_frames(encoder, source(), prefetch=2)
    for k, _ in enumerate(frames):
        assert len(pulled) <= k + 1 + 2
    assert len(pulled) == len(paths)


def _decoding_threads():
    return {t for t in threading.enumerate() if t.name.startswith("fabplace-decode")}


def test_closing_early_leaves_no_decoding_thread(encoder):
    paths = sorted(DEMO.glob("*.png"))[:10]
    before = _decoding_threads()
    frames = encode_frames(encoder, paths, prefetch=2)
    next(frames)
    ours = _decoding_threads() - before
    assert ours
    frames.close()
    assert not any(t.is_alive() for t in ours)


def test_an_error_ends_the_decoding_thread_even_while_its_traceback_is_kept(encoder, tmp_path):
    """The caller keeping the exception (pytest's ExceptionInfo, a logged traceback) keeps the
    generator's frame alive; the read-ahead thread must end with the error all the same."""
    paths = sorted(_folder_with_bad_images(tmp_path).iterdir())
    before = _decoding_threads()
    with pytest.raises(ImageError) as kept:
        for _ in encode_frames(encoder, paths, prefetch=2):
            ours = _decoding_threads() - before
    assert ours and kept.value is not None
    assert not any(t.is_alive() for t in ours)


def test_negative_prefetch_is_refused(encoder):
    with pytest.raises(ValueError, match="prefetch"):
        next(encode_frames(encoder, sorted(DEMO.glob("*.png"))[:2], prefetch=-1))


def test_fabplace_run_gives_the_same_detections_with_and_without_prefetching(tmp_path):
    (tmp_path / "frames").mkdir()
    folder = demo_revisit_folder(tmp_path / "frames", 12)
    rows = []
    for prefetch in (0, 1):
        out = tmp_path / f"out{prefetch}"
        assert main(["run", str(folder), "--out", str(out), "-q", "--window", "3",
                     "--set", f"image.prefetch={prefetch}"]) == 0
        with open(out / "detections.csv") as f:
            rows.append(list(csv.DictReader(f)))
    assert rows[0] == rows[1] and len(rows[0]) == 24
    assert any(r["accepted"] == "True" for r in rows[0])  # loop closures happened


def test_the_prefetch_setting_is_not_part_of_a_runs_fingerprint():
    """It changes the speed, never the results: a run may resume with another value (and a
    checkpoint made before the key existed still matches), while a decisive key still counts."""
    from fabplace.config import resolve_config
    from fabplace.evaluation.protocol import run_fingerprint

    models = load_models(None, "default")
    paths = sorted(DEMO.glob("*.png"))[:3]
    base = run_fingerprint(paths, models, resolve_config([]))
    assert run_fingerprint(paths, models, resolve_config(["image.prefetch=0"])) == base
    old = resolve_config([])
    del old["image"]["prefetch"]
    assert run_fingerprint(paths, models, old) == base
    assert run_fingerprint(paths, models, resolve_config(["image.max_side=800"]))["config"] != base["config"]


class _Crash(Exception):
    pass


def test_a_run_resumes_with_another_prefetch_and_ends_as_one_run(tmp_path, monkeypatch):
    from fabplace.loop_closure import LoopClosureDetector

    (tmp_path / "frames").mkdir()
    folder = demo_revisit_folder(tmp_path / "frames", 8)
    ref, out = tmp_path / "ref", tmp_path / "out"
    common = ["--window", "3", "-q", "--checkpoint-every", "4"]
    assert main(["run", str(folder), "--out", str(ref), *common]) == 0
    original = LoopClosureDetector.process

    def process(self, *a, frame_id=None, **kw):  # the run dies at frame 10
        if frame_id == 10:
            raise _Crash("killed")
        return original(self, *a, frame_id=frame_id, **kw)

    monkeypatch.setattr(LoopClosureDetector, "process", process)
    with pytest.raises(_Crash):
        main(["run", str(folder), "--out", str(out), *common, "--set", "image.prefetch=0"])
    monkeypatch.undo()
    assert main(["run", str(folder), "--out", str(out), *common, "--resume", "--set", "image.prefetch=2"]) == 0
    assert (out / "detections.csv").read_bytes() == (ref / "detections.csv").read_bytes()
