"""`fabplace run IMAGES --out DIR` writes summary.json: the end-to-end frame rate, and OpenCV's
extraction-only time on a sample of the same frames, measured in the same run."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.cli import main
from fabplace.evaluation import frame_timing
from fabplace.evaluation.frame_timing import (FrameClock, detector_input, opencv_detector, time_extraction,
                                              timing_summary)
from fabplace.features import make_extractor
from helpers import SHARED_DATA, lip6_image

LIP6 = SHARED_DATA / "lip6-outdoor" / "images"


@pytest.fixture
def lip6_frames(tmp_path):
    """A folder with the first 20 lip6-outdoor frames (links, no copies)."""
    if not LIP6.is_dir():
        pytest.skip(f"shared dataset not found at {LIP6}")
    folder = tmp_path / "frames"
    folder.mkdir()
    for p in sorted(LIP6.iterdir())[:20]:
        (folder / p.name).symlink_to(p)
    return folder


def test_run_writes_a_consistent_summary(lip6_frames, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(lip6_frames), "--out", str(out), "--json", "-q"]) == 0
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads((out / "summary.json").read_text())  # valid JSON (no NaN: allow_nan=False)
    assert printed["summary"] == summary
    assert printed["outputs"]["summary"] == str(out / "summary.json")
    assert summary["n_frames"] == summary["n_timed_frames"] == printed["n_frames"] == 20
    assert summary["extractor"] == "sift"  # the shipped default bundle
    ms = summary["ms_per_frame"]
    for value in (summary["frames_per_second"], ms["median"], ms["mean"], summary["extract_ms_per_frame"],
                  summary["end_to_end_over_extract"]):
        assert isinstance(value, float) and math.isfinite(value) and value > 0
    assert summary["frames_per_second"] == pytest.approx(1000.0 / ms["mean"])
    assert summary["end_to_end_over_extract"] == pytest.approx(ms["median"] / summary["extract_ms_per_frame"])
    # every frame is sampled when there are fewer than the bound
    assert summary["extract_sample_frames"] == 20 <= frame_timing.DEFAULT_SAMPLE
    # end to end includes the extraction, and decoding, words, FAB-MAP and verification on top
    assert summary["extract_ms_per_frame"] < ms["median"]


def test_checkpoint_saving_is_left_out_of_the_frame_time(lip6_frames, tmp_path, monkeypatch):
    """A run with checkpoints still writes a full summary; its frame times do not hold the saving."""
    import fabplace.evaluation.protocol as protocol

    real_save = protocol.save_run_checkpoint

    def slow_save(*args, **kwargs):
        import time

        time.sleep(0.15)
        return real_save(*args, **kwargs)

    monkeypatch.setattr(protocol, "save_run_checkpoint", slow_save)
    out = tmp_path / "out"
    assert main(["run", str(lip6_frames), "--out", str(out), "--checkpoint-every", "1", "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_timed_frames"] == 20
    # a checkpoint after every frame: counted, they would put every frame above 150 ms
    assert summary["ms_per_frame"]["median"] < 150


@pytest.mark.parametrize("name, params", [("orb", {}), ("orb", {"n_features": 1000, "fast_threshold": 10}),
                                          ("sift", {}), ("sift", {"n_features": 300})])
def test_the_bare_opencv_detector_is_the_extractors(name, params):
    """The baseline times the very detector the run uses: same keypoints, same descriptors."""
    extractor = make_extractor(name, **params)
    for image in (lip6_image(0), lip6_image(7)[::4, ::4]):  # the second is upsampled (min_side)
        mine = extractor.extract(image)
        keypoints, descriptors = opencv_detector(extractor).detectAndCompute(detector_input(extractor, image), None)
        factor = extractor.upsample_factor(image.shape)
        assert mine.n == len(keypoints) > 0
        np.testing.assert_array_equal(mine.descriptors, descriptors)
        pts = np.array([k.pt for k in keypoints], dtype=np.float32) / factor
        np.testing.assert_allclose(mine.keypoints[:, :2], pts, rtol=1e-6)


def test_time_extraction_times_each_image():
    extractor = make_extractor("orb")
    seconds = time_extraction(extractor, [lip6_image(0), lip6_image(1), lip6_image(2)])
    assert seconds.shape == (3,) and np.all(seconds > 0)
    assert time_extraction(extractor, []).shape == (0,)


def test_opencv_detector_refuses_an_unknown_extractor():
    class Other:
        name = "surf"

        def get_params(self):
            return {}

    with pytest.raises(ValueError, match="no bare OpenCV detector for extractor 'surf'"):
        opencv_detector(Other())


def _drive(clock: FrameClock, n: int, skip: int = 0, bad=frozenset()):
    """Push n frames (and ``skip`` resumed ones before them) through both ends of the clock."""
    import itertools

    # lazy, as encode_frames is: one frame in flight (the resumed ones are passed over first)
    source = clock.watch_source((f"frame{k}" for k in range(-skip, n)), skip=skip)
    encoded = ((None if k in bad else np.ones(1), None, None)
               for k, _ in enumerate(itertools.islice(source, skip, None)))
    return list(clock.watch_results(encoded))


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 400), n_sample=st.integers(1, 60), known=st.booleans(), skip=st.integers(0, 3))
def test_the_sample_is_bounded_and_evenly_spaced(n, n_sample, known, skip):
    clock = FrameClock(lambda frame: frame, total=n if known else None, n_sample=n_sample)
    assert len(_drive(clock, n, skip=skip)) == n
    keys = sorted(clock.sample)
    assert 1 <= len(keys) <= min(n, n_sample)
    assert keys[0] == 0 and all(clock.sample[k] == f"frame{k}" for k in keys)  # the frames themselves
    if known:  # exactly the linspace indices
        expected = np.unique(np.linspace(0, n - 1, min(n_sample, n)).round().astype(int))
        np.testing.assert_array_equal(keys, expected)
    else:  # one stride, every multiple of it, and never fewer than half the bound (when possible)
        assert np.all(np.diff(keys) == clock.stride)
        assert keys == list(range(0, n, clock.stride))
        assert len(keys) >= min(n, (n_sample + 1) // 2)


def test_skipped_frames_are_not_timed_nor_sampled():
    clock = FrameClock(lambda frame: frame, total=10, n_sample=10)
    _drive(clock, 10, bad={0, 4})
    assert len(clock.seconds) == 8 and clock.n_skipped == 2
    assert sorted(clock.sample) == [1, 2, 3, 5, 6, 7, 8, 9]


def test_a_frame_that_cannot_be_reread_is_left_out_of_the_sample(caplog):
    def load(frame):
        if frame == "frame3":
            raise OSError("gone")
        return frame

    clock = FrameClock(load, total=5, n_sample=5)
    _drive(clock, 5)
    assert sorted(clock.sample) == [0, 1, 2, 4] and "frame 3 could not be re-read" in caplog.text


def test_a_frame_time_spans_fetch_and_processing_but_not_untimed_work(monkeypatch):
    """A fake clock: each frame costs 2 ticks to fetch and 3 to process; the checkpoint 100."""
    now = [0.0]
    monkeypatch.setattr(frame_timing.time, "perf_counter", lambda: now[0])

    def encoded():
        for _ in range(4):
            now[0] += 2.0
            yield np.ones(1), None, None

    clock = FrameClock(lambda frame: frame, total=4)
    checkpoint = clock.untimed(lambda: now.__setitem__(0, now[0] + 100.0))
    for k, _item in enumerate(clock.watch_results(encoded())):
        now[0] += 3.0
        if k == 1:
            checkpoint()
    assert clock.seconds == [5.0, 5.0, 5.0, 5.0]


def test_frame_clock_refuses_an_empty_sample():
    with pytest.raises(ValueError, match="n_sample must be >= 1"):
        FrameClock(lambda frame: frame, n_sample=0)


@settings(max_examples=50, deadline=None)
@given(seconds=st.lists(st.floats(1e-4, 2.0), min_size=1, max_size=40),
       extract=st.lists(st.floats(1e-4, 2.0), min_size=0, max_size=40))
def test_timing_summary_matches_its_definitions(seconds, extract):
    s = timing_summary(seconds, extract)
    total = sum(seconds)
    assert s["n_timed_frames"] == len(seconds) and s["extract_sample_frames"] == len(extract)
    assert s["frames_per_second"] == pytest.approx(len(seconds) / total)  # frames over wall time
    assert s["ms_per_frame"]["mean"] == pytest.approx(1e3 * total / len(seconds))
    ordered = sorted(seconds)
    mid = len(ordered) // 2
    median = ordered[mid] if len(ordered) % 2 else (ordered[mid - 1] + ordered[mid]) / 2
    assert s["ms_per_frame"]["median"] == pytest.approx(1e3 * median)
    if extract:
        assert s["end_to_end_over_extract"] == pytest.approx(median / float(np.median(extract)))
    else:
        assert s["extract_ms_per_frame"] is None and s["end_to_end_over_extract"] is None
    json.dumps(s, allow_nan=False)


def test_timing_summary_of_no_frame_is_empty_not_nan():
    s = timing_summary([], [])
    assert s["frames_per_second"] is None and s["ms_per_frame"] == {"median": None, "mean": None}
    json.dumps(s, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 300), n_sample=st.integers(1, 40), known=st.booleans())
def test_the_interleaved_baseline_times_each_sampled_frame_right_after_it(n, n_sample, known):
    """With ``baseline``, each sampled frame is timed once its own result has been taken and
    before the next frame is asked for; only seconds are kept, over the same sample."""
    events = []
    plain = FrameClock(lambda frame: frame, total=n if known else None, n_sample=n_sample)
    _drive(plain, n)

    def baseline(image):
        events.append(("baseline", image))
        return 0.001 * int(image[5:])

    clock = FrameClock(lambda frame: frame, total=n if known else None, n_sample=n_sample, baseline=baseline)
    source = clock.watch_source(f"frame{k}" for k in range(n))

    def encoded():
        for k, frame in enumerate(source):
            events.append(("asked", frame))
            yield np.ones(1), None, None

    for k, _ in enumerate(clock.watch_results(encoded())):
        events.append(("done", f"frame{k}"))
    assert clock.sample == {}
    assert sorted(clock.baseline_seconds) == sorted(plain.sample)  # the same frames
    assert all(clock.baseline_seconds[k] == 0.001 * k for k in clock.baseline_seconds)
    for i, (what, frame) in enumerate(events):
        if what == "baseline":  # after the frame's result, before the next frame was asked for
            assert events[i - 1] == ("done", frame)
            assert i + 1 == len(events) or events[i + 1][0] == "asked"


def test_extraction_timer_times_opencv_alone_after_one_warm_up(monkeypatch):
    calls = []
    timer = frame_timing.ExtractionTimer(make_extractor("orb", n_features=50))
    real = timer.detector

    class Spy:
        def detectAndCompute(self, grey, mask):
            calls.append(grey.shape)
            return real.detectAndCompute(grey, mask)

    timer.detector = Spy()
    image = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    seconds = [timer(image), timer(image)]
    assert all(s > 0 for s in seconds)
    assert len(calls) == 3  # one warm-up, then one timed call each
    assert calls[0] == frame_timing.detector_input(timer.extractor, image).shape
