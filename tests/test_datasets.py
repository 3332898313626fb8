"""Tests of fabplace.datasets: the layout-v1 loader and writer."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from fabplace.datasets import Dataset, load_dataset, subset_sequence, write_dataset
from fabplace.exceptions import DatasetError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _real(name: str) -> Path:
    path = DATA / name
    if not (path / "dataset.json").is_file():
        pytest.skip(f"real dataset {name!r} not found at {path} (../shared/data is absent)")
    return path


def _pairs_in_csv(path: Path) -> list[tuple[str, str]]:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    return [tuple(r) for r in rows[1:] if r]


# ----------------------------------------------------------------------------- real data


def test_lip6_outdoor():
    root = _real("lip6-outdoor")
    ds = load_dataset(root)
    assert ds.kind == "sequence"
    assert ds.n_query == ds.n_map == 1063
    assert ds.query_images == ds.map_images
    names = [p.name for p in ds.map_images]
    assert names == sorted(names)
    assert names[0] == "outdoor_kennedylong_000000.png"
    assert ds.ground_truth.shape == (1063, 1063) and ds.ground_truth.dtype == bool
    assert ds.ground_truth.sum() == 3704
    assert ds.ground_truth.any(axis=1).sum() == 603
    # rows are queries: frame 460 closes a loop with frame 0, not the other way round
    assert ds.ground_truth[460, 0] and not ds.ground_truth[0, 460]
    assert not np.triu(ds.ground_truth).any()
    assert ds.match_tolerance_frames == 10
    # every CSV row is a True entry at (query index, match index)
    pos = {n: k for k, n in enumerate(names)}
    rows = _pairs_in_csv(root / "loops.csv")
    q = [pos[a] for a, _ in rows]
    m = [pos[b] for _, b in rows]
    assert ds.ground_truth[q, m].all()


def test_lip6_matches_original_matrix():
    root = _real("lip6-outdoor")
    mat = root / "Lip6OutdoorGroundTruth.mat"
    if not mat.is_file():
        pytest.skip(f"{mat} not found")
    from scipy.io import loadmat

    truth = loadmat(mat)["truth"] > 0
    np.testing.assert_array_equal(load_dataset(root).ground_truth, truth)


def test_corridor():
    ds = load_dataset(_real("corridor"))
    assert ds.kind == "traverses"
    assert (ds.n_query, ds.n_map) == (111, 111)
    assert ds.ground_truth.shape == (111, 111)
    assert ds.ground_truth.sum() == 549
    assert all(p.parent.name == "reference" for p in ds.map_images)
    assert all(p.parent.name == "query" for p in ds.query_images)
    # query k accepts references k-2..k+2 (clipped at the ends)
    for k in (0, 50, 110):
        expect = np.zeros(111, bool)
        expect[max(0, k - 2):k + 3] = True
        np.testing.assert_array_equal(ds.ground_truth[k], expect)


def test_nordland():
    ds = load_dataset(_real("nordland-64x32"))
    assert (ds.n_query, ds.n_map) == (3576, 3576)
    np.testing.assert_array_equal(ds.ground_truth, np.eye(3576, dtype=bool))
    names = [p.name for p in ds.query_images]
    assert names == sorted(names) == [p.name for p in ds.map_images]
    assert ds.positions is None


# ----------------------------------------------------------------------------- synthetic layouts


def _touch_images(folder: Path, names):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).write_bytes(b"not really an image")


def _make_sequence(root: Path, *, meta=None, rows=None, header="query,match", names=None):
    names = names or [f"f{k:03d}.png" for k in range(6)]
    _touch_images(root / "images", names)
    m = {"name": "toy", "kind": "sequence", "description": "", "source": "", "license": "",
         "ground_truth": "", "positions": False, "layout_version": 1}
    m.update(meta or {})
    (root / "dataset.json").write_text(json.dumps(m))
    rows = rows if rows is not None else [("f004.png", "f000.png"), ("f005.png", "f001.png")]
    (root / "loops.csv").write_text(header + "\n" + "".join(f"{a},{b}\n" for a, b in rows))
    return root


def _make_traverses(root: Path, *, header="query,reference", rows=None):
    _touch_images(root / "reference", [f"r{k}.jpg" for k in range(4)])
    _touch_images(root / "query", [f"q{k}.JPG" for k in range(3)])
    m = {"name": "toy2", "kind": "traverses", "layout_version": 1, "positions": False}
    (root / "dataset.json").write_text(json.dumps(m))
    rows = rows if rows is not None else [("q0.JPG", "r0.jpg"), ("q2.JPG", "r3.jpg")]
    (root / "matches.csv").write_text(header + "\n" + "".join(f"{a},{b}\n" for a, b in rows))
    return root


def test_synthetic_sequence_ok(tmp_path):
    ds = load_dataset(_make_sequence(tmp_path / "d"))
    assert isinstance(ds, Dataset)
    assert ds.n_query == 6
    expect = np.zeros((6, 6), bool)
    expect[4, 0] = expect[5, 1] = True
    np.testing.assert_array_equal(ds.ground_truth, expect)
    assert ds.match_tolerance_frames == 0


def test_synthetic_traverses_ok(tmp_path):
    ds = load_dataset(_make_traverses(tmp_path / "d"))
    assert (ds.n_query, ds.n_map) == (3, 4)
    expect = np.zeros((3, 4), bool)
    expect[0, 0] = expect[2, 3] = True
    np.testing.assert_array_equal(ds.ground_truth, expect)


def test_sorted_as_strings(tmp_path):
    # "10" sorts before "9" as strings: capture order is the string order, by definition
    root = _make_sequence(tmp_path / "d", names=["a9.png", "a10.png", "b.png"],
                          rows=[("a9.png", "a10.png")])
    ds = load_dataset(root)
    assert [p.name for p in ds.map_images] == ["a10.png", "a9.png", "b.png"]
    assert ds.ground_truth[1, 0]


def test_ignores_non_images(tmp_path):
    root = _make_sequence(tmp_path / "d")
    (root / "images" / "notes.txt").write_text("x")
    (root / "images" / ".hidden.png").write_text("x")
    assert load_dataset(root).n_map == 6


def test_missing_dataset_json(tmp_path):
    root = _make_sequence(tmp_path / "d")
    (root / "dataset.json").unlink()
    with pytest.raises(DatasetError, match=r"dataset\.json.*missing"):
        load_dataset(root)


def test_bad_json(tmp_path):
    root = _make_sequence(tmp_path / "d")
    (root / "dataset.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(root)


def test_newer_layout_version(tmp_path):
    root = _make_sequence(tmp_path / "d", meta={"layout_version": 2})
    with pytest.raises(DatasetError, match=r"layout_version 2 is newer"):
        load_dataset(root)


def test_missing_layout_version(tmp_path):
    root = _make_sequence(tmp_path / "d", meta={"layout_version": None})
    with pytest.raises(DatasetError, match="layout_version"):
        load_dataset(root)


def test_unknown_kind(tmp_path):
    root = _make_sequence(tmp_path / "d", meta={"kind": "video"})
    with pytest.raises(DatasetError, match="unknown dataset kind 'video'"):
        load_dataset(root)


def test_bad_tolerance(tmp_path):
    root = _make_sequence(tmp_path / "d", meta={"match_tolerance_frames": -1})
    with pytest.raises(DatasetError, match="match_tolerance_frames"):
        load_dataset(root)


@pytest.mark.parametrize("header", ["match,query", "query,reference", "query;match", "query,match,x"])
def test_wrong_header_sequence(tmp_path, header):
    root = _make_sequence(tmp_path / "d", header=header, rows=[])
    with pytest.raises(DatasetError, match=r"loops\.csv: wrong CSV header"):
        load_dataset(root)


def test_wrong_header_traverses(tmp_path):
    root = _make_traverses(tmp_path / "d", header="query,match")
    with pytest.raises(DatasetError, match=r"matches\.csv: wrong CSV header"):
        load_dataset(root)


def test_unknown_file_name(tmp_path):
    root = _make_sequence(tmp_path / "d", rows=[("f004.png", "f000.png"), ("f005.png", "nope.png")])
    with pytest.raises(DatasetError, match=r"not found in images/: 'nope\.png'"):
        load_dataset(root)


def test_unknown_file_name_traverses_names_folder(tmp_path):
    # a query-folder name given as reference must be reported against reference/
    root = _make_traverses(tmp_path / "d", rows=[("q0.JPG", "q1.JPG")])
    with pytest.raises(DatasetError, match=r"not found in reference/: 'q1\.JPG'"):
        load_dataset(root)


def test_many_unknown_names_are_truncated(tmp_path):
    rows = [("f005.png", f"x{k}.png") for k in range(9)]
    root = _make_sequence(tmp_path / "d", rows=rows)
    with pytest.raises(DatasetError, match=r"9 file name\(s\).*and 4 more"):
        load_dataset(root)


@pytest.mark.parametrize("pair", [("f000.png", "f004.png"), ("f003.png", "f003.png")])
def test_query_before_match(tmp_path, pair):
    root = _make_sequence(tmp_path / "d", rows=[pair])
    with pytest.raises(DatasetError, match="not captured after its match"):
        load_dataset(root)


def test_empty_image_folder(tmp_path):
    root = _make_sequence(tmp_path / "d", rows=[])
    for p in (root / "images").iterdir():
        p.unlink()
    with pytest.raises(DatasetError, match="holds no image"):
        load_dataset(root)


def test_missing_image_folder(tmp_path):
    root = _make_traverses(tmp_path / "d")
    for p in (root / "query").iterdir():
        p.unlink()
    (root / "query").rmdir()
    with pytest.raises(DatasetError, match=r"query/ is missing"):
        load_dataset(root)


def test_allow_missing_images(tmp_path):
    root = _make_sequence(tmp_path / "d")
    for p in (root / "images").iterdir():
        p.unlink()
    ds = load_dataset(root, allow_missing_images=True)
    # frames come from the CSV names only
    assert [p.name for p in ds.map_images] == ["f000.png", "f001.png", "f004.png", "f005.png"]
    assert ds.ground_truth[2, 0] and ds.ground_truth[3, 1]
    assert ds.ground_truth.sum() == 2


def test_bad_csv_row(tmp_path):
    root = _make_sequence(tmp_path / "d")
    with (root / "loops.csv").open("a") as fh:
        fh.write("f005.png\n")
    with pytest.raises(DatasetError, match="line 4 has 1 fields"):
        load_dataset(root)


def test_positions(tmp_path):
    root = _make_traverses(tmp_path / "d")
    (root / "positions.csv").write_text("traverse,image,x,y\nquery,q1.JPG,1.5,2\nreference,r0.jpg,0,0\n")
    ds = load_dataset(root)
    assert set(ds.positions) == {"query", "reference"}
    assert ds.positions["query"].shape == (3, 2)
    np.testing.assert_array_equal(ds.positions["query"][1], [1.5, 2.0])
    assert np.isnan(ds.positions["query"][0]).all()
    (root / "positions.csv").write_text("traverse,image,x,y\nimages,q1.JPG,1,2\n")
    with pytest.raises(DatasetError, match="unknown traverse 'images'"):
        load_dataset(root)


def test_positions_flag_without_file(tmp_path):
    root = _make_sequence(tmp_path / "d", meta={"positions": True})
    with pytest.raises(DatasetError, match="positions.csv is missing"):
        load_dataset(root)


# ----------------------------------------------------------------------------- writing


def _sources(folder: Path, n: int, prefix: str = "img") -> list[Path]:
    _touch_images(folder, [f"{prefix}{k:02d}.png" for k in range(n)])
    return sorted(folder.iterdir())


def test_write_load_round_trip_sequence(tmp_path):
    src = _sources(tmp_path / "src", 8)
    pairs = [(6, 1), (7, 2), ("img05.png", "img00.png")]
    out = write_dataset(tmp_path / "out", name="demo", kind="sequence", images=src, pairs=pairs,
                        description="d", source="s", license="l", ground_truth="g",
                        match_tolerance_frames=2)
    ds = load_dataset(out)
    assert ds.name == "demo" and ds.kind == "sequence"
    assert [p.name for p in ds.map_images] == [p.name for p in src]
    expect = np.zeros((8, 8), bool)
    expect[6, 1] = expect[7, 2] = expect[5, 0] = True
    np.testing.assert_array_equal(ds.ground_truth, expect)
    assert ds.match_tolerance_frames == 2
    assert ds.meta["license"] == "l" and ds.meta["layout_version"] == 1
    assert (out / "images" / "img03.png").read_bytes() == src[3].read_bytes()
    assert "write_dataset" in (out / "PROVENANCE.md").read_text()


def test_write_load_round_trip_traverses_renamed(tmp_path):
    ref = _sources(tmp_path / "a", 3, "z")
    qry = _sources(tmp_path / "b", 2, "a")[::-1]  # given order differs from name order
    out = write_dataset(tmp_path / "out", name="t", kind="traverses", reference=ref, query=qry,
                        pairs=[(0, 2), (1, 0)], rename=True)
    ds = load_dataset(out)
    assert (ds.n_query, ds.n_map) == (2, 3)
    assert ds.ground_truth[0, 2] and ds.ground_truth[1, 0] and ds.ground_truth.sum() == 2
    # query 0 of the dataset is the first *given* query source
    assert ds.query_images[0].read_bytes() == qry[0].read_bytes()
    assert "match_tolerance_frames" not in ds.meta


def test_write_refuses_bad_input(tmp_path):
    src = _sources(tmp_path / "src", 4)
    with pytest.raises(ValueError, match="captured after"):
        write_dataset(tmp_path / "o1", name="x", kind="sequence", images=src, pairs=[(0, 1)])
    with pytest.raises(ValueError, match="rename=True"):
        write_dataset(tmp_path / "o2", name="x", kind="sequence", images=src[::-1], pairs=[])
    write_dataset(tmp_path / "o3", name="x", kind="sequence", images=src, pairs=[])
    with pytest.raises(FileExistsError):
        write_dataset(tmp_path / "o3", name="x", kind="sequence", images=src, pairs=[])


def test_subset_sequence(tmp_path):
    src = _sources(tmp_path / "src", 8)
    out = write_dataset(tmp_path / "out", name="demo", kind="sequence", images=src,
                        pairs=[(6, 1), (7, 2), (5, 0)])
    ds = load_dataset(out)
    sub = subset_sequence(ds, [7, 2, 1, 6, 6])
    assert [p.name for p in sub.map_images] == ["img01.png", "img02.png", "img06.png", "img07.png"]
    np.testing.assert_array_equal(sub.ground_truth, ds.ground_truth[np.ix_([1, 2, 6, 7], [1, 2, 6, 7])])
    assert sub.ground_truth.sum() == 2
