"""Frames from videos, ROS 1 bags, ROS 2 bags and MCAP: `fabplace run` / `evaluate` equal the frame folder.

The recordings are written here with rosbags' own writers and cv2.VideoWriter from 24 frames
of lip6-outdoor (frames 0-11 and their revisit 460-471, so loops are found). Skipped with a
reason when the shared data or the [rosbag] extra is absent.
"""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from helpers import SHARED_DATA

from fabplace.exceptions import ImageError
from fabplace.frame_sources import (
    BagFrames,
    FrameSourceError,
    MissingExtraError,
    VideoFrames,
    decode_image_message,
    frame_name,
)

LIP6 = SHARED_DATA / "lip6-outdoor" / "images"
RUN = ["--window", "3", "-q"]
#: Columns of detections.csv that say what was detected (names and timestamps differ by source).
DECISIONS = ("frame", "best_frame", "probability", "new_place_probability", "log_odds", "accepted", "status")
IMAGE, COMPRESSED = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"

rosbags = pytest.importorskip("rosbags", reason="the [rosbag] extra is not installed: pip install 'fabplace[rosbag]'")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

ROS1, ROS2 = get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.ROS2_HUMBLE)


# ---------------------------------------------------------------- writing recordings
def _stamp(i: int) -> tuple[int, int]:
    return 1_700_000_000 + i, 125_000_000 * (i % 8)


def _seconds(i: int) -> float:
    sec, nsec = _stamp(i)
    return sec + nsec / 1e9


def image_msg(ts, pixels: np.ndarray, encoding: str, i: int = 0, *, step_pad: int = 0, stamp=None):
    """A sensor_msgs/Image of ``pixels`` (stored as given) with rows padded by ``step_pad`` bytes."""
    h, w = pixels.shape[:2]
    c = 1 if pixels.ndim == 2 else pixels.shape[2]
    itemsize = pixels.dtype.itemsize
    step = w * c * itemsize + step_pad
    rows = np.zeros((h, step), np.uint8)
    rows[:, : w * c * itemsize] = pixels.reshape(h, -1).view(np.uint8)
    return ts.types[IMAGE](header=_header(ts, i, stamp), height=h, width=w, encoding=encoding, is_bigendian=0,
                           step=step, data=rows.reshape(-1))


def compressed_msg(ts, data: bytes, fmt: str, i: int = 0):
    return ts.types[COMPRESSED](header=_header(ts, i), format=fmt, data=np.frombuffer(data, np.uint8).copy())


def _header(ts, i, stamp=None):
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    sec, nsec = _stamp(i) if stamp is None else stamp
    extra = {"seq": i} if "seq" in Header.__dataclass_fields__ else {}  # ROS 1 headers carry a sequence number
    return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id="camera", **extra)


def write_bag(path: Path, topics: dict, *, kind: str = "ros1") -> Path:
    """``topics``: name -> (msgtype, [messages]); kind ros1 (.bag), db3 or mcap (ROS 2 folders)."""
    ts = ROS1 if kind == "ros1" else ROS2
    if kind == "ros1":
        writer = Writer1(path)
    else:
        writer = Writer2(path, version=9,
                         storage_plugin=StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3)
    with writer as w:
        for topic, (msgtype, msgs) in topics.items():
            conn = w.add_connection(topic, msgtype, typestore=ts)
            for k, msg in enumerate(msgs):
                raw = ts.serialize_ros1(msg, msgtype) if kind == "ros1" else ts.serialize_cdr(msg, msgtype)
                w.write(conn, (2_000_000_000 + k) * 10**9, raw)  # recording time, unlike the stamps
    return path


def _ts(kind):
    return ROS1 if kind == "ros1" else ROS2


@pytest.fixture(scope="module")
def frames():
    """24 RGB frames of lip6-outdoor: 0-11 and the revisit 460-471."""
    if not LIP6.is_dir():
        pytest.skip(f"shared data absent: {LIP6}")
    paths = sorted(LIP6.glob("*.png"))
    chosen = paths[0:12] + paths[460:472]
    return [np.ascontiguousarray(cv2.imread(str(p))[:, :, ::-1]) for p in chosen]


