"""Frame rate of an online run, against OpenCV's extraction alone on the same frames.

``fabplace run IMAGES --out DIR`` writes ``DIR/summary.json`` from this module: the end-to-end
time of every frame (decode + encode + FAB-MAP + verification, the detector's whole
``process``), and, measured in the same run, the time OpenCV alone takes to detect and describe
the keypoints of a bounded, evenly spaced sample of the same frames with the same detector at
the same working resolution, each sampled frame right after its own pipeline
(:class:`ExtractionTimer`). Their ratio says how much the place recognition costs on top of
the feature extraction any visual pipeline pays anyway.

:class:`FrameClock` watches the two ends of the lazy frame pipeline of
:func:`fabplace.evaluation.protocol.run_frames`: :meth:`FrameClock.watch_source` sees the frames
as the source hands them out (and keeps the sampled ones), :meth:`FrameClock.watch_results`
sees each encoded frame leave for the detector and come back, so one frame's time runs from
asking the pipeline for it to asking for the next one.
"""
from __future__ import annotations

import logging
import time
from typing import Callable, Iterable, Iterator

import numpy as np

from ..images import to_grey

logger = logging.getLogger(__name__)

__all__ = ["DEFAULT_SAMPLE", "ExtractionTimer", "FrameClock", "opencv_detector", "time_extraction",
           "timing_summary"]

#: Frames of the extraction-only sample (at most): enough for a stable median, a bounded cost.
DEFAULT_SAMPLE = 50


def opencv_detector(extractor):
    """The bare OpenCV detector of a fabplace extractor, with the same settings.

    Parameters
    ----------
    extractor : SiftExtractor or OrbExtractor

    Returns
    -------
    cv2.Feature2D
        ``cv2.ORB`` or ``cv2.SIFT``; its ``detectAndCompute`` gives the keypoints and
        descriptors ``extractor.extract`` wraps (tests/test_run_summary.py checks they are equal).

    Raises
    ------
    ValueError
        An extractor other than ``"orb"`` or ``"sift"``.
    """
    import cv2

    p = extractor.get_params()
    if extractor.name == "orb":
        return cv2.ORB_create(nfeatures=int(p["n_features"]), scaleFactor=float(p["scale_factor"]),
                              nlevels=int(p["n_levels"]), edgeThreshold=int(p["edge_threshold"]), firstLevel=0,
                              WTA_K=2, scoreType=cv2.ORB_HARRIS_SCORE, patchSize=int(p["patch_size"]),
                              fastThreshold=int(p["fast_threshold"]))
    if extractor.name == "sift":
        return cv2.SIFT_create(nfeatures=int(p["n_features"]), nOctaveLayers=int(p["n_octave_layers"]),
                               contrastThreshold=float(p["contrast_threshold"]),
                               edgeThreshold=float(p["edge_threshold"]), sigma=float(p["sigma"]))
    raise ValueError(f"no bare OpenCV detector for extractor {extractor.name!r}; expected 'orb' or 'sift'")


def detector_input(extractor, image: np.ndarray) -> np.ndarray:
    """The grey pixels the extractor detects on: ``image`` in grey, upsampled as it would be.

    Parameters
    ----------
    extractor : SiftExtractor or OrbExtractor
    image : ndarray of uint8, shape (H, W) or (H, W, 3)
        At the working resolution (RGB or grey).

    Returns
    -------
    ndarray of uint8, shape (f * H, f * W)
        ``f = extractor.upsample_factor``: small images are detected on an integer upsample.
    """
    import cv2

    grey = to_grey(image)
    factor = extractor.upsample_factor(grey.shape)
    if factor > 1:
        grey = cv2.resize(grey, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)
    return grey


