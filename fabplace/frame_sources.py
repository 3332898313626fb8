"""Frames from where robot data lives: image folders, video files, ROS 1 / ROS 2 bags and MCAP.

A *frame source* yields :class:`Frame` records one at a time, in capture order: a name, a
timestamp in seconds (None for image folders) and a way to get the pixels. Nothing but the
frame being handed out is held in memory, so a long bag or video costs no more RAM than a
short one. Pixels come out as the rest of fabplace takes them: ``uint8`` grey ``(H, W)`` or
RGB ``(H, W, 3)``, at their stored size; the encoder then applies the working-resolution
bound (``image.max_side``) to them as it does to image files.

Sources
-------
- :class:`FolderFrames`: image files (today's input); :meth:`Frame.load` gives the path, so
  the files are read exactly as before (JPEG DCT reduction included).
- :class:`VideoFrames`: anything ``cv2.VideoCapture`` opens; timestamp =
  ``CAP_PROP_POS_MSEC / 1000`` of the decoded frame.
- :class:`BagFrames`: ROS 1 ``.bag`` files and ROS 2 bag folders (SQLite ``.db3`` or MCAP
  storage), read with the pure-Python ``rosbags`` library (the ``[rosbag]`` extra). One
  topic of type ``sensor_msgs/msg/Image`` (encodings mono8, bgr8, rgb8, bgra8, rgba8, 8UC1,
  8UC3) or ``sensor_msgs/msg/CompressedImage`` (JPEG, PNG); 16-bit and float images (depth:
  16UC1, mono16, 32FC1, compressedDepth) are refused when the source is opened, before any
  work. Timestamp = the message's header stamp (the recording time when the stamp is zero,
  i.e. never set by the driver).

Every source takes ``every``: keep frames 0, N, 2N, ... of the stream. Frames of videos and
bags are named ``frame_000123`` after their position in the stream (before subsampling), so
a name says where to look in the recording.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from .exceptions import FabplaceError, ImageError

logger = logging.getLogger(__name__)

__all__ = [
    "VIDEO_SUFFIXES",
    "BAG_STORAGE_SUFFIXES",
    "ROSBAG_INSTALL_HINT",
    "FrameSourceError",
    "MissingExtraError",
    "Frame",
    "FrameSource",
    "FolderFrames",
    "VideoFrames",
    "BagFrames",
    "frame_name",
    "is_container",
    "open_container",
    "decode_image_message",
]

#: File endings taken for video files (anything else that is a file and not an image is
#: tried as a video too; these only decide what ``is_container`` answers without opening).
VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mkv", ".mov", ".webm", ".mpg", ".mpeg", ".m4v", ".wmv",
                            ".ts", ".ogv", ".flv"})
#: Storage files of a ROS 2 bag folder (the folder, which holds ``metadata.yaml``, is the bag).
BAG_STORAGE_SUFFIXES = frozenset({".db3", ".mcap"})
ROSBAG_INSTALL_HINT = "pip install 'fabplace[rosbag]'"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)
#: sensor_msgs/Image encodings read: channels and how they map to grey / RGB.
_ENCODINGS = {"mono8": (1, None), "8uc1": (1, None), "bgr8": (3, "bgr"), "8uc3": (3, "bgr"),
              "rgb8": (3, "rgb"), "bgra8": (4, "bgr"), "rgba8": (4, "rgb")}
_NOT_8BIT = ("16", "32", "64")  # 16UC1, mono16, 32FC1, 64FC1, bgr16, ...


class FrameSourceError(FabplaceError, ValueError):
    """A video or bag cannot be used as a frame source (missing, unreadable, wrong topic...)."""


class MissingExtraError(FrameSourceError):
    """An optional dependency a source needs is not installed (the message names the extra)."""


def frame_name(index: int) -> str:
    """The name of frame ``index`` of a video or bag: ``frame_000123``."""
    return f"frame_{int(index):06d}"


@dataclass(frozen=True)
class Frame:
    """One frame of a source.

    Attributes
    ----------
    index : int
        Position in the stream (the folder's sorted files, the video's frames, the topic's
        messages), counted before ``every`` subsampling.
    name : str
        The file name (folders) or :func:`frame_name` of ``index``.
    timestamp : float or None
        Seconds: the header stamp (bags), the stream position (videos); None for files.
    label : str
        Names the frame in messages: the file path, or ``"<recording> <name>"``.
    """

    index: int
    name: str
    timestamp: float | None
    label: str
    _loader: Callable[[], object] | None = field(default=None, repr=False, compare=False)

    def load(self):
        """What the encoder reads for this frame.

        Returns
        -------
        Path or ndarray of uint8, shape (H, W) or (H, W, 3)
            The image file (folders, read later at the working resolution), or the decoded
            pixels, grey or RGB, at their stored size (videos and bags).

        Raises
        ------
        ImageError
            The frame cannot be decoded (the message names it and says why).
        """
        if self._loader is None:
            raise ImageError(f"{self.label}: this frame was skipped without decoding (resumed run)")
        return self._loader()


class FrameSource:
    """Base class: an iterable of :class:`Frame` in capture order.

    Attributes
    ----------
    path : Path
        The folder, video file or bag.
    every : int
        Keep frames 0, every, 2 * every, ... of the stream.
    kind : str
        ``"folder"``, ``"video"`` or ``"bag"``.
    """

    kind = "frames"

    def __init__(self, path, *, every: int = 1):
        self.path = Path(path)
        self.every = _check_every(every)

    def frames(self, *, skip: int = 0) -> Iterator[Frame]:
        """Yield the kept frames, one at a time.

        Parameters
        ----------
        skip : int, default 0
            The first ``skip`` kept frames are yielded without their pixels (their
            :meth:`Frame.load` raises): a resumed run needs their names and timestamps only.

        Yields
        ------
        Frame
        """
        raise NotImplementedError

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def expected_count(self) -> int | None:
        """Number of frames the source will yield, when known without reading it (progress)."""
        return None

    def identity(self) -> dict:
        """What a checkpoint of a run over this source belongs to (JSON-ready).

        Returns
        -------
        dict
            ``images`` (a SHA-256 digest of the recording's name, size and the reading
            settings), ``n_images``, ``first_image`` and ``last_image`` (for messages).
        """
        st = self.path.stat()
        size = st.st_size if self.path.is_file() else sum(
            p.stat().st_size for p in sorted(self.path.iterdir()) if p.is_file())
        settings = {"kind": self.kind, "name": self.path.name, "size": int(size), "every": self.every,
                    **self._settings()}
        digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()
        return {"images": digest, "n_images": self.expected_count() or 0,
                "first_image": self.describe(), "last_image": ""}

    def _settings(self) -> dict:
        return {}

    def describe(self) -> str:
        """One line: the recording and how it is read."""
        return f"{self.path.name}" + (f" (every {self.every})" if self.every > 1 else "")


class FolderFrames(FrameSource):
    """Image files in the order given (e.g. a folder's sorted names).

    Parameters
    ----------
    paths : sequence of path-like
        The image files, in capture order.
    every : int, default 1
    """

    kind = "folder"

    def __init__(self, paths: Sequence, *, every: int = 1):
        self.paths = [Path(p) for p in paths][::_check_every(every)]
        super().__init__(self.paths[0].parent if self.paths else ".", every=every)

    def frames(self, *, skip: int = 0) -> Iterator[Frame]:
        for k, p in enumerate(self.paths):
            yield Frame(index=k * self.every, name=p.name, timestamp=None, label=str(p),
                        _loader=None if k < skip else (lambda p=p: p))

    def expected_count(self) -> int:
        return len(self.paths)


class VideoFrames(FrameSource):
    """The frames of a video file, through ``cv2.VideoCapture``.

    Parameters
    ----------
    path : path-like
        Any container and codec the installed OpenCV decodes.
    every : int, default 1

    Raises
    ------
    FrameSourceError
        The file is missing or OpenCV cannot open it.
    """

    kind = "video"

    def __init__(self, path, *, every: int = 1):
        super().__init__(path, every=every)
        if not self.path.is_file():
            raise FrameSourceError(f"{self.path}: no such video file")
        cap = self._open()
        self._count = int(cap.get(_cv2().CAP_PROP_FRAME_COUNT) or 0)  # from the header: an estimate
        cap.release()

    def _open(self):
        cv2 = _cv2()
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise FrameSourceError(f"{self.path}: OpenCV cannot open this file as a video (unknown "
                                   "container or codec, or not a video)")
        return cap

    def frames(self, *, skip: int = 0) -> Iterator[Frame]:
        cap = self._open()
        try:
            k = kept = 0
            while True:
                keep = k % self.every == 0
                if not keep or kept < skip:
                    # grab() demuxes and decodes but skips the colour conversion and the copy
                    if not cap.grab():
                        break
                    if keep:
                        yield Frame(index=k, name=frame_name(k), timestamp=_video_seconds(cap),
                                    label=f"{self.path.name} {frame_name(k)}")
                        kept += 1
                    k += 1
                    continue
                ok, bgr = cap.read()
                if not ok:
                    break
                rgb = _bgr_to_rgb(bgr)
                yield Frame(index=k, name=frame_name(k), timestamp=_video_seconds(cap),
                            label=f"{self.path.name} {frame_name(k)}", _loader=lambda rgb=rgb: rgb)
                kept += 1
                k += 1
            logger.debug("%s: %d frames read, %d kept", self.path, k, kept)
        finally:
            cap.release()

    def expected_count(self) -> int | None:
        return math.ceil(self._count / self.every) if self._count > 0 else None


def _video_seconds(cap) -> float:
    # after read()/grab() OpenCV reports the position of the frame just decoded
    return float(cap.get(_cv2().CAP_PROP_POS_MSEC)) / 1000.0


def _bgr_to_rgb(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3 and image.shape[2] >= 3:
        from .images import bgr_to_rgb  # here, not at import: images imports OpenCV

        return bgr_to_rgb(image)  # BGR(A) -> RGB, alpha dropped
    return np.ascontiguousarray(image[:, :, 0] if image.ndim == 3 else image)


class BagFrames(FrameSource):
    """The images of one topic of a ROS 1 bag, a ROS 2 bag or an MCAP recording.

    Parameters
    ----------
    path : path-like
        A ROS 1 ``.bag`` file, or a ROS 2 bag folder (``metadata.yaml`` with ``.db3`` or
        ``.mcap`` storage); a storage file inside such a folder stands for the folder.
    topic : str, optional
        A topic of type ``sensor_msgs/msg/Image`` or ``sensor_msgs/msg/CompressedImage``.
        May be omitted when the recording has exactly one image topic.
    every : int, default 1

    Raises
    ------
    MissingExtraError
        ``rosbags`` is not installed.
    FrameSourceError
        The recording cannot be read, has no image topic, the topic is missing, not an
        image topic or empty, or its images are not 8-bit (the message lists the image
        topics there are).
    """

    kind = "bag"

    def __init__(self, path, *, topic: str | None = None, every: int = 1):
        super().__init__(_bag_root(Path(path)), every=every)
        self._anyreader = _rosbags_reader()
        with self._reader() as reader:
            topics = {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}
            images = {t: v for t, v in topics.items() if v[0] in IMAGE_TYPES}
            listing = _topic_listing(images)
            if topic is None:
                if len(images) != 1:
                    raise FrameSourceError(
                        f"{self.path}: " + ("no image topic (sensor_msgs/Image or CompressedImage) in this "
                                            "recording" if not images else
                                            f"several image topics; choose one with --topic: {listing}"))
                topic = next(iter(images))
                logger.info("%s: reading the only image topic, %s", self.path, topic)
            elif topic not in topics:
                raise FrameSourceError(f"{self.path}: no topic {topic!r}; image topics: {listing or 'none'}")
            elif topic not in images:
                raise FrameSourceError(f"{self.path}: topic {topic!r} carries {topics[topic][0]}, not "
                                       f"images; image topics: {listing or 'none'}")
            self.topic = topic
            self.msgtype, self._count = images[topic]
            messages = self._messages(reader)
            first = next(messages, None)
            messages.close()  # before the reader closes under it
            if first is None or self._count == 0:
                raise FrameSourceError(f"{self.path}: topic {topic!r} holds no message; image topics: {listing}")
            # one encoding per topic in practice: a depth topic is refused now, not frame by frame
            refusal = _unsupported(reader.deserialize(first[2], self.msgtype), self.msgtype)
            if refusal:
                raise FrameSourceError(f"{self.path}: topic {topic!r}: {refusal}")

    def _reader(self):
        return _OpenedReader(self._anyreader, self.path)

    def _messages(self, reader):
        conns = [c for c in reader.connections if c.topic == self.topic]
        return reader.messages(connections=conns)

    def frames(self, *, skip: int = 0) -> Iterator[Frame]:
        with self._reader() as reader:
            kept = 0
            for k, (_, log_time, raw) in enumerate(self._messages(reader)):
                if k % self.every:
                    continue  # dropped by subsampling: not even deserialised
                msg = reader.deserialize(raw, self.msgtype)
                label = f"{self.path.name} {self.topic} {frame_name(k)}"
                load = None if kept < skip else (lambda msg=msg, label=label: _decode_or_raise(msg, self.msgtype, label))
                yield Frame(index=k, name=frame_name(k), timestamp=_stamp_seconds(msg, log_time), label=label,
                            _loader=load)
                kept += 1

    def expected_count(self) -> int:
        return math.ceil(self._count / self.every)

    def _settings(self) -> dict:
        return {"topic": self.topic}

    def describe(self) -> str:
        return f"{self.path.name} {self.topic}" + (f" (every {self.every})" if self.every > 1 else "")


class _OpenedReader:
    """``with`` over a rosbags AnyReader whose errors become one-line FrameSourceErrors."""

    def __init__(self, anyreader, path: Path):
        self._reader = anyreader([path])
        self._path = path

    def __enter__(self):
        try:
            self._reader.open()
        except Exception as exc:
            raise FrameSourceError(f"{self._path}: cannot read this recording ({_one_line(exc)})") from exc
        return self._reader

    def __exit__(self, *exc):
        self._reader.close()
        return False


def _rosbags_reader():
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as exc:
        raise MissingExtraError(f"reading ROS bags and MCAP needs the [rosbag] extra: {ROSBAG_INSTALL_HINT} "
                                f"({_one_line(exc)})") from None

    def make(paths):
        try:
            return AnyReader(paths)
        except Exception as exc:  # AnyReaderError, FileNotFoundError (no metadata.yaml)
            raise FrameSourceError(f"{paths[0]}: cannot read this recording ({_one_line(exc)})") from exc

    return make


def _bag_root(path: Path) -> Path:
    """The path rosbags opens: a ``.bag`` file or a ROS 2 bag folder."""
    if path.is_file() and path.suffix.lower() in BAG_STORAGE_SUFFIXES:
        if not (path.parent / "metadata.yaml").is_file():
            raise FrameSourceError(f"{path}: a {path.suffix} file is read as part of its ROS 2 bag folder, "
                                   f"but {path.parent} has no metadata.yaml; give the bag folder")
        return path.parent
    if not path.exists():
        raise FrameSourceError(f"{path}: no such bag file or folder")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise FrameSourceError(f"{path}: not a ROS 2 bag folder (no metadata.yaml)")
    return path


def _topic_listing(images: dict) -> str:
    return ", ".join(f"{t} ({v[0].rsplit('/', 1)[-1]}, {v[1]} messages)" for t, v in sorted(images.items()))


def _stamp_seconds(msg, log_time: int) -> float:
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    sec, nsec = (int(getattr(stamp, "sec", 0)), int(getattr(stamp, "nanosec", 0))) if stamp is not None else (0, 0)
    if sec == 0 and nsec == 0:  # never set by the driver: the time the recorder received it
        return log_time / 1e9
    return sec + nsec / 1e9


def _unsupported(msg, msgtype: str) -> str | None:
    """Why the images of this message cannot be read (None when they can)."""
    if msgtype == COMPRESSED_TYPE:
        fmt = str(msg.format)
        if "compresseddepth" in fmt.lower().replace(" ", ""):
            return f"compressed depth images ({fmt!r}) are 16-bit or float; fabplace reads 8-bit images"
        return None
    enc = str(msg.encoding).strip().lower()
    if enc in _ENCODINGS:
        return None
    if any(bits in enc for bits in _NOT_8BIT):
        return (f"encoding {msg.encoding!r} is a 16-bit, 32-bit or float image (depth?); fabplace reads "
                f"8-bit images ({', '.join(k for k in _ENCODINGS)})")
    return f"encoding {msg.encoding!r} is not supported; fabplace reads {', '.join(k for k in _ENCODINGS)}"


def decode_image_message(msg, msgtype: str) -> np.ndarray:
    """The pixels of a deserialised ``sensor_msgs`` Image or CompressedImage message.

    Parameters
    ----------
    msg : object
        With the fields of the message type (as rosbags deserialises it).
    msgtype : {"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"}

    Returns
    -------
    ndarray of uint8, shape (height, width) or (height, width, 3)
        Grey for mono8 / 8UC1 (and grey compressed images), RGB otherwise (alpha dropped).

    Raises
    ------
    ImageError
        Unsupported encoding (16-bit or float depth included), a data array shorter than
        ``height * step``, or compressed bytes OpenCV cannot decode.
    """
    refusal = _unsupported(msg, msgtype)
    if refusal:
        raise ImageError(refusal)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if msgtype == COMPRESSED_TYPE:
        cv2 = _cv2()
        image = cv2.imdecode(data, cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH) if data.size else None
        if image is None:
            raise ImageError(f"OpenCV could not decode the compressed image (format {msg.format!r}, "
                             f"{data.size} bytes)")
        if image.dtype != np.uint8:
            raise ImageError(f"the compressed image is {image.dtype} (16-bit or float); fabplace reads 8-bit images")
        return _bgr_to_rgb(image)
    channels, order = _ENCODINGS[str(msg.encoding).strip().lower()]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ImageError(f"image of size {w}x{h}")
    if step < w * channels or data.size < h * step:
        raise ImageError(f"{msg.encoding} image {w}x{h}: step {step} and {data.size} data bytes are too "
                         f"few (need step >= {w * channels} and height * step bytes)")
    rows = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if channels == 1:
        return np.ascontiguousarray(rows[:, :, 0])
    if order == "bgr":
        return np.ascontiguousarray(rows[:, :, 2::-1])
    return np.ascontiguousarray(rows[:, :, :3])


def _decode_or_raise(msg, msgtype: str, label: str) -> np.ndarray:
    try:
        return decode_image_message(msg, msgtype)
    except ImageError as exc:
        raise ImageError(f"{label}: {exc}") from exc


def is_container(path) -> bool:
    """True for a video file or a bag (file, ROS 2 bag folder or its storage file)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    suffix = p.suffix.lower()
    return suffix == ".bag" or suffix in BAG_STORAGE_SUFFIXES or suffix in VIDEO_SUFFIXES


def open_container(path, *, topic: str | None = None, every: int = 1) -> FrameSource:
    """A :class:`BagFrames` or :class:`VideoFrames` for ``path``.

    Parameters
    ----------
    path : path-like
        A ``.bag`` file, a ROS 2 bag folder (or its ``.db3`` / ``.mcap``), or a video file.
    topic : str, optional
        Bags only.
    every : int, default 1

    Raises
    ------
    FrameSourceError
        ``topic`` given for a video, or any reason the source cannot be opened.
    """
    p = Path(path)
    if p.suffix.lower() == ".bag" or p.suffix.lower() in BAG_STORAGE_SUFFIXES or p.is_dir():
        return BagFrames(p, topic=topic, every=every)
    if topic is not None:
        raise FrameSourceError(f"{p}: --topic is for ROS bags and MCAP recordings; a video has one stream")
    return VideoFrames(p, every=every)


def _check_every(every) -> int:
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise FrameSourceError(f"every must be a whole number of frames >= 1 (1 = keep all), got {every!r}")
    return int(every)


def _cv2():
    import cv2  # heavy: imported when a video or compressed image is read

    return cv2


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__

