import numpy as np
import pytest

from fabplace.compact import CompactMap, build_compact_map
from fabplace.exceptions import FormatError
from fabplace.io import load_npz, save_npz


def random_map(n=30, d=6, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)), rng.uniform(0, 10, size=(n, 2))


# ------------------------------------------------------------------ representatives
def test_representatives_hand_example():
    X = np.array([[0.0, 0.0], [2.0, 0.0], [10.0, 10.0], [4.0, 2.0]])
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0], [2.0, 3.0]])
    cm = CompactMap.from_labels(X, [7, 7, 3, 7], positions=pos)
    assert cm.n_clusters == 2
    np.testing.assert_array_equal(cm.label_values, [3, 7])
    np.testing.assert_array_equal(cm.labels, [1, 1, 0, 1])
    np.testing.assert_allclose(cm.representatives, [[10.0, 10.0], [2.0, 2.0 / 3.0]])
    np.testing.assert_allclose(cm.cluster_positions, [[5.0, 5.0], [1.0, 1.0]])
    np.testing.assert_array_equal(cm.members(0), [2])
    np.testing.assert_array_equal(cm.members(1), [0, 1, 3])
    np.testing.assert_array_equal(cm.cluster_sizes, [1, 3])
    np.testing.assert_array_equal(cm.indptr, [0, 1, 4])


@pytest.mark.parametrize("metric", ["euclidean", "cosine", "correlation"])
def test_representatives_are_member_means(metric):
    X, pos = random_map(40, 5, seed=1)
    labels = np.random.default_rng(2).choice([0, 4, 5, 11, 30], size=40)
    cm = CompactMap.from_labels(X, labels, positions=pos, metric=metric)
    for a, value in enumerate(cm.label_values):
        members = np.flatnonzero(labels == value)
        np.testing.assert_array_equal(cm.members(a), members)
        np.testing.assert_allclose(cm.representatives[a], X[members].mean(axis=0), rtol=1e-13)
        np.testing.assert_allclose(cm.cluster_positions[a], pos[members].mean(axis=0), rtol=1e-13)
    assert cm.metric == metric
    assert sum(len(m) for m in cm.member_lists()) == 40


def test_singleton_representative_is_the_descriptor_bitwise():
    X, _ = random_map(12, 7, seed=3)
    cm = CompactMap.from_labels(X, np.arange(12)[::-1])
    # reversed labels: cluster a holds image 11 - a
    np.testing.assert_array_equal(cm.representatives, X[::-1])


def test_non_contiguous_labels_and_excluded_images():
    X, _ = random_map(6, 3)
    cm = CompactMap.from_labels(X, [10, -1, 10, 2, -1, 99])
    np.testing.assert_array_equal(cm.labels, [1, -1, 1, 0, -1, 2])
    np.testing.assert_array_equal(cm.label_values, [2, 10, 99])
    np.testing.assert_array_equal(cm.indices, [3, 0, 2, 5])
    assert cm.n_images == 6 and cm.n_clusters == 3


def test_arrays_are_read_only():
    X, _ = random_map(5, 2)
    cm = CompactMap.from_labels(X, [0, 0, 1, 1, 1])
    with pytest.raises(ValueError):
        cm.representatives[0, 0] = 1.0
    with pytest.raises(ValueError):
        cm.labels[0] = 1


# ------------------------------------------------------------------ invalid input
@pytest.mark.parametrize(
    "descriptors, labels, match",
    [
        (np.array([[0.0, np.nan], [1.0, 1.0]]), [0, 1], "NaN"),
        (np.array([[0.0, np.inf], [1.0, 1.0]]), [0, 1], "NaN or infinite"),
        (np.zeros(4), [0, 1, 2, 3], "2-D"),
        (np.zeros((0, 3)), [], "empty"),
        (np.zeros((3, 0)), [0, 1, 2], "no columns"),
        (np.zeros((3, 2)), [0, 1], "3 map images"),
        (np.zeros((3, 2)), [[0, 1, 2]], "1-D"),
        (np.zeros((3, 2)), [0, 1.5, 2], "integers"),
        (np.zeros((3, 2)), [0, -2, 1], ">= 0"),
        (np.zeros((3, 2)), [-1, -1, -1], "no image"),
    ],
)
def test_from_labels_rejects_bad_input(descriptors, labels, match):
    with pytest.raises(ValueError, match=match):
        CompactMap.from_labels(descriptors, labels)