def time_extraction(extractor, images: Iterable[np.ndarray]) -> np.ndarray:
    """Seconds OpenCV alone takes to detect and describe the keypoints of each image.

    Only ``detectAndCompute`` is timed: the grey conversion and any upsample are done
    before the clock starts, and one untimed call first warms OpenCV up (its first call
    allocates the pyramid buffers).

    Parameters
    ----------
    extractor : SiftExtractor or OrbExtractor
    images : iterable of ndarray of uint8, shape (H, W) or (H, W, 3)
        At the working resolution.

    Returns
    -------
    ndarray of float64, shape (n_images,)
    """
    timer = ExtractionTimer(extractor)
    return np.array([timer(img) for img in images], dtype=np.float64)


class ExtractionTimer:
    """Seconds OpenCV alone takes to detect and describe one image, as :func:`time_extraction`.

    One bare detector serves every call; the first call also runs it once untimed (its first
    run allocates the pyramid buffers).

    Parameters
    ----------
    extractor : SiftExtractor or OrbExtractor
    """

    def __init__(self, extractor):
        self.extractor = extractor
        self.detector = opencv_detector(extractor)
        self._warm = False

    def __call__(self, image: np.ndarray) -> float:
        """Seconds of ``detectAndCompute`` on ``image`` (grey conversion and upsample untimed)."""
        grey = detector_input(self.extractor, image)
        if not self._warm:
            self.detector.detectAndCompute(grey, None)
            self._warm = True
        t0 = time.perf_counter()
        self.detector.detectAndCompute(grey, None)
        return time.perf_counter() - t0