@pytest.fixture(scope="module")
def work(tmp_path_factory, frames):
    """The frame folder and one recording per container, all holding ``frames``."""
    root = tmp_path_factory.mktemp("recordings")
    folder = root / "folder"
    folder.mkdir()
    for i, rgb in enumerate(frames):
        cv2.imwrite(str(folder / f"{frame_name(i)}.png"), rgb[:, :, ::-1])
    bags = {
        # one encoding per container, so each decoding path meets the pipeline
        "ros1": write_bag(root / "run.bag", {"/cam/image_raw": (IMAGE, [
            image_msg(ROS1, f, "rgb8", i) for i, f in enumerate(frames)])}, kind="ros1"),
        "db3": write_bag(root / "run_db3", {"/cam/image_raw": (IMAGE, [
            image_msg(ROS2, np.ascontiguousarray(f[:, :, ::-1]), "bgr8", i, step_pad=8)
            for i, f in enumerate(frames)])}, kind="db3"),
        "mcap": write_bag(root / "run_mcap", {"/cam/compressed": (COMPRESSED, [
            compressed_msg(ROS2, cv2.imencode(".png", f[:, :, ::-1])[1].tobytes(), "rgb8; png compressed bgr8", i)
            for i, f in enumerate(frames)])}, kind="mcap"),
    }
    return {"root": root, "folder": folder, **bags}


def _run(args) -> int:
    from fabplace.cli import main

    return main(["run", *map(str, args)])


def _rows(out: Path) -> list[dict]:
    with open(out / "detections.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _decisions(rows):
    return [{k: r[k] for k in DECISIONS} for r in rows]


@pytest.fixture(scope="module")
def folder_run(work):
    out = work["root"] / "out_folder"
    assert _run([work["folder"], "--out", out, *RUN]) == 0
    return _rows(out)


# ---------------------------------------------------------------- run: bags equal the folder
@pytest.mark.parametrize("kind", ["ros1", "db3", "mcap"])
def test_run_on_a_bag_gives_the_folder_detections(work, folder_run, kind, tmp_path):
    out = tmp_path / "out"
    assert _run([work[kind], "--out", out, *RUN]) == 0  # the only image topic is taken
    rows = _rows(out)
    assert _decisions(rows) == _decisions(folder_run)
    assert any(r["accepted"] == "True" for r in rows), "the revisit should close loops (a comparison worth making)"
    # names as the folder's without the suffix; the header stamps travel into the CSV
    assert [r["image"] for r in rows] == [Path(r["image"]).stem for r in folder_run]
    assert [r["best_image"] for r in rows] == [Path(r["best_image"]).stem for r in folder_run]
    assert [float(r["timestamp"]) for r in rows] == [_seconds(i) for i in range(len(rows))]
    assert all(r["timestamp"] == "" for r in folder_run)


def test_a_storage_file_stands_for_its_bag_folder(work, tmp_path):
    mcap = next(work["mcap"].glob("*.mcap"))
    assert [f.name for f in BagFrames(mcap).frames()][:2] == ["frame_000000", "frame_000001"]
    alone = tmp_path / "alone.mcap"
    alone.write_bytes(mcap.read_bytes())
    with pytest.raises(FrameSourceError, match="no metadata.yaml; give the bag folder"):
        BagFrames(alone)


def test_working_resolution_applies_to_bag_frames(work, tmp_path):
    """--max-side shrinks decoded frames exactly as it shrinks image files."""
    a, b = tmp_path / "bag", tmp_path / "folder"
    assert _run([work["db3"], "--out", a, "--max-side", "120", *RUN]) == 0
    assert _run([work["folder"], "--out", b, "--max-side", "120", *RUN]) == 0
    assert _decisions(_rows(a)) == _decisions(_rows(b))


def test_resume_on_a_bag_gives_the_uninterrupted_run(work, tmp_path, monkeypatch):
    from fabplace.loop_closure import LoopClosureDetector

    ref, out = tmp_path / "ref", tmp_path / "run"
    args = ["--checkpoint-every", "4", *RUN]
    assert _run([work["ros1"], "--out", ref, *args]) == 0
    original = LoopClosureDetector.process

    def process(self, *a, frame_id=None, **kw):
        if frame_id == 13:
            raise KeyboardInterrupt  # the run dies after the checkpoint of frame 12
        return original(self, *a, frame_id=frame_id, **kw)

    monkeypatch.setattr(LoopClosureDetector, "process", process)
    assert _run([work["ros1"], "--out", out, *args]) == 130
    monkeypatch.undo()
    assert (out / "checkpoint.npz").is_file()
    # another recording is refused: the checkpoint knows which one it belongs to
    assert _run([work["db3"], "--out", out, "--resume", *args]) == 2
    assert _run([work["ros1"], "--out", out, "--resume", *args]) == 0
    assert (out / "detections.csv").read_bytes() == (ref / "detections.csv").read_bytes()


# ---------------------------------------------------------------- video
@pytest.fixture(scope="module")
def video(work, frames):
    """An FFV1 (lossless) AVI of the frames at 10 fps, and the folder of its decoded frames."""
    path = work["root"] / "run.avi"
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (w, h))
    if not vw.isOpened():
        pytest.skip("this OpenCV build has no FFV1 video writer")
    for f in frames:
        vw.write(np.ascontiguousarray(f[:, :, ::-1]))
    vw.release()
    # the reference is what OpenCV decodes (a lossy codec would differ from the PNGs)
    decoded = work["root"] / "decoded"
    decoded.mkdir()
    cap = cv2.VideoCapture(str(path))
    stamps = []
    k = 0
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        stamps.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
        cv2.imwrite(str(decoded / f"{frame_name(k)}.png"), bgr)
        k += 1
    cap.release()
    assert k == len(frames)
    return path, decoded, stamps