def test_from_labels_type_and_option_errors():
    X, _ = random_map(4, 2)
    with pytest.raises(TypeError):
        CompactMap.from_labels(np.array([["a", "b"]] * 4), [0, 0, 1, 1])
    with pytest.raises(TypeError):
        CompactMap.from_labels(X, np.array(["a", "b", "c", "d"]))
    with pytest.raises(ValueError, match="metric"):
        CompactMap.from_labels(X, [0, 0, 1, 1], metric="manhattan")
    with pytest.raises(ValueError, match="positions"):
        CompactMap.from_labels(X, [0, 0, 1, 1], positions=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        CompactMap.from_labels(X, [0, 0, 1, 1], positions=np.full((4, 2), np.nan))


# ------------------------------------------------------------------ downsample baseline
@pytest.mark.parametrize("n, n_c", [(23, 5), (20, 5), (10, 10), (10, 1), (7, 3), (100, 33)])
def test_downsample_keeps_exactly_n_c_images(n, n_c):
    X, pos = random_map(n, 4, seed=n)
    cm = build_compact_map(X, n_c, method="downsample", positions=pos)
    step = n // n_c
    kept = np.array([k * step for k in range(n_c)])
    assert cm.n_clusters == n_c
    np.testing.assert_array_equal(cm.indices, kept)
    np.testing.assert_array_equal(cm.cluster_sizes, np.ones(n_c))
    np.testing.assert_array_equal(cm.representatives, X[kept])
    expect = np.full(n, -1)
    expect[kept] = np.arange(n_c)
    np.testing.assert_array_equal(cm.labels, expect)
    assert cm.n_images == n  # non-kept images stay for evaluation
    assert cm.method == "downsample" and cm.params["step"] == step


@pytest.mark.parametrize("n_clusters, exc", [(0, ValueError), (11, ValueError), (-1, ValueError),
                                             (2.5, TypeError), (True, TypeError)])
def test_n_clusters_out_of_range(n_clusters, exc):
    X, _ = random_map(10, 3)
    with pytest.raises(exc, match="n_clusters"):
        build_compact_map(X, n_clusters, method="downsample")


def test_build_rejects_bad_options():
    X, _ = random_map(10, 3)
    with pytest.raises(ValueError, match="method"):
        build_compact_map(X, 2, method="kmeans")
    with pytest.raises(ValueError, match="metric"):
        build_compact_map(X, 2, method="downsample", metric="l1")
    with pytest.raises(ValueError, match="no extra parameters"):
        build_compact_map(X, 2, method="downsample", n_neighbors=3)
    with pytest.raises(ValueError, match="NaN"):
        X2 = X.copy()
        X2[3, 1] = np.nan
        build_compact_map(X2, 2, method="downsample")


@pytest.mark.parametrize("method", ["spectral", "som"])
def test_build_with_clustering(method):
    rng = np.random.default_rng(0)
    X = np.vstack([rng.normal(0.0, 0.1, (15, 3)), rng.normal(5.0, 0.1, (15, 3))])
    kw = {"n_neighbors": 5} if method == "spectral" else {"n_epochs": 20}
    cm = build_compact_map(X, 2, method=method, random_state=0, **kw)
    assert cm.method == method
    assert 1 <= cm.n_clusters <= 2
    for a in range(cm.n_clusters):
        np.testing.assert_allclose(cm.representatives[a], X[cm.members(a)].mean(axis=0))
    if method == "spectral":
        # two well-separated blobs: perfect purity
        assert cm.n_clusters == 2
        assert len(set(cm.labels[:15])) == 1 and len(set(cm.labels[15:])) == 1
        assert cm.labels[0] != cm.labels[-1]
    again = build_compact_map(X, 2, method=method, random_state=0, **kw)
    np.testing.assert_array_equal(again.labels, cm.labels)


# ------------------------------------------------------------------ save / load
@pytest.mark.parametrize("with_positions", [True, False])
def test_save_load_round_trip(tmp_path, with_positions):
    X, pos = random_map(25, 4, seed=5)
    labels = np.random.default_rng(6).choice([-1, 3, 8, 20], size=25)
    labels[:3] = [3, 8, 20]
    cm = CompactMap(X, labels, positions=pos if with_positions else None, metric="cosine",
                    method="spectral", params={"n_clusters": 3, "sigma": 0.5, "grid": (1, 3)})
    path = cm.save(tmp_path / "cm")
    assert path.suffix == ".npz"
    back = CompactMap.load(path)
    for name in ("descriptors", "labels", "label_values", "representatives", "indptr",
                 "indices", "cluster_sizes"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cm, name))
    if with_positions:
        np.testing.assert_array_equal(back.positions, cm.positions)
        np.testing.assert_array_equal(back.cluster_positions, cm.cluster_positions)
    else:
        assert back.positions is None and back.cluster_positions is None
    assert back.metric == "cosine" and back.method == "spectral"
    assert back.params == {"n_clusters": 3, "sigma": 0.5, "grid": [1, 3]}


