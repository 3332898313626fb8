"""The generalisation features through the command line, in-process (``fabplace.cli.main``):
``evaluate --sequence/--baseline/--tolerance/--adapt`` on the real corridor dataset, and
``run --observations ... --sequence/--adapt`` on small random observation matrices.

Every expected figure is computed here independently (numpy thumbnails, brute-force maps),
never copied from a run. Tests on ../shared/data skip with a reason when it is absent.
"""
import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fabplace.chow_liu import ChowLiuTree
from fabplace.cli import main
from fabplace.datasets import load_dataset
from fabplace.encoder import ObservationEncoder
from fabplace.fabmap import FabMap
from fabplace.posterior import posterior
from fabplace.sequence import SequenceMatcher
from helpers import train_test_observations

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _dataset_path(name):
    path = DATA / name
    if not (path / "dataset.json").exists():
        pytest.skip(f"real dataset {path} not present (../shared/data is absent)")
    return path


@pytest.fixture(scope="module", autouse=True)
def _one_numba_thread():
    """Same numbers on any thread count; on a loaded 2-core machine OpenMP start-up per
    parallel region dominates, so run the kernels on one thread."""
    import numba

    n = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(n)


# ----------------------------------------------------------------------------- encoding cache
# Encoding the 222 corridor images is most of a run's time. The runs below use the same
# shipped models on the same images, so the (deterministic) encodings are memoised per
# encoder content and image list; everything after encoding runs for real each time.
_ENCODED: dict = {}


def _encoder_fingerprint(enc) -> str:
    h = hashlib.sha1(json.dumps(enc.get_config(), sort_keys=True, default=str).encode())
    if enc.uses_words:
        h.update(np.ascontiguousarray(enc.vocabulary.words_).tobytes())
    for g in enc.groups:
        for name, arr in sorted(g.binarizer.get_state().items()):
            h.update(name.encode())
            h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


_EXTRACTED: dict = {}


@pytest.fixture(scope="module")
def cached_encoding():
    """Memoise the deterministic, expensive steps: whole encodings (same encoder, same
    images) and SIFT extraction (same extractor, same pixels; --adapt re-extracts the
    reference images the evaluation already did)."""
    from fabplace.features import _OpenCVExtractor

    original = ObservationEncoder.encode_batch
    original_extract = _OpenCVExtractor.extract

    def extract(self, image):
        a = np.ascontiguousarray(image)
        key = (type(self).__name__, json.dumps(self.get_params(), sort_keys=True), a.shape, a.dtype.str,
               hashlib.sha1(a.tobytes()).hexdigest())
        if key not in _EXTRACTED:
            _EXTRACTED[key] = original_extract(self, image)
        return _EXTRACTED[key]

    def encode_batch(self, images, *, on_bad_image="error", progress=False, desc="encoding"):
        key = (_encoder_fingerprint(self), tuple(str(p) for p in images), on_bad_image)
        if key not in _ENCODED:
            _ENCODED[key] = original(self, images, on_bad_image=on_bad_image, progress=progress, desc=desc)
        batch = _ENCODED[key]
        return dataclasses.replace(batch, observations=batch.observations.copy(), features=list(batch.features),
                                   skipped=dict(batch.skipped), infos=list(batch.infos))

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ObservationEncoder, "encode_batch", encode_batch)
        mp.setattr(_OpenCVExtractor, "extract", extract)
        yield


def _evaluate(path, out, *extra):
    argv = ["evaluate", str(path), "--out", str(out), "--no-geometric", "--no-plots", "-q", *extra]
    assert main(argv) == 0
    return json.loads((Path(out) / "metrics.json").read_text())


@pytest.fixture(scope="module")
def corridor_run(tmp_path_factory, cached_encoding):
    path = _dataset_path("corridor")
    out = tmp_path_factory.mktemp("corridor_seq5")
    m = _evaluate(path, out, "--sequence", "5", "--baseline", "thumbnail")
    return path, out, m


# ----------------------------------------------------------------------------- evaluate
def test_corridor_sequence_metrics(corridor_run):
    _, out, m = corridor_run
    assert m["sequence_length"] == 5
    assert "sequence 5" in m["method"]
    assert "models" in m and "adaptation" in m
    assert m["adaptation"] is None  # not adapted
    assert isinstance(m["models"], str) and m["models"]
    assert set(m["recall_at"]) == {"1", "5", "10"}
    assert m["recall_at"]["1"] == m["accuracy"]
    r = m["recall_at"]
    assert r["1"] <= r["5"] <= r["10"] <= 1.0
    assert m["n_queries"] == 111
    table = (out / "metrics.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| corridor |")]
    assert any("| baseline: thumbnail |" in line for line in rows)
    assert any("sequence 5" in line for line in rows)
    assert len(rows) == 2


