"""A probe of bad inputs, tried as a new user would, through the real command line (in
process): every one must end in a clear one-line error (exit status 1 or 2, the message
naming what is wrong), never a traceback, a crash or silent success.

The count of cases here is the "inputs tried" figure of the README's Reliability section.
"""
from __future__ import annotations

import io
import json
import zipfile
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace.cli import main
from fabplace.training import shipped_model_dir

DEMO = Path(str(resources.files("fabplace") / "data" / "demo"))
IMAGES = DEMO / "images"
FIRST = sorted(IMAGES.iterdir())[0]


def _write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
    return path


def _npz(path: Path, **arrays) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _dataset(root: Path, meta: dict | str, *, images: int = 3, gt: str | None = None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    _write(root / "dataset.json", meta if isinstance(meta, str) else json.dumps(meta))
    (root / "images").mkdir(exist_ok=True)
    for p in sorted(IMAGES.iterdir())[:images]:
        (root / "images" / p.name).write_bytes(p.read_bytes())
    if gt is not None:
        _write(root / "loops.csv", gt)
    return root


def _models_dir(root: Path, corrupt: str, content: bytes) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    vocab = shipped_model_dir()
    for name in ("default.encoder.npz", "default.tree.npz", "default.train.npz"):
        (root / name).write_bytes(content if name == corrupt else (vocab / name).read_bytes())
    return root


def _png_bytes() -> bytes:
    return FIRST.read_bytes()


SEQ = {"name": "x", "kind": "sequence", "layout_version": 1, "match_tolerance_frames": 0}

# (id, argv builder(tmp) -> list[str], fragment the error must contain)
CASES = []


def case(name, fragment=""):
    def deco(fn):
        CASES.append(pytest.param(fn, fragment, id=name))
        return fn
    return deco


# ---- command-line values
for _flag, _val in [("--window", "-1"), ("--window", "3.7"), ("--window", "x"), ("--sequence", "-2"),
                    ("--tolerance", "-3"), ("--tolerance", "1.5"), ("--n-words", "0"), ("--n-words", "1"),
                    ("--seed", "-1"), ("--variant", "fabmap3"), ("--new-place", "magic"),
                    ("--extractor", "surf"), ("--binarization", "otsu"), ("--top-k-clusters", "0"),
                    ("--n-clusters", "0"), ("--baseline", "netvlad")]:
    case(f"evaluate{_flag}={_val}", _flag)(lambda t, f=_flag, v=_val: ["evaluate", str(DEMO), "--out", str(t / "o"), f, v])
for _flag, _val in [("--top", "-1"), ("--top", "0"), ("--top", "two")]:
    case(f"query{_flag}={_val}", _flag)(lambda t, f=_flag, v=_val: ["query", str(FIRST), "--map", str(t / "m.npz"), f, v])
for _frames in ["10:5", "5:5", "a:b", "7", "100:", ":0", "-1:-3"]:
    case(f"train-frames={_frames}", "--train-frames")(
        lambda t, fr=_frames: ["evaluate", str(DEMO), "--out", str(t / "o"), "--train", str(IMAGES),
                               "--train-frames", fr])
    case(f"vocab-frames={_frames}", "--frames")(
        lambda t, fr=_frames: ["vocab", str(IMAGES), "--frames", fr, "--out", str(t / "v.npz")])

# ---- configuration overrides
for _set, _frag in [("loop_closure.windw=3", "did you mean"), ("fabmap=1", "section"), ("nosuch.key=1", "unknown"),
                    ("loop_closure.motion_model=maybe", "boolean"), ("loop_closure.motion_model=2", "boolean"),
                    ("loop_closure.geometric_verification=", "boolean"), ("loop_closure.window=3.7", "integer"),
                    ("loop_closure.window=none", "integer"), ("loop_closure.threshold=0", "threshold"),
                    ("loop_closure.threshold=1.5", "threshold"), ("loop_closure.threshold=nan", "threshold"),
                    ("loop_closure.threshold=abc", "threshold"), ("fabmap.p_obs_given_exists=0.001", "inverted"),
                    ("fabmap.p_obs_given_absent=1", "p_obs_given_absent"), ("fabmap.smoothing=-0.1", "smoothing"),
                    ("fabmap.n_samples=0", "n_samples"), ("fabmap.variant=x", "variant"),
                    ("fabmap.model=tree", "model"), ("descriptor.similarity=l2", "similarity"),
                    ("descriptor.weight=-1", "weight"), ("sequence.length=-1", "length"),
                    ("sequence.temperature=0", "temperature"), ("sequence.contrast_window=0", "contrast_window"),
                    ("evaluation.recall_at=0", "recall_at"), ("evaluation.recall_at=[]", "recall_at"),
                    ("evaluation.match_tolerance_frames=-3", "match_tolerance"), ("random_state=-1", "random_state"),
                    ("loop_closure", "section.key=value"), ("=1", "empty key"), ("fabmap.variant.x=1", "not a section"),
                    ("loop_closure.consistency=0", "consistency"), ("loop_closure.verify_top_k=0", "verify_top_k"),
                    ("loop_closure.p_new_place=1", "p_new_place"), ("loop_closure.ratio=0", "ratio")]:
    case(f"set:{_set}", _frag)(lambda t, s=_set: ["evaluate", str(DEMO), "--out", str(t / "o"), "--set", s])
case("demo-set", "unknown")(lambda t: ["demo", "--out", str(t / "o"), "--set", "x.y=1"])
case("config-set", "boolean")(lambda t: ["config", "--set", "loop_closure.motion_model=of"])

# ---- output paths
for _cmd in ("run", "evaluate", "train", "compact"):
    case(f"{_cmd}-out-is-file", "--out")(
        lambda t, c=_cmd: [c, str(DEMO if c in ("evaluate", "compact") else IMAGES), "--out",
                           str(_write(t / "f", "x"))])
    case(f"{_cmd}-out-under-file", "--out")(
        lambda t, c=_cmd: [c, str(DEMO if c in ("evaluate", "compact") else IMAGES), "--out",
                           str(_write(t / "f", "x") / "sub")])
    case(f"{_cmd}-out-proc", "--out")(
        lambda t, c=_cmd: [c, str(DEMO if c in ("evaluate", "compact") else IMAGES), "--out", "/proc/fabplace-x"])
for _cmd in ("vocab", "features"):
    case(f"{_cmd}-out-is-folder", "--out")(lambda t, c=_cmd: [c, str(IMAGES), "--out", str(t)])
    case(f"{_cmd}-out-proc", "--out")(lambda t, c=_cmd: [c, str(IMAGES), "--out", "/proc/x.npz"])
case("tree-observations-out-proc", "--observations-out")(
    lambda t: ["tree", "--observations", "x.npy", "--out", str(t / "t.npz"), "--observations-out", "/proc/o.npz"])

# ---- input paths and datasets
case("evaluate-missing", "")(lambda t: ["evaluate", str(t / "nope"), "--out", str(t / "o")])
case("evaluate-empty-folder", "dataset.json")(lambda t: ["evaluate", str((t / "e").mkdir() or t / "e"), "--out", str(t / "o")])
case("evaluate-a-file", "")(lambda t: ["evaluate", str(FIRST), "--out", str(t / "o")])
case("run-missing", "no such file")(lambda t: ["run", str(t / "nope"), "--out", str(t / "o")])
case("run-no-images", "no images")(lambda t: ["run", str((t / "e").mkdir() or t / "e"), "--out", str(t / "o")])
case("run-nothing", "image folder")(lambda t: ["run", "--out", str(t / "o")])
case("vocab-no-images", "no images")(lambda t: ["vocab", str((t / "e").mkdir() or t / "e"), "--out", str(t / "v.npz")])
for _meta, _frag in [("{", "dataset.json"), ("[]", "dataset.json"), ("\xff\xfe", "dataset.json"),
                     (json.dumps({**SEQ, "kind": "loop"}), "kind"), (json.dumps({**SEQ, "layout_version": 9}), "layout"),
                     (json.dumps({k: v for k, v in SEQ.items() if k != "kind"}), "kind"),
                     (json.dumps({**SEQ, "match_tolerance_frames": "many"}), "match_tolerance"),
                     (json.dumps({**SEQ, "match_tolerance_frames": -4}), "match_tolerance"),
                     (json.dumps({**SEQ, "name": 5}), ""), (json.dumps({**SEQ, "kind": "traverses"}), "")]:
    case(f"dataset-meta:{_meta[:30]}", _frag)(
        lambda t, m=_meta: ["evaluate", str(_dataset(t / "ds", m)), "--out", str(t / "o")])
for _gt in ["", "a,b\n", "query,match\nx,y\n", "0,99\n", "0\n", "\x00\x01\x02"]:
    case(f"dataset-gt:{_gt[:12]!r}", "")(
        lambda t, g=_gt: ["evaluate", str(_dataset(t / "ds", SEQ, gt=g)), "--out", str(t / "o")])

# ---- model files
for _name in ("default.encoder.npz", "default.tree.npz", "default.train.npz"):
    for _label, _content in [("empty", b""), ("text", b"not a zip"), ("truncated", None), ("npy", None)]:
        def _build(t, n=_name, label=_label, content=_content):
            vocab = shipped_model_dir()
            if label == "truncated":
                content = (vocab / n).read_bytes()[:2000]
            elif label == "npy":
                buf = io.BytesIO()
                np.save(buf, np.zeros(3), allow_pickle=False)
                content = buf.getvalue()
            return ["evaluate", str(DEMO), "--out", str(t / "o"), "--models", str(_models_dir(t / "m", n, content))]
        case(f"models-{_name}-{_label}", _name)(_build)
case("models-missing-folder", "")(lambda t: ["evaluate", str(DEMO), "--out", str(t / "o"), "--models", str(t / "none")])
case("models-wrong-name", "")(lambda t: ["evaluate", str(DEMO), "--out", str(t / "o"), "--models-name", "nosuch"])


def _pickled_npz(t):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("__header__.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '|O', 'fortran_order': False, 'shape': (1,), }"
                    .ljust(128, b" ")[:127] + b"\n" + b"\x80\x04K\x01.")
    return buf.getvalue()


case("models-pickled-object-array", "default.tree.npz")(
    lambda t: ["evaluate", str(DEMO), "--out", str(t / "o"), "--models",
               str(_models_dir(t / "m", "default.tree.npz", _pickled_npz(t)))])

# ---- observation matrices and trees for `run --observations`
for _label, _maker in [
    ("negative", lambda p: np.save(p, np.full((4, 5), -1.0))), ("nan", lambda p: np.save(p, np.full((4, 5), np.nan))),
    ("3d", lambda p: np.save(p, np.zeros((2, 3, 4)))), ("empty", lambda p: np.save(p, np.zeros((0, 5)))),
    ("text", lambda p: p.write_bytes(b"hello")), ("object", lambda p: np.save(p, np.array([{}], dtype=object))),
    ("strings", lambda p: np.save(p, np.array([["a", "b"]]))),
]:
    case(f"observations-{_label}", "")(
        lambda t, m=_maker: (m(t / "z.npy"), ["run", "--observations", str(t / "z.npy"), "--train-observations",
                                              str(t / "z.npy"), "--out", str(t / "o")])[1])
case("observations-checkpoint", "--checkpoint-every")(
    lambda t: (np.save(t / "z.npy", np.eye(4, dtype=np.uint8)), ["run", "--observations", str(t / "z.npy"),
                                                                 "--checkpoint-every", "5", "--out", str(t / "o")])[1])
case("run-checkpoint-negative", "--checkpoint-every")(
    lambda t: ["run", str(IMAGES), "--checkpoint-every", "-2", "--out", str(t / "o")])
case("run-resume-without-checkpoint", "checkpoint")(
    lambda t: ["run", str(IMAGES), "--resume", "--out", str(t / "o")])
case("run-on-bad-image-choice", "--on-bad-image")(
    lambda t: ["run", str(IMAGES), "--on-bad-image", "ignore", "--out", str(t / "o")])
case("run-max-side-negative", "--max-side")(lambda t: ["run", str(IMAGES), "--max-side", "-1", "--out", str(t / "o")])
case("evaluate-bad-frame-error", "x_bad.png")(
    lambda t: ["evaluate", str((_dataset(t / "ds", SEQ, images=4, gt="query,match\n"),
                                _write(t / "ds" / "images" / "x_bad.png", b"garbage"))[0]), "--out", str(t / "o")])
case("observations-no-tree", "--tree")(
    lambda t: (np.save(t / "z.npy", np.eye(4, dtype=np.uint8)), ["run", "--observations", str(t / "z.npy"),
                                                                 "--out", str(t / "o")])[1])
case("observations-words-mismatch", "words")(
    lambda t: (np.save(t / "z.npy", np.eye(4, dtype=np.uint8)), np.save(t / "w.npy", np.eye(6, dtype=np.uint8)),
               ["run", "--observations", str(t / "z.npy"), "--train-observations", str(t / "w.npy"),
                "--out", str(t / "o")])[2])
for _label, _yaml in [
    ("rows-mismatch", "%YAML:1.0\n---\nChowLiuTree: !!opencv-matrix\n   rows: 4\n   cols: 3\n   dt: d\n   data: [ 0., 1., 2. ]\n"),
    ("dt-q", "%YAML:1.0\n---\nChowLiuTree: !!opencv-matrix\n   rows: 4\n   cols: 1\n   dt: q\n   data: [ 0., 1., 2., 3. ]\n"),
    ("garbage", "%YAML:1.0\n---\n: : :\n"), ("no-node", "%YAML:1.0\n---\nOther: 1\n"), ("empty", ""),
    ("all-p-one", "%YAML:1.0\n---\nChowLiuTree: !!opencv-matrix\n   rows: 4\n   cols: 2\n   dt: d\n   data: [ 0., 0., 1., 1., 1., 1., 1., 1. ]\n"),
]:
    case(f"tree-yaml-{_label}", "tree.yml")(
        lambda t, y=_yaml: (np.save(t / "z.npy", np.eye(2, dtype=np.uint8)), _write(t / "tree.yml", y),
                            ["run", "--observations", str(t / "z.npy"), "--tree", str(t / "tree.yml"),
                             "--out", str(t / "o")])[2])
for _label, _arrays in [("no-header", {"a": np.zeros(2)}),
                        ("header-params-list", {"__header__": np.frombuffer(json.dumps(
                            {"format": "fabplace", "kind": "chow_liu_tree", "format_version": 1, "params": []}).encode(), np.uint8)}),
                        ("future-version", {"__header__": np.frombuffer(json.dumps(
                            {"format": "fabplace", "kind": "chow_liu_tree", "format_version": 99}).encode(), np.uint8)}),
                        ("wrong-kind", {"__header__": np.frombuffer(json.dumps(
                            {"format": "fabplace", "kind": "place_map", "format_version": 1}).encode(), np.uint8)})]:
    case(f"tree-npz-{_label}", "tree.npz")(
        lambda t, a=_arrays: (np.save(t / "z.npy", np.eye(2, dtype=np.uint8)), _npz(t / "tree.npz", **a),
                              ["run", "--observations", str(t / "z.npy"), "--tree", str(t / "tree.npz"),
                               "--out", str(t / "o")])[2])

# ---- query: maps
case("query-missing-map", "m.npz")(lambda t: ["query", str(FIRST), "--map", str(t / "m.npz")])
case("query-map-text", "m.npz")(lambda t: ["query", str(FIRST), "--map", str(_write(t / "m.npz", "x"))])
case("query-map-params-list", "m.npz")(
    lambda t: ["query", str(FIRST), "--map", str(_npz(t / "m.npz", __header__=np.frombuffer(json.dumps(
        {"format": "fabplace", "kind": "place_map", "format_version": 1, "params": []}).encode(), np.uint8)))])
case("query-missing-image", "nope.png")(lambda t: ["query", str(t / "nope.png"), "--map", str(t / "m.npz")])

# ---- images
for _label, _data in [("empty", b""), ("random", bytes(range(256)) * 4), ("truncated-png", None),
                      ("text-as-png", b"hello world")]:
    case(f"features-image-{_label}", "x.png")(
        lambda t, label=_label, d=_data: ["features", str(_write(t / "x.png", _png_bytes()[:300] if label == "truncated-png" else d))])
    case(f"query-image-{_label}", "x.png")(
        lambda t, label=_label, d=_data: ["query", str(_write(t / "x.png", _png_bytes()[:300] if label == "truncated-png" else d)),
                                          "--map", str(t / "m.npz")])


def _one_line_error(text: str) -> bool:
    lines = [ln for ln in text.strip().splitlines() if not ln.startswith(("WARNING", "usage:", "  "))]
    return len(lines) == 1


@pytest.mark.parametrize("build, fragment", CASES)
def test_bad_input_gives_a_one_line_error(build, fragment, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = build(tmp_path) + ["-q"]
    try:
        code = main(argv)
        message = ""
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
        message = "" if isinstance(exc.code, int) or exc.code is None else str(exc.code)
    err = message + capsys.readouterr().err
    assert code not in (0, None), f"accepted: {argv}"
    assert "Traceback" not in err
    assert _one_line_error(err), err
    assert fragment in err, err


def test_probe_is_large():
    # the README quotes this count; keep the probe at least as large as the one in the issue
    assert len(CASES) >= 150