@pytest.mark.parametrize("every", [1, 3])
def test_run_on_a_video_gives_the_decoded_folder_detections(video, tmp_path, every):
    path, decoded, stamps = video
    a, b = tmp_path / "video", tmp_path / "folder"
    assert _run([path, "--out", a, "--every", every, *RUN]) == 0
    assert _run([decoded, "--out", b, "--every", every, *RUN]) == 0
    rows = _rows(a)
    kept = list(range(0, len(stamps), every))
    assert [r["image"] for r in rows] == [frame_name(k) for k in kept]  # frames 0, 3, 6, ...
    assert [float(r["timestamp"]) for r in rows] == pytest.approx([stamps[k] for k in kept], abs=1e-9)
    assert [float(r["timestamp"]) for r in rows] == pytest.approx([k / 10.0 for k in kept], abs=1e-6)
    assert _decisions(rows) == _decisions(_rows(b))


def test_video_every_skips_without_losing_positions(video):
    path, _, stamps = video
    got = [(f.index, f.timestamp) for f in VideoFrames(path, every=5).frames(skip=2)]
    assert got == [(k, pytest.approx(stamps[k], abs=1e-9)) for k in range(0, len(stamps), 5)]


def test_unreadable_video_is_one_line(tmp_path, capsys):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video at all" * 10)
    assert _run([bad, "--out", tmp_path / "out", *RUN]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot open this file as a video" in err and "\n" not in err


# ---------------------------------------------------------------- decoding
def _grey(rgb):
    return rgb[:, :, 0]


@pytest.mark.parametrize("kind", ["ros1", "db3"])
def test_mono8_bgr8_rgb8_decode_to_the_same_pixels(frames, kind):
    ts, rgb = _ts(kind), frames[3]
    grey = np.ascontiguousarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    for enc, stored in [("rgb8", rgb), ("bgr8", rgb[:, :, ::-1]), ("rgba8", np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)])),
                        ("bgra8", np.dstack([rgb[:, :, ::-1], np.zeros(rgb.shape[:2], np.uint8)]))]:
        msg = ts.deserialize_ros1(ts.serialize_ros1(image_msg(ts, np.ascontiguousarray(stored), enc), IMAGE), IMAGE) \
            if kind == "ros1" else ts.deserialize_cdr(ts.serialize_cdr(image_msg(ts, np.ascontiguousarray(stored), enc), IMAGE), IMAGE)
        np.testing.assert_array_equal(decode_image_message(msg, IMAGE), rgb, err_msg=enc)
    np.testing.assert_array_equal(decode_image_message(image_msg(ts, grey, "mono8"), IMAGE), grey)
    jpeg = compressed_msg(ts, cv2.imencode(".png", grey)[1].tobytes(), "mono8; png compressed")
    np.testing.assert_array_equal(decode_image_message(jpeg, COMPRESSED), grey)


@settings(max_examples=60, deadline=None)
@given(h=st.integers(1, 9), w=st.integers(1, 9), pad=st.integers(0, 5),
       enc=st.sampled_from(["mono8", "8UC1", "bgr8", "8UC3", "rgb8", "bgra8", "rgba8"]), seed=st.integers(0, 2**16))
def test_raw_decoding_matches_a_per_pixel_reference(h, w, pad, enc, seed):
    """Against a literal loop over the message's bytes: row r, column c at data[r * step + c * channels]."""
    channels = {"mono8": 1, "8UC1": 1, "bgr8": 3, "8UC3": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}[enc]
    rng = np.random.default_rng(seed)
    step = w * channels + pad
    data = rng.integers(0, 256, h * step, dtype=np.uint8)
    msg = ROS2.types[IMAGE](header=_header(ROS2, 0), height=h, width=w, encoding=enc, is_bigendian=0, step=step,
                            data=data)
    want = np.zeros((h, w) if channels == 1 else (h, w, 3), np.uint8)
    for r in range(h):
        for c in range(w):
            px = data[r * step + c * channels: r * step + (c + 1) * channels]
            if channels == 1:
                want[r, c] = px[0]
            else:
                want[r, c] = px[[2, 1, 0]] if enc.startswith("bgr") or enc == "8UC3" else px[:3]
    np.testing.assert_array_equal(decode_image_message(msg, IMAGE), want)


