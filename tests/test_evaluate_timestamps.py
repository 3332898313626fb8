"""``fabplace evaluate DATASET --images RECORDING``: detections.csv carries the recording's timestamps.

The reference is ``fabplace run`` on the same recording: its ``timestamp`` column (bag
header stamps, video positions) must be what the evaluation writes, frame for frame. An
image-folder dataset gets the column too, empty, as ``run`` writes it for files, and its
other columns do not change. The recordings are written here from 12 frames of
lip6-outdoor (0-5 and the revisit 460-465) with rosbags' own ROS 1 writer and
cv2.VideoWriter; the bag test is skipped with a reason when the [rosbag] extra is absent.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helpers import SHARED_DATA

from fabplace.datasets import load_dataset, write_dataset
from fabplace.exceptions import DatasetError
from fabplace.frame_datasets import TIMESTAMPS_FILE, frame_timestamps, write_recording_dataset
from fabplace.frame_sources import Frame, FrameSource, frame_name

LIP6 = SHARED_DATA / "lip6-outdoor" / "images"
COMMON = ["--window", "2", "--no-plots", "-q"]
IMAGE = "sensor_msgs/msg/Image"
#: Columns of detections.csv that say what was detected.
DECISIONS = ("frame", "best_frame", "probability", "new_place_probability", "log_odds", "accepted", "status")
N = 12
PAIRS = [(6 + q, m) for q in range(6) for m in range(6) if abs(q - m) <= 1]


def _stamp(i: int) -> tuple[int, int]:
    # uneven nanoseconds, so a timestamp that lost digits or was taken from another frame shows
    return 1_700_000_000 + 3 * i, 123_456_789 * (i % 7) + 1


def _rows(out: Path) -> list[dict]:
    with open(out / "detections.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _main(*args) -> int:
    from fabplace.cli import main

    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def frames():
    """12 RGB frames of lip6-outdoor: 0-5 and the revisit 460-465."""
    if not LIP6.is_dir():
        pytest.skip(f"shared data absent: {LIP6}")
    paths = sorted(LIP6.glob("*.png"))
    return [np.ascontiguousarray(cv2.imread(str(p))[:, :, ::-1]) for p in paths[0:6] + paths[460:466]]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, frames):
    """A folder dataset of the frames and the same ground truth for a recording (no images/)."""
    root = tmp_path_factory.mktemp("ts")
    folder = root / "folder"
    folder.mkdir()
    for i, rgb in enumerate(frames):
        cv2.imwrite(str(folder / f"{frame_name(i)}.png"), rgb[:, :, ::-1])
    folder_ds = write_dataset(root / "folder_ds", name="lip6-12", kind="sequence",
                              images=sorted(folder.glob("*.png")), pairs=PAIRS)
    rec_ds = root / "rec_ds"
    rec_ds.mkdir()
    (rec_ds / "dataset.json").write_text((folder_ds / "dataset.json").read_text())
    (rec_ds / "loops.csv").write_text("query,match\n" + "".join(
        f"{frame_name(q)},{frame_name(m)}\n" for q, m in PAIRS))
    return {"root": root, "folder_ds": folder_ds, "rec_ds": rec_ds}


def _write_ros1_bag(path: Path, frames) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    with Writer(path) as w:
        conn = w.add_connection("/cam/image_raw", IMAGE, typestore=ts)
        for i, rgb in enumerate(frames):
            sec, nsec = _stamp(i)
            h, wd = rgb.shape[:2]
            msg = ts.types[IMAGE](header=Header(seq=i, stamp=Time(sec=sec, nanosec=nsec), frame_id="camera"),
                                  height=h, width=wd, encoding="rgb8", is_bigendian=0, step=wd * 3,
                                  data=rgb.reshape(-1).copy())
            # the recording time differs from the header stamps: the stamps must win
            w.write(conn, (2_000_000_000 + i) * 10**9, ts.serialize_ros1(msg, IMAGE))
    return path


def _write_video(path: Path, frames) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 4.0, (w, h))
    if not writer.isOpened():
        pytest.skip("this OpenCV cannot write MJPG/AVI")
    for rgb in frames:
        writer.write(np.ascontiguousarray(rgb[:, :, ::-1]))
    writer.release()
    return path


def _check_against_run(recording: Path, datasets, tmp_path, every: int = 1) -> list[dict]:
    """evaluate --images RECORDING and run RECORDING: the same timestamps, frame by frame."""
    ev, run = tmp_path / "eval", tmp_path / "run"
    extra = ["--every", every] if every > 1 else []
    assert _main("evaluate", datasets["rec_ds"], "--images", recording, "--out", ev, *extra, *COMMON) == 0
    assert _main("run", recording, "--out", run, "--window", "2", "--no-geometric", *extra, "-q") == 0
    ev_rows, run_rows = _rows(ev), _rows(run)
    assert list(ev_rows[0])[:3] == ["frame", "image", "timestamp"]  # after image, as in run
    assert [r["image"] for r in ev_rows] == [r["image"] + ".png" for r in run_rows]
    assert [r["timestamp"] for r in ev_rows] == [r["timestamp"] for r in run_rows]
    assert all(r["timestamp"] for r in ev_rows)
    return ev_rows


def test_bag_timestamps_reach_evaluate_detections(frames, datasets, tmp_path):
    pytest.importorskip("rosbags", reason="the [rosbag] extra is not installed: pip install 'fabplace[rosbag]'")
    bag = _write_ros1_bag(tmp_path / "run.bag", frames)
    rows = _check_against_run(bag, datasets, tmp_path / "all")
    # the header stamps themselves, read back exactly (not the recording time)
    assert [float(r["timestamp"]) for r in rows] == [s + n / 1e9 for s, n in map(_stamp, range(N))]
    # with --every the kept frames keep their own stamps
    rows = _check_against_run(bag, datasets, tmp_path / "every", every=3)
    assert [float(r["timestamp"]) for r in rows] == [s + n / 1e9 for s, n in map(_stamp, range(0, N, 3))]


def test_video_timestamps_reach_evaluate_detections(frames, datasets, tmp_path):
    video = _write_video(tmp_path / "run.avi", frames)
    rows = _check_against_run(video, datasets, tmp_path)
    stamps = [float(r["timestamp"]) for r in rows]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # stream positions advance


def test_folder_dataset_has_an_empty_timestamp_column_and_nothing_else_changes(frames, datasets, tmp_path):
    """The folder dataset's detections equal the recording copy's but for empty timestamps."""
    folder_out, copy_out = tmp_path / "folder", tmp_path / "copy"
    assert _main("evaluate", datasets["folder_ds"], "--out", folder_out, *COMMON) == 0
    folder_rows = _rows(folder_out)
    assert list(folder_rows[0])[:3] == ["frame", "image", "timestamp"]
    assert all(r["timestamp"] == "" for r in folder_rows)
    # the same frames through write_recording_dataset (lossless PNG): only the timestamps differ
    stamps = [float(i) / 4 for i in range(N)]
    ds = write_recording_dataset(datasets["rec_ds"], _ArraySource(tmp_path / "rec", frames, stamps),
                                 tmp_path / "written")
    assert _main("evaluate", ds, "--out", copy_out, *COMMON) == 0
    copy_rows = _rows(copy_out)
    assert [float(r["timestamp"]) for r in copy_rows] == stamps
    drop = {"timestamp"}
    assert ([{k: v for k, v in r.items() if k not in drop} for r in folder_rows]
            == [{k: v for k, v in r.items() if k not in drop} for r in copy_rows])
    m_folder = json.loads((folder_out / "metrics.json").read_text())
    m_copy = json.loads((copy_out / "metrics.json").read_text())
    for key in ("average_precision", "recall_at_100_precision", "n_accepted"):
        assert m_folder.get(key) == m_copy.get(key)


# ---------------------------------------------------------------- the timestamps file itself
class _ArraySource(FrameSource):
    """Frames from arrays with given timestamps (None allowed), as a recording hands them out."""

    kind = "arrays"

    def __init__(self, path, pixels, stamps):
        super().__init__(path)
        self._pixels, self._stamps = pixels, stamps

    def frames(self, *, skip: int = 0):
        for k, (px, t) in enumerate(zip(self._pixels, self._stamps)):
            yield Frame(index=k, name=frame_name(k), timestamp=t, label=f"arrays {frame_name(k)}",
                        _loader=lambda px=px: px)

    def describe(self) -> str:
        return "arrays"


def _tiny_dataset(root: Path, n: int) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.json").write_text(json.dumps({"name": "tiny", "kind": "sequence", "layout_version": 1}))
    (root / "loops.csv").write_text("query,match\n" + (f"{frame_name(n - 1)},{frame_name(0)}\n" if n > 1 else ""))
    return root


STAMP = st.one_of(st.none(), st.floats(min_value=-1e12, max_value=1e12, allow_nan=False, allow_infinity=False))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(stamps=st.lists(STAMP, min_size=1, max_size=6))
def test_timestamps_round_trip_exactly(tmp_path_factory, stamps):
    root = tmp_path_factory.mktemp("rt")
    pixels = [np.full((8, 8), 10 * k, np.uint8) for k in range(len(stamps))]
    ds = load_dataset(write_recording_dataset(_tiny_dataset(root / "src", len(stamps)),
                                              _ArraySource(root / "rec", pixels, stamps), root / "dest"))
    got = frame_timestamps(ds)
    assert list(got) == [f"{frame_name(k)}.png" for k in range(len(stamps))]
    for want, have in zip(stamps, got.values()):
        assert have is None if want is None else (have == want and math.copysign(1, have) == math.copysign(1, want))


def test_an_image_folder_dataset_has_no_timestamps(datasets):
    assert frame_timestamps(load_dataset(datasets["folder_ds"])) is None


@pytest.mark.parametrize("text, message", [
    ("img,time\n", "first line must be 'image,timestamp'"),
    ("image,timestamp\nframe_000000.png,soon\n", "line 2: timestamp 'soon' is not a number"),
    ("image,timestamp\nframe_000000.png\n", "line 2: expected 2 cells"),
    (None, "cannot read the frame timestamps"),
])
def test_a_damaged_timestamps_file_is_one_clear_line(tmp_path, text, message):
    root = tmp_path / "dest"
    ds = load_dataset(write_recording_dataset(_tiny_dataset(tmp_path / "src", 2), _ArraySource(
        tmp_path / "rec", [np.zeros((8, 8), np.uint8)] * 2, [0.0, 1.0]), root))
    if text is None:
        (root / TIMESTAMPS_FILE).unlink()
    else:
        (root / TIMESTAMPS_FILE).write_text(text)
    with pytest.raises(DatasetError, match=message) as info:
        frame_timestamps(ds)
    assert "\n" not in str(info.value)


def test_dataset_json_cannot_point_outside_its_folder(tmp_path):
    root = tmp_path / "dest"
    write_recording_dataset(_tiny_dataset(tmp_path / "src", 2), _ArraySource(
        tmp_path / "rec", [np.zeros((8, 8), np.uint8)] * 2, [0.0, 1.0]), root)
    meta = json.loads((root / "dataset.json").read_text())
    (root / "dataset.json").write_text(json.dumps({**meta, "frame_timestamps": "../elsewhere.csv"}))
    with pytest.raises(DatasetError, match="must be a file name in the dataset folder"):
        frame_timestamps(load_dataset(root))
