"""Training on several environments (issue 9, item 4): the pooled map sides of several
datasets, ``scripts/train_default_vocab.py --datasets`` and the leave-one-out training sets.

Datasets here are tiny synthetic folders (random textures of 96x72 pixels: the edge histogram
needs that much), written with :func:`fabplace.datasets.write_dataset`; what a training step
may read is checked against each dataset's own query list, never against copied figures.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import fabplace.evaluation.run as run_module
import fabplace.training as training_module
from fabplace.config import resolve_config
from fabplace.datasets import load_dataset, write_dataset
from fabplace.evaluation.leave_one_out import leave_one_out, map_side_images, pooled_map_side_images
from fabplace.io import load_observations
from fabplace.training import load_models

ROOT = Path(__file__).resolve().parents[1]


def _texture(rng: np.random.Generator, shape=(72, 96)) -> np.ndarray:
    """A colour image with blobs and corners, so SIFT finds keypoints."""
    small = rng.integers(0, 256, size=(shape[0] // 8, shape[1] // 8, 3), dtype=np.uint8)
    img = cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    for _ in range(6):
        c = (int(rng.integers(0, shape[1])), int(rng.integers(0, shape[0])))
        cv2.circle(img, c, int(rng.integers(3, 9)), tuple(int(v) for v in rng.integers(0, 256, 3)), -1)
    return img


def _frames(folder: Path, n: int, seed: int, prefix: str) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        p = folder / f"{prefix}{i:04d}.png"
        cv2.imwrite(str(p), _texture(rng))
        paths.append(p)
    return paths


def _sequence(root: Path, name: str, n: int, first_revisit: int, seed: int) -> Path:
    frames = _frames(root / f"{name}-src", n, seed, "f")
    pairs = [(q, q - first_revisit) for q in range(first_revisit, n)]
    return write_dataset(root / name, name=name, kind="sequence", images=frames, pairs=pairs)


def _traverses(root: Path, name: str, n_ref: int, n_query: int, seed: int) -> Path:
    ref = _frames(root / f"{name}-ref", n_ref, seed, "r")
    qry = _frames(root / f"{name}-qry", n_query, seed + 1000, "q")
    pairs = [(q, min(q, n_ref - 1)) for q in range(n_query)]
    return write_dataset(root / name, name=name, kind="traverses", reference=ref, query=qry, pairs=pairs)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("multi_env")
    _sequence(root, "seq-a", n=14, first_revisit=9, seed=1)
    _traverses(root, "trav-b", n_ref=7, n_query=5, seed=2)
    _traverses(root, "trav-c", n_ref=11, n_query=4, seed=3)
    return root


def _query_images(ds) -> set[str]:
    """Images a model must never be trained on: queries, and a sequence's frames from its
    first listed revisit on."""
    if ds.kind == "traverses":
        return {str(p) for p in ds.query_images}
    gt = np.asarray(ds.ground_truth, dtype=bool)
    first = int(np.flatnonzero(gt.any(axis=1))[0])
    return {str(p) for p in ds.map_images[first:]}


# ----------------------------------------------------------------------------- map sides
@pytest.mark.parametrize("cap", [None, 1, 3, 5, 100])
def test_pooled_map_sides_are_the_map_sides_in_order_capped_and_never_a_query(data, cap):
    datasets = [load_dataset(data / n) for n in ("seq-a", "trav-b", "trav-c")]
    images, sources = pooled_map_side_images(datasets, max_per_dataset=cap)
    start = 0
    for ds, src in zip(datasets, sources):
        full = map_side_images(ds)
        n = len(full) if cap is None else min(cap, len(full))
        part = images[start:start + n]
        start += n
        assert src == {"dataset": ds.name, "n_images": n, "first_image": part[0].name,
                       "last_image": part[-1].name}
        # evenly spaced picks of the full map side, first and last kept when n >= 2
        assert part == [full[i] for i in sorted(set(np.linspace(0, len(full) - 1, n).round().astype(int)))]
        if n >= 2:
            assert part[0] == full[0] and part[-1] == full[-1]
        assert not {str(p) for p in part} & _query_images(ds)
    assert start == len(images)


def test_map_side_of_a_sequence_stops_before_its_first_revisit(data):
    ds = load_dataset(data / "seq-a")
    assert [p.name for p in map_side_images(ds)] == [p.name for p in ds.map_images[:9]]


@pytest.mark.parametrize("bad", [0, -2, 2.5, True])
def test_bad_cap_is_one_clear_error(data, bad):
    ds = load_dataset(data / "trav-b")
    with pytest.raises(ValueError, match="max_images"):
        map_side_images(ds, max_images=bad)


def test_pooling_refuses_nothing_and_duplicates(data):
    ds = load_dataset(data / "trav-b")
    with pytest.raises(ValueError, match="at least one"):
        pooled_map_side_images([])
    with pytest.raises(ValueError, match="more than once"):
        pooled_map_side_images([ds, load_dataset(data / "trav-b")])


# ----------------------------------------------------------------------------- the script
def _script():
    spec = importlib.util.spec_from_file_location("train_default_vocab", ROOT / "scripts" / "train_default_vocab.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_train_default_vocab_datasets_writes_both_bundles_with_the_recipe(data, tmp_path):
    out = tmp_path / "multi"
    _script().main(["--data", str(data), "--out", str(out), "--datasets", "seq-a", "trav-c",
                    "--max-per-dataset", "6", "--n-words", "12"])
    datasets = [load_dataset(data / n) for n in ("seq-a", "trav-c")]
    _, expected_sources = pooled_map_side_images(datasets, max_per_dataset=6)
    n_images = sum(s["n_images"] for s in expected_sources)
    for name in ("bow", "default"):
        models = load_models(out, name)
        X, header = load_observations(out / f"{name}.train.npz")
        params = header["params"]
        assert X.shape[0] == n_images == models.training_observations.shape[0]
        assert params["datasets"] == expected_sources
        assert params["max_per_dataset"] == 6 and params["n_images"] == n_images
        assert params["n_words"] == 12 and models.encoder.vocabulary.n_words == 12
    assert load_models(out, "default").encoder.n_bits > load_models(out, "bow").encoder.n_bits


@pytest.mark.parametrize("argv, message", [
    (["--max-per-dataset", "5"], "needs --datasets"),
    (["--datasets", "seq-a", "--max-per-dataset", "0"], "at least 1"),
    (["--datasets", "seq-a", "--orb"], "--orb"),
])
def test_train_default_vocab_bad_options_exit_with_a_message(data, tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        _script().main(["--data", str(data), "--out", str(tmp_path)] + argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


# ----------------------------------------------------------------------------- leave-one-out sets
@pytest.fixture
def recorded(monkeypatch):
    """Replace training and evaluation by recorders: the training sets are what is tested."""
    calls = {"train": [], "evaluate": []}

    class _Fake:
        source = ""

    def fake_train(images, **kw):
        calls["train"].append([str(p) for p in images])
        return _Fake()

    def fake_evaluate(dataset, models, cfg, out, **kw):
        calls["evaluate"].append((dataset.name, Path(out).name, kw.get("baseline")))
        return {"accuracy": 0.5, "recall_at_100_precision": 0.1, "average_precision": 0.2,
                "baseline": {"accuracy": 0.3}}

    monkeypatch.setattr(training_module, "train_models", fake_train)
    monkeypatch.setattr(run_module, "evaluate_dataset", fake_evaluate)
    return calls


@pytest.mark.parametrize("sources, held_out", [("all", None), ("each", None), ("both", None),
                                               ("both", ["trav-b"]), ("each", ["seq-a", "trav-c"])])
def test_leave_one_out_trains_on_the_requested_sets_and_never_on_the_held_out_one(
        data, tmp_path, recorded, sources, held_out):
    datasets = [load_dataset(data / n) for n in ("seq-a", "trav-b", "trav-c")]
    by_name = {d.name: d for d in datasets}
    rows = leave_one_out(datasets, resolve_config([]), tmp_path, shipped_models=object(),
                         max_train_per_dataset=4, held_out=held_out, sources=sources)
    held_names = [d.name for d in datasets if held_out is None or d.name in held_out]
    per_held = {"all": 1, "each": 2, "both": 3}[sources]
    assert [r["dataset"] for r in rows] == [n for n in held_names for _ in range(per_held)]
    assert len(recorded["train"]) == len(rows)
    for row, trained in zip(rows, recorded["train"]):
        held = by_name[row["dataset"]]
        everything_of_held = {str(p) for p in held.map_images} | {str(p) for p in held.query_images}
        assert not set(trained) & everything_of_held
        others = [d for d in datasets if d is not held]
        names = [part.split(" (")[0] for part in row["trained_on"].split(", ")]
        assert row["n_sources"] == len(names) and set(names) <= {d.name for d in others}
        expected, _ = pooled_map_side_images([by_name[n] for n in names], max_per_dataset=4)
        assert trained == [str(p) for p in expected]
    # the set of all others first, then each alone; the shipped models once per dataset
    for name in held_names:
        counts = [r["n_sources"] for r in rows if r["dataset"] == name]
        assert counts == {"all": [2], "each": [1, 1], "both": [2, 1, 1]}[sources]
        shipped = [e for e in recorded["evaluate"] if e[0] == name and e[1] == "shipped"]
        assert len(shipped) == 1


def test_leave_one_out_refuses_unknown_choices(data, tmp_path, recorded):
    datasets = [load_dataset(data / n) for n in ("seq-a", "trav-b")]
    with pytest.raises(ValueError, match="sources"):
        leave_one_out(datasets, resolve_config([]), tmp_path, sources="some")
    with pytest.raises(ValueError, match="held_out"):
        leave_one_out(datasets, resolve_config([]), tmp_path, held_out=["nowhere"])
    with pytest.raises(ValueError, match="more than once"):
        leave_one_out([datasets[0], load_dataset(data / "seq-a")], resolve_config([]), tmp_path)
    assert recorded["train"] == []


def test_leave_one_out_script_passes_its_options_and_writes_the_table(data, tmp_path, recorded, monkeypatch):
    spec = importlib.util.spec_from_file_location("leave_one_out_script", ROOT / "scripts" / "leave_one_out.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    monkeypatch.setattr(script, "load_models", lambda: pytest.fail("--no-shipped must not load the shipped models"))
    out = tmp_path / "loo"
    assert script.main(["--out", str(out), "--data", str(data), "--datasets", "seq-a", "trav-b", "trav-c",
                        "--held-out", "trav-c", "--sources", "each", "--no-shipped", "--max-train", "3"]) == 0
    assert [e[0] for e in recorded["evaluate"]] == ["trav-c", "trav-c"]  # no shipped evaluation
    table = (out / "leave_one_out.md").read_text().strip().splitlines()
    assert len(table) == 2 + 2 and all("trav-c" in line for line in table[2:])
    assert "seq-a (3)" in table[2] and "trav-b (3)" in table[3]