def test_short_data_and_bad_compressed_bytes_are_image_errors():
    msg = ROS2.types[IMAGE](header=_header(ROS2, 0), height=4, width=4, encoding="rgb8", is_bigendian=0, step=12,
                            data=np.zeros(40, np.uint8))
    with pytest.raises(ImageError, match="too few"):
        decode_image_message(msg, IMAGE)
    with pytest.raises(ImageError, match="could not decode the compressed image"):
        decode_image_message(compressed_msg(ROS2, b"\xff\xd8garbage", "jpeg"), COMPRESSED)


@pytest.mark.parametrize("encoding", ["16UC1", "mono16", "32FC1"])
def test_depth_topics_are_refused_in_one_line(tmp_path, capsys, encoding):
    depth = np.arange(12, dtype=np.uint16 if "16" in encoding else np.float32).reshape(3, 4)
    bag = write_bag(tmp_path / "depth.bag", {"/depth": (IMAGE, [image_msg(ROS1, depth, encoding)])})
    assert _run([bag, "--topic", "/depth", "--out", tmp_path / "out", *RUN]) == 2
    err = capsys.readouterr().err.strip()
    assert encoding in err and "8-bit" in err and "\n" not in err
    cdepth = write_bag(tmp_path / "cdepth", {"/depth/compressedDepth": (COMPRESSED, [
        compressed_msg(ROS2, b"\x00" * 16, "16UC1; compressedDepth png")])}, kind="db3")
    with pytest.raises(FrameSourceError, match="compressed depth.*8-bit"):
        BagFrames(cdepth)


def test_a_zero_stamp_falls_back_to_the_recording_time(tmp_path, frames):
    bag = write_bag(tmp_path / "nostamp.bag", {"/cam": (IMAGE, [
        image_msg(ROS1, frames[0], "rgb8", stamp=(0, 0)), image_msg(ROS1, frames[1], "rgb8", 1)])})
    assert [f.timestamp for f in BagFrames(bag).frames()] == [2_000_000_000.0, _seconds(1)]


def test_every_keeps_frames_0_3_6_of_a_bag(work):
    got = list(BagFrames(work["ros1"], every=3).frames())
    assert [f.index for f in got] == list(range(0, 24, 3))
    assert [f.name for f in got] == [frame_name(k) for k in range(0, 24, 3)]
    assert [f.timestamp for f in got] == [_seconds(k) for k in range(0, 24, 3)]
    assert BagFrames(work["ros1"], every=3).expected_count() == 8


# ---------------------------------------------------------------- topics, extras, bad frames
@pytest.fixture(scope="module")
def mixed_bag(work, frames):
    """Two image topics, a string topic, and an image topic with no message."""
    return write_bag(work["root"] / "mixed.bag", {
        "/left": (IMAGE, [image_msg(ROS1, frames[0], "rgb8")]),
        "/right": (IMAGE, [image_msg(ROS1, frames[1], "bgr8")]),
        "/chatter": ("std_msgs/msg/String", [ROS1.types["std_msgs/msg/String"](data="hi")]),
        "/empty": (IMAGE, []),
    })