class FrameClock:
    """Times the frames of one online run and keeps an evenly spaced sample of them.

    Parameters
    ----------
    load : callable
        ``load(frame)`` -> ndarray of uint8 at the working resolution: how the sampled frames
        are read for the extraction-only baseline (called outside the timed windows).
    total : int, optional
        Number of frames this run will process, when known: the sample is then ``n_sample``
        indices spread evenly over them (``numpy.linspace``). Unknown: every ``stride``-th
        frame, the stride doubling whenever more than ``n_sample`` are kept, so the sample
        stays evenly spaced and bounded on a stream of any length.
    n_sample : int, default :data:`DEFAULT_SAMPLE`
        At most this many frames are kept (each as its working-resolution pixels).
    baseline : callable, optional
        ``baseline(image) -> seconds`` (e.g. an :class:`ExtractionTimer`): each sampled frame
        is timed by it at once, right after the frame's own pipeline and outside its timed
        window, and only the seconds are kept (``baseline_seconds``), not the pixels. The two
        figures are then taken under the same host load: between an online pass and a
        baseline pass after it the host's speed drifted by 20-40 % here.

    Attributes
    ----------
    seconds : list of float
        End-to-end seconds of each frame the detector processed (skipped frames excluded).
    sample : dict of int to ndarray
        Frame number (0 = this run's first) -> working-resolution pixels (without ``baseline``).
    baseline_seconds : dict of int to float
        Frame number -> ``baseline``'s seconds (with ``baseline``).
    """

    def __init__(self, load: Callable, *, total: int | None = None, n_sample: int = DEFAULT_SAMPLE,
                 baseline: Callable | None = None):
        if int(n_sample) < 1:
            raise ValueError(f"n_sample must be >= 1 frame, got {n_sample}")
        self.load = load
        self.baseline = baseline
        self.baseline_seconds: dict[int, float] = {}
        self.n_sample = int(n_sample)
        self.total = None if total is None or int(total) <= 0 else int(total)
        self._wanted = (None if self.total is None else
                        set(np.unique(np.linspace(0, self.total - 1, min(self.n_sample, self.total)).round()
                                      .astype(int)).tolist()))
        self.stride = 1
        self.seconds: list[float] = []
        self.n_skipped = 0
        self.sample: dict[int, np.ndarray] = {}
        self._pending: dict[int, object] = {}
        self._untimed = 0.0

    def _wants(self, k: int) -> bool:
        return k in self._wanted if self._wanted is not None else k % self.stride == 0

    def watch_source(self, frames: Iterable, *, skip: int = 0) -> Iterator:
        """Pass the source's frames on, noting the ones to sample (their pixels are read later).

        Parameters
        ----------
        frames : iterable of Frame
        skip : int, default 0
            The first ``skip`` frames are passed on unseen: a resumed run reads them for their
            names only, and the frame numbers of the sample start after them.
        """
        for n, frame in enumerate(frames):
            k = n - int(skip)
            if k >= 0 and self._wants(k):
                self._pending[k] = frame
            yield frame

    def watch_results(self, items: Iterable[tuple]) -> Iterator[tuple]:
        """Pass the encoded frames on, timing each from asking for it to asking for the next.

        Items whose bits are None (skipped frames) are passed on but not timed.
        """
        it = iter(items)
        k = 0
        while True:
            t0 = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                return
            yield item
            elapsed = time.perf_counter() - t0 - self._untimed
            self._untimed = 0.0
            if item[0] is None:
                self.n_skipped += 1
                self._pending.pop(k, None)
            else:
                self.seconds.append(elapsed)
                self._keep(k)
            k += 1

    def untimed(self, fn: Callable) -> Callable:
        """``fn`` wrapped so that the time it takes is left out of the current frame's time
        (e.g. saving a checkpoint, which is bookkeeping, not place recognition)."""
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self._untimed += time.perf_counter() - t0
        return call

    def _keep(self, k: int) -> None:
        # read outside the frame's timed window; the frame itself (maybe a full-size decoded
        # video frame) is dropped at once, so memory stays at n_sample small images
        frame = self._pending.pop(k, None)
        if frame is None or not self._wants(k):  # the stride may have grown since it was seen
            return
        try:
            image = self.load(frame)
            if self.baseline is None:
                self.sample[k] = image
            else:  # timed now, right after the frame's own pipeline; the pixels are dropped
                self.baseline_seconds[k] = float(self.baseline(image))
        except Exception as exc:  # the run already encoded it; a baseline frame less is no error
            logger.warning("extraction baseline: frame %d could not be re-read (%s)", k, exc)
        if self._wanted is None and len(self.sample) + len(self.baseline_seconds) > self.n_sample:
            self.stride *= 2
            self.sample = {j: img for j, img in self.sample.items() if j % self.stride == 0}
            self.baseline_seconds = {j: t for j, t in self.baseline_seconds.items() if j % self.stride == 0}
            self._pending = {j: f for j, f in self._pending.items() if j % self.stride == 0}


def timing_summary(seconds, extract_seconds) -> dict:
    """The speed figures of ``summary.json``.

    Parameters
    ----------
    seconds : array-like of float, shape (n_frames,)
        End-to-end seconds per processed frame.
    extract_seconds : array-like of float, shape (n_sample,)
        OpenCV's extraction-only seconds on the sampled frames (:func:`time_extraction`).

    Returns
    -------
    dict
        ``n_timed_frames``, ``frames_per_second`` (= 1000 / mean ms), ``ms_per_frame``
        (``{"median", "mean"}``), ``extract_ms_per_frame`` (median), ``extract_sample_frames``
        and ``end_to_end_over_extract`` (median over median); None where there is no frame.
    """
    ms = 1e3 * np.asarray(seconds, dtype=float)
    ex = 1e3 * np.asarray(extract_seconds, dtype=float)
    mean = float(ms.mean()) if ms.size else None
    median = float(np.median(ms)) if ms.size else None
    ex_median = float(np.median(ex)) if ex.size else None
    return {
        "n_timed_frames": int(ms.size),
        "frames_per_second": 1e3 / mean if mean else None,
        "ms_per_frame": {"median": median, "mean": mean},
        "extract_ms_per_frame": ex_median,
        "extract_sample_frames": int(ex.size),
        "end_to_end_over_extract": median / ex_median if median is not None and ex_median else None,
    }
