"""One bad frame must not kill a long run: --on-bad-image {error,skip} for run and evaluate.

Every test uses real images (the shipped lip6 demo frames) with a real corrupt file among
them: a truncated JPEG, which OpenCV refuses to decode.
"""
import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fabplace.cli import main
from fabplace.exceptions import ImageError
from fabplace.training import load_models

DEMO = Path(__file__).resolve().parents[1] / "fabplace" / "data" / "demo" / "images"


@pytest.fixture(scope="module")
def encoder():
    return load_models().encoder


def _truncated_jpeg(src: Path, dst: Path) -> Path:
    ok, buf = cv2.imencode(".jpg", cv2.imread(str(src)))
    assert ok
    data = buf.tobytes()
    dst.write_bytes(data[: len(data) // 2])
    return dst


def _folder(tmp_path, n, bad: dict[int, str]) -> tuple[Path, list[str]]:
    """n demo frames in sorted order; frame i in ``bad`` is replaced by a broken file."""
    folder = tmp_path / "frames"
    folder.mkdir()
    names = []
    for i, p in enumerate(sorted(DEMO.iterdir())[:n]):
        if bad.get(i) == "truncated":
            names.append(_truncated_jpeg(p, folder / (p.stem + ".jpg")).name)
        elif bad.get(i) == "text":
            (folder / p.name).write_text("not an image\n")
            names.append(p.name)
        else:
            shutil.copy(p, folder / p.name)
            names.append(p.name)
    assert sorted(names) == names  # file order = frame order
    return folder, names


def _run(argv, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ------------------------------------------------------------------------ encoder
def test_encode_batch_skips_and_names_bad_files(encoder, tmp_path, caplog):
    folder, names = _folder(tmp_path, 5, {1: "truncated", 3: "text"})
    paths = sorted(folder.iterdir())
    with caplog.at_level("WARNING"):
        batch = encoder.encode_batch(paths, on_bad_image="skip")
    assert sorted(batch.skipped) == [1, 3]
    assert names[1] in batch.skipped[1] and "decode" in batch.skipped[1]
    assert names[3] in batch.skipped[3]
    assert names[1] in caplog.text and names[3] in caplog.text
    np.testing.assert_array_equal(batch.ok, [True, False, True, False, True])
    assert not batch.observations[[1, 3]].any()
    assert batch.features[1] is None and batch.infos[3] is None
    # the good frames are encoded exactly as on their own
    good, _ = encoder.encode_many([paths[i] for i in (0, 2, 4)])
    np.testing.assert_array_equal(batch.observations[[0, 2, 4]], good)


def test_encode_many_and_error_policy_name_the_file(encoder, tmp_path):
    folder, names = _folder(tmp_path, 3, {2: "truncated"})
    paths = sorted(folder.iterdir())
    for call in (lambda: encoder.encode_many(paths),
                 lambda: encoder.encode_batch(paths, on_bad_image="error")):
        with pytest.raises(ImageError, match=names[2]):
            call()
    with pytest.raises(ValueError, match="on_bad_image"):
        encoder.encode_batch(paths, on_bad_image="ignore")


def test_descriptor_failure_names_the_file(encoder, tmp_path):
    # decodable, but too thin for the edge histogram's 4 x 4 regions
    p = tmp_path / "sliver.png"
    cv2.imwrite(str(p), np.full((5, 400, 3), 90, np.uint8))
    with pytest.raises(ImageError, match="sliver.png.*too few"):
        encoder.encode(p)
    batch = encoder.encode_batch([p], on_bad_image="skip")
    assert "sliver.png" in batch.skipped[0]


# ------------------------------------------------------------------------ fabplace run
def test_run_skips_a_bad_frame_by_default_and_keeps_frame_numbers(tmp_path, capsys, caplog):
    from fabplace.maps import load_map

    folder, names = _folder(tmp_path, 8, {3: "truncated"})
    out = tmp_path / "out"
    with caplog.at_level("WARNING"):
        code, stdout, _ = _run(["run", str(folder), "--out", str(out), "--window", "2", "--no-geometric", "-q"],
                               capsys)
    assert code == 0
    assert "1 unreadable frames skipped" in stdout
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any(names[3] in w and "skipping" in w for w in warned)  # the warning names the file
    rows = list(csv.DictReader((out / "detections.csv").open()))
    assert [int(r["frame"]) for r in rows] == list(range(8))
    assert [r["image"] for r in rows] == names
    assert [r["status"] for r in rows] == ["ok"] * 3 + ["skipped"] + ["ok"] * 4
    assert names[3] in rows[3]["reason"] and rows[3]["accepted"] == "False"
    assert all(r["best_frame"] != "3" for r in rows)
    # the skipped frame never joins the map; every other frame does, under its own number
    frames = sorted(f for place in load_map(out / "map.npz").place_frames_ for f in place)
    assert frames == [0, 1, 2, 4, 5, 6, 7]


def test_run_error_policy_stops_with_one_line_naming_the_file(tmp_path, capfd):
    # capfd: OpenCV's own decoder warnings go to file descriptor 2, not through sys.stderr
    folder, names = _folder(tmp_path, 4, {1: "truncated"})
    code, _, err = _run(["run", str(folder), "--out", str(tmp_path / "out"), "--window", "2",
                         "--no-geometric", "-q", "--on-bad-image", "error"], capfd)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fabplace run: error: ") and names[1] in lines[0]
    assert "Traceback" not in err


# ------------------------------------------------------------------------ fabplace evaluate
def _sequence_dataset(tmp_path, bad: dict[str, str]) -> Path:
    """The first 8 demo frames of the outbound run and their 8 revisits (16 frames)."""
    src = Path(__file__).resolve().parents[1] / "fabplace" / "data" / "demo"
    root = tmp_path / "seq"
    (root / "images").mkdir(parents=True)
    frames = sorted(src.joinpath("images").iterdir())
    keep = frames[:8] + frames[24:32]
    for p in keep:
        if bad.get(p.name) == "truncated":
            # same name: the ground truth keeps referring to it
            ok, buf = cv2.imencode(".png", cv2.imread(str(p)))
            (root / "images" / p.name).write_bytes(buf.tobytes()[:300])
        else:
            shutil.copy(p, root / "images" / p.name)
    names = {p.name for p in keep}
    loops = [r for r in csv.DictReader((src / "loops.csv").open()) if r["query"] in names and r["match"] in names]
    assert len(loops) == 8
    with (root / "loops.csv").open("w") as fh:
        fh.write("query,match\n" + "".join(f"{r['query']},{r['match']}\n" for r in loops))
    meta = json.loads((src / "dataset.json").read_text())
    meta["name"] = "demo-16"
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


def _evaluate(root, out, *extra):
    return main(["evaluate", str(root), "--out", str(out), "--no-plots", "--no-geometric", "--window", "2",
                 "--tolerance", "0", "-q", *extra])


def test_evaluate_default_is_error_naming_the_file(tmp_path, capfd):
    bad = sorted(DEMO.iterdir())[1].name
    root = _sequence_dataset(tmp_path, {bad: "truncated"})
    code, _, err = _run(["evaluate", str(root), "--out", str(tmp_path / "o"), "--no-plots", "-q"], capfd)
    assert code == 2 and bad in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_evaluate_skip_counts_skipped_frames_as_misses(tmp_path):
    frames = sorted(DEMO.iterdir())
    revisit, early = frames[26].name, frames[5].name  # a query with a true match; a map frame
    clean = _sequence_dataset(tmp_path / "a", {})
    broken = _sequence_dataset(tmp_path / "b", {revisit: "truncated", early: "truncated"})
    assert _evaluate(clean, tmp_path / "clean") == 0
    assert _evaluate(broken, tmp_path / "skip", "--on-bad-image", "skip") == 0
    m0 = json.loads((tmp_path / "clean" / "metrics.json").read_text())
    m = json.loads((tmp_path / "skip" / "metrics.json").read_text())
    assert m0["n_skipped_images"] == 0 and m0["skipped_images"] == []
    assert m["on_bad_image"] == "skip" and m["n_skipped_images"] == 2
    assert {s["image"] for s in m["skipped_images"]} == {revisit, early}
    assert all(s["run"] == "frames" and s["image"] in s["reason"] for s in m["skipped_images"])
    # the same frames and the same positives: a skipped query is a miss, not dropped
    assert m["n_queries"] == m0["n_queries"] == 16 and m["n_positives"] == m0["n_positives"] == 8
    rows = list(csv.DictReader((tmp_path / "skip" / "detections.csv").open()))
    by_image = {r["image"]: r for r in rows}
    assert [int(r["frame"]) for r in rows] == list(range(16))
    assert by_image[revisit]["status"] == "skipped" and by_image[revisit]["correct"] == "False"
    assert by_image[early]["status"] == "skipped"
    skipped_frames = {by_image[revisit]["frame"], by_image[early]["frame"]}
    assert not any(r["best_frame"] in skipped_frames for r in rows)
    # hypotheses are indexed by frame, not by place: without gates FAB-MAP's top-1 accuracy
    # (from the posteriors) equals the share of correct detections (from best_frame)
    has = [r for r in rows if r["image"] in {q for q in _queries(broken)}]
    assert m["accuracy"] == pytest.approx(sum(r["correct"] == "True" for r in has) / len(has))
    assert m["extraction"]["max_side"] == 1600 and m["extraction"]["n_downscaled"] == 0


def _queries(root) -> set:
    return {r["query"] for r in csv.DictReader((root / "loops.csv").open())}


def _traverse_dataset(tmp_path, bad_ref: int | None, bad_query: int | None) -> Path:
    """Reference = 10 demo frames, queries = the same 10 files: query k matches reference k."""
    root = tmp_path / "trav"
    for side, bad in (("reference", bad_ref), ("query", bad_query)):
        (root / side).mkdir(parents=True)
        for k, p in enumerate(sorted(DEMO.iterdir())[:10]):
            dst = root / side / f"{k:03d}.png"
            if k == bad:
                dst.write_bytes(p.read_bytes()[:200])
            else:
                shutil.copy(p, dst)
    (root / "matches.csv").write_text("query,reference\n" + "".join(f"{k:03d}.png,{k:03d}.png\n" for k in range(10)))
    (root / "dataset.json").write_text(json.dumps({"name": "twice", "kind": "traverses", "layout_version": 1,
                                                   "description": "", "source": "", "license": "",
                                                   "ground_truth": "", "positions": False}))
    return root


def test_evaluate_traverses_skip_reference_and_query(tmp_path):
    root = _traverse_dataset(tmp_path, bad_ref=3, bad_query=6)
    out = tmp_path / "o"
    assert main(["evaluate", str(root), "--out", str(out), "--no-plots", "-q", "--on-bad-image", "skip"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert {(s["run"], s["index"]) for s in m["skipped_images"]} == {("reference", 3), ("query", 6)}
    # identical images match themselves; query 3 lost its only match and query 6 its image
    assert m["n_queries"] == 10 and m["accuracy"] == pytest.approx(0.8)
    rows = list(csv.DictReader((out / "detections.csv").open()))
    assert [int(r["query"]) for r in rows] == list(range(10))
    assert rows[6]["status"] == "skipped" and rows[6]["correct"] == "False" and rows[6]["best_reference"] == "-1"
    assert all(r["best_reference"] != "3" for r in rows)
    assert all(r["correct"] == "True" for k, r in enumerate(rows) if k not in (3, 6))