@pytest.mark.parametrize("topic, message", [
    (None, "several image topics; choose one with --topic: /empty (Image, 0 messages), /left (Image, 1 messages)"),
    ("/nope", "no topic '/nope'; image topics: /empty"),
    ("/chatter", "topic '/chatter' carries std_msgs/msg/String, not images; image topics: /empty"),
    ("/empty", "topic '/empty' holds no message; image topics: /empty"),
])
def test_topic_mistakes_list_the_image_topics(mixed_bag, tmp_path, capsys, topic, message):
    args = [mixed_bag, "--out", tmp_path / "out", *RUN] + ([] if topic is None else ["--topic", topic])
    assert _run(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "/right (Image, 1 messages)" in err and "\n" not in err


def test_topic_is_refused_for_a_folder_and_for_matrices(work, tmp_path):
    with pytest.raises(SystemExit, match="--topic /cam is for ROS bags"):
        _run([work["folder"], "--topic", "/cam", "--out", tmp_path / "a", *RUN])
    with pytest.raises(SystemExit, match="not observation matrices"):
        _run(["--observations", tmp_path / "x.npy", "--every", "2", "--out", tmp_path / "b", *RUN])


def test_missing_extra_names_it(work, tmp_path, capsys, monkeypatch):
    for name in [m for m in sys.modules if m == "rosbags" or m.startswith("rosbags.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "rosbags", None)  # `import rosbags...` now raises ImportError
    with pytest.raises(MissingExtraError, match=r"needs the \[rosbag\] extra: pip install 'fabplace\[rosbag\]'"):
        BagFrames(work["ros1"])
    assert _run([work["ros1"], "--out", tmp_path / "out", *RUN]) == 2
    err = capsys.readouterr().err.strip()
    assert "pip install 'fabplace[rosbag]'" in err and "\n" not in err


def test_a_corrupt_frame_meets_the_bad_image_policy(tmp_path, frames, capsys):
    msgs = [compressed_msg(ROS2, cv2.imencode(".jpg", f[:, :, ::-1])[1].tobytes(), "jpeg", i)
            for i, f in enumerate(frames[:8])]
    msgs[5] = compressed_msg(ROS2, b"\xff\xd8 truncated", "jpeg", 5)
    bag = write_bag(tmp_path / "corrupt", {"/cam/compressed": (COMPRESSED, msgs)}, kind="mcap")
    assert _run([bag, "--out", tmp_path / "skip", *RUN]) == 0  # run's default: skip
    rows = _rows(tmp_path / "skip")
    assert [r["status"] for r in rows] == ["ok"] * 5 + ["skipped"] + ["ok"] * 2
    assert "frame_000005" in rows[5]["reason"] and "could not decode" in rows[5]["reason"]
    assert rows[5]["timestamp"] == repr(_seconds(5))  # a skipped frame keeps its place and time
    assert _run([bag, "--out", tmp_path / "stop", "--on-bad-image", "error", *RUN]) == 2
    err = capsys.readouterr().err.strip()
    assert "frame_000005" in err and "\n" not in err


# ---------------------------------------------------------------- evaluate
def _metrics(out: Path) -> dict:
    m = json.loads((out / "metrics.json").read_text())
    keep = ("average_precision", "recall_at_100_precision", "accuracy", "n_accepted", "n_frames", "n_pairs")
    return {k: m[k] for k in keep if k in m}


def test_evaluate_reads_the_frames_of_a_bag(work, tmp_path):
    from fabplace.cli import main
    from fabplace.datasets import write_dataset

    pairs = [(12 + q, m) for q in range(12) for m in range(12) if abs(q - m) <= 2]
    folder_ds = write_dataset(tmp_path / "folder_ds", name="lip6-24", kind="sequence",
                              images=sorted(work["folder"].glob("*.png")), pairs=pairs)
    # the recording's dataset: the same ground truth naming frames as `fabplace run` does, no images/
    bag_ds = tmp_path / "bag_ds"
    bag_ds.mkdir()
    meta = json.loads((folder_ds / "dataset.json").read_text())
    (bag_ds / "dataset.json").write_text(json.dumps(meta))
    (bag_ds / "loops.csv").write_text("query,match\n" + "".join(
        f"{frame_name(q)},{frame_name(m)}\n" for q, m in pairs))
    a, b = tmp_path / "eval_bag", tmp_path / "eval_folder"
    common = ["--window", "3", "--no-plots", "-q"]
    assert main(["evaluate", str(bag_ds), "--images", str(work["mcap"]), "--out", str(a), *common]) == 0
    assert main(["evaluate", str(folder_ds), "--out", str(b), *common]) == 0
    assert _metrics(a) == _metrics(b) and _metrics(a)["n_accepted"] > 0
    assert _decisions(_rows(a)) == _decisions(_rows(b))
    # --every: rows naming frames left out are dropped, the rest still line up
    c = tmp_path / "eval_every"
    assert main(["evaluate", str(bag_ds), "--images", str(work["ros1"]), "--every", "2", "--out", str(c),
                 *common]) == 0
    assert [r["image"] for r in _rows(c)] == [f"{frame_name(k)}.png" for k in range(0, 24, 2)]


def test_evaluate_images_mistakes_are_one_line(work, tmp_path):
    from fabplace.cli import main

    trav = tmp_path / "trav"
    trav.mkdir()
    (trav / "dataset.json").write_text(json.dumps({"kind": "traverses", "layout_version": 1}))
    assert main(["evaluate", str(trav), "--images", str(work["ros1"]), "--out", str(tmp_path / "o"), "-q"]) == 2
    with pytest.raises(SystemExit, match="--topic and --every go with --images"):
        main(["evaluate", str(trav), "--topic", "/cam", "--out", str(tmp_path / "o"), "-q"])