def test_downsample_round_trip(tmp_path):
    X, pos = random_map(17, 3)
    cm = build_compact_map(X, 4, method="downsample", positions=pos)
    back = CompactMap.load(cm.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.labels, cm.labels)
    np.testing.assert_array_equal(back.representatives, cm.representatives)
    assert back.params == cm.params


def test_truncated_file_raises_format_error(tmp_path):
    X, _ = random_map(20, 4)
    path = CompactMap.from_labels(X, np.arange(20) % 3).save(tmp_path / "cm.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError):
        CompactMap.load(path)
    path.write_bytes(b"not a zip at all")
    with pytest.raises(FormatError):
        CompactMap.load(path)
    with pytest.raises(FormatError):
        CompactMap.load(tmp_path / "missing.npz")


def _write(path, **over):
    X, _ = random_map(6, 2)
    cm = CompactMap.from_labels(X, [0, 0, 1, 1, 2, 2])
    arrays = {"descriptors": cm.descriptors, "labels": cm.labels,
              "label_values": cm.label_values, "representatives": cm.representatives}
    arrays.update(over)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    return save_npz(path, "compact_map", arrays, format_version=1,
                    params={"metric": "euclidean", "method": "labels"})


@pytest.mark.parametrize(
    "over",
    [
        {"labels": np.array([0, 0, 1, 1, 2])},               # labels length != N
        {"labels": np.array([0, 0, 1, 1, 2, 5])},            # label outside range
        {"labels": np.array([0, 0, 0, 0, 2, 2])},            # cluster 1 empty
        {"label_values": np.array([0, 1])},                  # n_c mismatch
        {"representatives": np.zeros((3, 3))},               # wrong D
        {"representatives": np.zeros((3, 2))},               # not the member means
        {"descriptors": np.zeros(6)},                        # not 2-D
        {"positions": np.zeros((5, 2))},                     # wrong N
        {"labels": np.array([0.0, 0, 1, 1, 2, 2])},          # float labels
        {"representatives": None},                           # missing array
    ],
)
def test_inconsistent_file_raises_format_error(tmp_path, over):
    path = _write(tmp_path / "bad.npz", **over)
    with pytest.raises(FormatError):
        CompactMap.load(path)


def test_wrong_kind_raises_format_error(tmp_path):
    path = save_npz(tmp_path / "other.npz", "vocabulary", {"a": np.zeros(2)}, format_version=1)
    with pytest.raises(FormatError, match="compact_map"):
        CompactMap.load(path)


def test_saved_file_has_no_pickle(tmp_path):
    X, _ = random_map(8, 2)
    path = CompactMap.from_labels(X, np.arange(8) % 2).save(tmp_path / "cm.npz")
    arrays, header = load_npz(path, "compact_map", max_version=1)  # allow_pickle=False inside
    assert header["format_version"] == 1
    assert all(a.dtype != object for a in arrays.values())