def _baseline_thumbnail(path) -> np.ndarray:
    """16 x 12 grey thumbnail, zero mean, unit norm, from the file itself (numpy only)."""
    bgr = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_COLOR)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float64)
    h, w = grey.shape
    assert (h % 12, w % 16) == (0, 0), "area averaging below assumes whole blocks"
    t = grey.reshape(12, h // 12, 16, w // 16).mean(axis=(1, 3)).ravel()
    t -= t.mean()
    return t / np.linalg.norm(t)


def test_corridor_baseline_equals_independent_thumbnail_matching(corridor_run):
    path, _, m = corridor_run
    ds = load_dataset(path)
    M = np.vstack([_baseline_thumbnail(p) for p in ds.map_images])
    Q = np.vstack([_baseline_thumbnail(p) for p in ds.query_images])
    C = Q @ M.T  # correlation of zero-mean unit-norm vectors
    best = C.argmax(axis=1)
    gt = ds.ground_truth
    has = gt.any(axis=1)
    want = float(np.mean(gt[np.flatnonzero(has), best[has]]))
    b = m["baseline"]
    assert abs(b["accuracy"] - want) <= 1e-12, (b["accuracy"], want)
    # Recall@K: a true reference among the K most correlated
    order = np.argsort(-C, axis=1, kind="stable")
    for k in (1, 5, 10):
        hit = [gt[i, order[i, :k]].any() for i in np.flatnonzero(has)]
        assert abs(b["recall_at"][str(k)] - float(np.mean(hit))) <= 1e-12, k
    assert b["recall_at"]["1"] == b["accuracy"]
    assert b["n_queries"] == len(ds.query_images) and b["n_positives"] == int(has.sum())


def test_corridor_tolerance_is_monotone(corridor_run, tmp_path):
    path, _, m0 = corridor_run
    m2 = _evaluate(path, tmp_path, "--sequence", "5", "--tolerance", "2")
    assert m0["match_tolerance_frames"] == 0 and m2["match_tolerance_frames"] == 2
    assert m2["accuracy"] >= m0["accuracy"]
    for k in ("1", "5", "10"):
        assert m2["recall_at"][k] >= m0["recall_at"][k]
    assert m2["n_positives"] >= m0["n_positives"]


def test_negative_sequence_length_exits_cleanly(tmp_path, capsys):
    for argv in (["evaluate", str(tmp_path), "--out", str(tmp_path / "o"), "--sequence", "-1", "-q"],
                 ["run", "--observations", str(tmp_path / "x.npy"), "--tree", str(tmp_path / "t.npz"),
                  "--out", str(tmp_path / "o"), "--sequence", "-1", "-q"]):
        with pytest.raises(SystemExit) as exc:  # argparse's usage error
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "--sequence: must be >= 0, got -1" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- --adapt
def test_adapt_fits_on_the_reference_run_only(tmp_path, monkeypatch, corridor_run):
    path = _dataset_path("corridor")
    ds = load_dataset(path)
    import fabplace.encoder
    import fabplace.evaluation.run
    import fabplace.images
    import fabplace.training
    from fabplace.training import load_models

    read = []

    def recording(original):
        def reader(p, *a, **kw):
            read.append(Path(p).resolve())
            return original(p, *a, **kw)
        return reader

    # every image reader a module uses (read_image_info: the encoder's bounded-resolution read)
    for name in ("read_image", "read_image_info"):
        original = getattr(fabplace.images, name)
        for mod in (fabplace.images, fabplace.training, fabplace.encoder):
            if hasattr(mod, name):
                monkeypatch.setattr(mod, name, recording(original))

    group_fits = []
    original_fit_groups = ObservationEncoder.fit_groups

    def recording_fit_groups(self, images, **kw):
        group_fits.append(len(images))
        return original_fit_groups(self, images, **kw)

    monkeypatch.setattr(ObservationEncoder, "fit_groups", recording_fit_groups)

    tree_fits = []
    original_tree_fit = ChowLiuTree.fit

    def recording_tree_fit(self, X, *a, **kw):
        tree_fits.append((self, np.array(X, copy=True)))
        return original_tree_fit(self, X, *a, **kw)

    monkeypatch.setattr(ChowLiuTree, "fit", recording_tree_fit)

    seen = {}

    def fake_evaluate(dataset, models, config, out_dir, **kw):
        # the protocol itself is covered above; here: what models reach it
        seen["models"], seen["read_before_evaluate"] = models, list(read)
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "metrics.md").write_text("| stub |\n")
        return {}

    monkeypatch.setattr(fabplace.evaluation.run, "evaluate_dataset", fake_evaluate)
    assert main(["evaluate", str(path), "--adapt", "--out", str(tmp_path), "--no-geometric",
                 "--no-plots", "-q"]) == 0

    reference = {Path(p).resolve() for p in ds.map_images}
    queries = {Path(p).resolve() for p in ds.query_images}
    assert reference.isdisjoint(queries)
    got = seen["read_before_evaluate"]
    assert set(got) == reference, "adaptation must read every reference image"
    assert not set(got) & queries, "adaptation read query images"
    assert group_fits == [len(reference)]
    assert len(tree_fits) == 1
    fitted_tree, X = tree_fits[0]
    models = seen["models"]
    assert models.tree is fitted_tree
    assert X.shape[0] == len(reference) == models.training_observations.shape[0]
    np.testing.assert_array_equal(X, models.training_observations)
    assert models.adaptation is not None
    assert models.adaptation["n_images"] == len(reference)
    assert models.adaptation["fitted_on"] == "reference run"
    assert "adapted" in models.source
    # the vocabulary is kept, and the tree's rows are the reference images' own encodings
    base = load_models()
    np.testing.assert_array_equal(models.encoder.vocabulary.words_, base.encoder.vocabulary.words_)
    idx = [0, 37, 110]
    enc, _ = models.encoder.encode_many([ds.map_images[i] for i in idx])
    np.testing.assert_array_equal(enc, models.training_observations[idx])


