"""Fuzzing ``datasets.load_dataset`` with random and malformed dataset folders (layout v1).

Each case builds a folder from drawn parts: a dataset.json (valid, with keys of random
type removed or replaced, not UTF-8, not JSON, absurdly nested or with 5000-digit
numbers), image folders (present, missing, empty, a file instead of a folder), the
ground-truth CSV (valid rows, unknown names, wrong header, extra fields, NUL bytes, binary)
and an optional positions.csv. The loader must return a consistent Dataset or raise a
one-line DatasetError naming a file of the folder.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.datasets import load_dataset
from fabplace.exceptions import FabplaceError

_SCALAR = (st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats()
           | st.text(max_size=8))
# one level of nesting is enough for a loader that expects scalars (and cheaper to draw)
_JSON = _SCALAR | st.lists(_SCALAR, max_size=2) | st.dictionaries(st.text(max_size=4), _SCALAR,
                                                                   max_size=2)
_KEYS = ["name", "kind", "layout_version", "match_tolerance_frames", "positions", "description"]
_NAMES = [f"{i:03d}.png" for i in range(5)]


@st.composite
def _meta(draw, kind):
    meta = {"name": "fz", "kind": kind, "layout_version": 1, "positions": False,
            "description": "", "source": "", "license": "", "ground_truth": ""}
    if draw(st.booleans()):
        meta["match_tolerance_frames"] = draw(st.integers(0, 3))
    how = draw(st.sampled_from(["valid", "mutate", "mutate", "mutate", "raw"]))
    if how == "valid":
        return json.dumps(meta).encode()
    if how == "mutate":
        for _ in range(draw(st.integers(1, 3))):
            key = draw(st.sampled_from(_KEYS))
            if draw(st.booleans()):
                meta.pop(key, None)
            else:
                meta[key] = draw(_JSON | st.sampled_from(["sequence", "traverses", 2, 0, -1, True]))
        return json.dumps(meta).encode()
    return draw(st.sampled_from([
        b"", b"[]", b"null", b"{", b"\xff\xfe{}", "\ufeff{}".encode(), b'{"kind": "sequence"}',
        b'{"layout_version": ' + b"9" * 5000 + b"}", b"[" * 100_000 + b"]" * 100_000,
        b'{"layout_version": 1, "kind": "sequence", "match_tolerance_frames": 1e400}',
        b'{"layout_version": NaN, "kind": "sequence"}',
    ]) | st.binary(max_size=60))


@st.composite
def _csv(draw, header, q_names, m_names):
    how = draw(st.sampled_from(["valid", "valid", "names", "header", "raw"]))
    lines = [",".join(header)]
    if how == "header":
        lines[0] = draw(st.sampled_from(["", "query", "match,query", "query,match,x", "a,b",
                                         "query;match", "\ufeffquery,reference"]))
    names = q_names + m_names + ["", "nope.png", "../000.png", "000.PNG", " 001.png"]
    for _ in range(draw(st.integers(0, 6))):
        if how == "names":
            row = [draw(st.sampled_from(names)), draw(st.sampled_from(names))]
            if draw(st.integers(0, 4)) == 0:
                row.append("extra")
        else:
            row = [draw(st.sampled_from(q_names)), draw(st.sampled_from(m_names))]
        lines.append(",".join(row))
    raw = "\n".join(lines).encode()
    if how == "raw":
        raw = draw(st.sampled_from([b"", b"\x00\x00", b"query,match\n\x00,\x00", b"\xff\xfe",
                                    b"query,match\n" + b"x" * 200_000, b'query,match\n"a']))
    return raw


_FOLDER_STATES = st.sampled_from(["images", "images", "images", "missing", "empty", "file"])
_POSITION_ROW = st.tuples(st.sampled_from(["images", "reference", "query", "other"]),
                          st.sampled_from(_NAMES),
                          st.sampled_from(["0", "1.5", "nan", "inf", "x", "1e999", ""]))


@st.composite
def _dataset_case(draw):
    """A folder description: kind, per-folder state and images, file contents."""
    kind = draw(st.sampled_from(["sequence", "traverses"]))
    folders = ["images"] if kind == "sequence" else ["reference", "query"]
    state = {}
    for f in folders:  # a non-empty subset of the names, drawn as a bit mask (cheap)
        mask = draw(st.integers(1, 2 ** len(_NAMES) - 1))
        state[f] = (draw(_FOLDER_STATES), [n for k, n in enumerate(_NAMES) if mask >> k & 1])
    q, m = ("images", "images") if kind == "sequence" else ("query", "reference")
    header = ("query", "match") if kind == "sequence" else ("query", "reference")
    meta = draw(_meta(kind)) if draw(st.integers(0, 9)) else None
    csv = draw(_csv(header, state[q][1], state[m][1])) if draw(st.integers(0, 9)) else None
    positions = None
    if draw(st.integers(0, 3)) == 0:
        rows = draw(st.lists(_POSITION_ROW, max_size=4))
        positions = "\n".join(["traverse,image,x,y"] + [f"{t},{n},{x},2" for t, n, x in rows])
    return kind, state, meta, csv, positions, draw(st.booleans())


def _sync_folder(path, state, names):
    """Bring ``path`` to ``state`` with as few file-system calls as possible (creating and
    removing folders is slow on some file systems, and this runs a thousand times)."""
    if state in ("missing", "file"):
        if path.is_dir():
            shutil.rmtree(path)
        if state == "file":
            path.write_bytes(b"x")
        elif path.exists():
            path.unlink()
        return
    if path.exists() and not path.is_dir():
        path.unlink()
    path.mkdir(exist_ok=True)
    want = set(names) | {".hidden.png", "notes.txt"} if state == "images" else set()
    have = {p.name for p in path.iterdir()}
    for n in have - want:
        (path / n).unlink()
    for n in want - have:
        (path / n).write_bytes(b"")  # the loader lists images, never decodes them


_WRITTEN: dict = {}


def _put(path, content):
    """Write (or remove, for None) ``path``, skipping the write when it already holds that."""
    raw = content.encode() if isinstance(content, str) else content
    if _WRITTEN.get(path, False) == raw and (raw is None) != path.is_file():
        return
    if raw is None:
        if path.exists():
            path.unlink()
    else:
        path.write_bytes(raw)
    _WRITTEN[path] = raw


@settings(max_examples=1000)
@given(_dataset_case())
def test_random_dataset_folders(fuzz_check, tmp_path_factory, case):
    kind, state, meta, csv, positions, allow_missing = case
    root = tmp_path_factory.getbasetemp() / "fuzzed_dataset"
    root.mkdir(exist_ok=True)
    for folder, (st_, names) in state.items():
        _sync_folder(root / folder, st_, names)
    csv_name = "loops.csv" if kind == "sequence" else "matches.csv"
    _put(root / "dataset.json", meta)
    _put(root / csv_name, csv)
    _put(root / "positions.csv", positions)
    ds = fuzz_check(load_dataset, root, allow_missing_images=allow_missing,
                    names=[root.name, "dataset.json", csv_name, "positions.csv"],
                    allowed=FabplaceError)
    if ds is not None:
        # dataset.json decides the kind (folders left from earlier cases may fit the other)
        assert ds.kind == ds.meta["kind"] and ds.kind in ("sequence", "traverses")
        assert ds.ground_truth.dtype == bool
        assert ds.ground_truth.shape == (ds.n_query, ds.n_map)
        assert ds.n_map >= 1 and ds.n_query >= 1
        if ds.kind == "sequence":
            assert not np.triu(ds.ground_truth).any()
        assert isinstance(ds.match_tolerance_frames, int) and ds.match_tolerance_frames >= 0