def test_adapt_refused_on_a_sequence_dataset(tmp_path, capsys):
    path = _dataset_path("lip6-outdoor")
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", str(path), "--adapt", "--out", str(tmp_path / "o"), "--no-plots", "-q"])
    msg = exc.value.code
    assert isinstance(msg, str) and "--adapt" in msg and "sequence" in msg
    assert "\n" not in msg.strip()
    assert not (tmp_path / "o" / "metrics.json").exists()


# ----------------------------------------------------------------------------- run --observations
@pytest.fixture(scope="module")
def matrices():
    train, test = train_test_observations(7, 60, 20)
    test[14:19] = test[2:7]  # a revisited stretch
    return train, test


def _brute_sequence_posteriors(tree, Z, window, L, smoothing):
    """Rebuild the map for every row, push the rows through a SequenceMatcher, posterior over
    the hypotheses that exist (new place + rows 0 .. i - 1 - window)."""
    n = Z.shape[0]
    P = np.zeros((n, n + 1))
    matcher = SequenceMatcher(L)
    for i in range(n):
        fm = FabMap(tree)
        m = max(i - window, 0)
        if m:
            fm.add(Z[:m])
        row = np.full(n + 1, -np.inf)
        row[: m + 1] = fm.compare(Z[i])[0]
        seq = matcher.push(row)
        P[i, : m + 1] = posterior(seq[: m + 1], smoothing=smoothing)
    return P


@pytest.mark.parametrize("window_args, window", [([], 3), (["--window", "1"], 3), (["--window", "5"], 5)])
def test_run_matrices_with_sequence(tmp_path, matrices, window_args, window):
    train, test = matrices
    np.save(tmp_path / "train.npy", train)
    np.save(tmp_path / "test.npy", test)
    out = tmp_path / "out"
    assert main(["run", "--observations", str(tmp_path / "test.npy"), "--train-observations",
                 str(tmp_path / "train.npy"), "--sequence", "3", *window_args, "--out", str(out), "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sequence_length"] == 3
    assert summary["window"] >= 3 and summary["window"] == window
    P = np.load(out / "posteriors.npy")
    n = test.shape[0]
    assert P.shape == (n, n + 1)
    n_places = np.maximum(np.arange(n) - window, 0)
    for i in range(n):
        live = 1 + n_places[i]
        assert P[i, :live].sum() == pytest.approx(1.0, abs=1e-12), i
        assert np.all(P[i, live:] == 0.0), i
        assert np.all(P[i, :live] > 0.0), i
    tree = ChowLiuTree().fit(train)
    want = _brute_sequence_posteriors(tree, test, window, 3, smoothing=0.99)
    np.testing.assert_allclose(P, want, rtol=0, atol=1e-12)
    # the sequence did change the answer (compared with single rows)
    single = tmp_path / "single"
    assert main(["run", "--observations", str(tmp_path / "test.npy"), "--train-observations",
                 str(tmp_path / "train.npy"), "--window", str(window), "--out", str(single), "-q"]) == 0
    assert not np.allclose(np.load(single / "posteriors.npy"), P)


def test_run_matrices_adapt(tmp_path, matrices):
    train, test = matrices
    np.save(tmp_path / "train.npy", train)
    np.save(tmp_path / "test.npy", test)
    np.save(tmp_path / "map.npy", train[:25])
    with pytest.raises(SystemExit) as exc:
        main(["run", "--observations", str(tmp_path / "test.npy"), "--train-observations",
              str(tmp_path / "train.npy"), "--adapt", "--out", str(tmp_path / "o"), "-q"])
    assert isinstance(exc.value.code, str) and "--map-observations" in exc.value.code
    assert not (tmp_path / "o" / "posteriors.npy").exists()
    # with the map: the tree is learnt from the map rows only
    out = tmp_path / "a"
    assert main(["run", "--observations", str(tmp_path / "test.npy"), "--map-observations",
                 str(tmp_path / "map.npy"), "--adapt", "--out", str(out), "-q"]) == 0
    assert json.loads((out / "summary.json").read_text())["adapted"] is True
    fm = FabMap(ChowLiuTree().fit(train[:25]))
    fm.add(train[:25])
    want = posterior(fm.compare(test), smoothing=0.99)
    np.testing.assert_allclose(np.load(out / "posteriors.npy"), want, rtol=0, atol=1e-12)
