"""openFABMAP's plain-text results (the n x n confusion matrix of its command-line sample)."""
import numpy as np
import pytest

from fabplace.exceptions import FormatError
from fabplace.openfabmap_io import read_text_results, write_text_results


def _posteriors(n, seed=0):
    rng = np.random.default_rng(seed)
    P = np.zeros((n, n + 1))
    for i in range(n):
        w = rng.random(i + 1)
        P[i, : i + 1] = w / w.sum()
    return P


def _cpp_text(P):
    """What openFABMAPcli writes: diagonal = new place, (i, j < i) = place j, `<< value << " "`
    with C++'s default 6 significant digits."""
    n = P.shape[0]
    M = np.zeros((n, n))
    for i in range(n):
        M[i, i] = P[i, 0]
        M[i, :i] = P[i, 1: i + 1]
    return "".join(" ".join(f"{v:.6g}" for v in row) + " \n" for row in M)


def test_reads_what_openfabmap_writes(tmp_path):
    P = _posteriors(7)
    (tmp_path / "results.txt").write_text(_cpp_text(P))
    got = read_text_results(tmp_path / "results.txt")
    assert got.shape == (7, 8)
    np.testing.assert_allclose(got, P, rtol=1e-5, atol=1e-6)
    assert got[0, 0] == 1.0 and not got[0, 1:].any()  # the first query can only be new


def test_round_trip_is_exact(tmp_path):
    P = _posteriors(12, seed=4)
    write_text_results(tmp_path / "r.txt", P)
    np.testing.assert_array_equal(read_text_results(tmp_path / "r.txt"), P)
    # readable by a plain loader too, as openFABMAP users do (numpy / Matlab)
    M = np.loadtxt(tmp_path / "r.txt")
    np.testing.assert_array_equal(np.diag(M), P[:, 0])


def test_write_rejects_places_that_did_not_exist(tmp_path):
    P = _posteriors(4)
    P[1, 3] = 0.1
    with pytest.raises(ValueError, match="places j < i"):
        write_text_results(tmp_path / "r.txt", P)
    with pytest.raises(ValueError, match=r"\(n, n \+ 1\)"):
        write_text_results(tmp_path / "r.txt", np.zeros((3, 3)))


@pytest.mark.parametrize("text, match", [
    ("1 0\n0.5\n", "square"),
    ("1 x\n0.5 0.5\n", "line 1"),
    ("1 0\n0.5 nan\n", "NaN"),
    ("1 0.2\n0.5 0.5\n", "above the diagonal"),
    ("1 0\n0.2 0.2\n", "sums to"),
    ("1 0\n-0.5 1.5\n", "negative"),
])
def test_bad_files_raise_format_errors(tmp_path, text, match):
    (tmp_path / "r.txt").write_text(text)
    with pytest.raises(FormatError, match=match):
        read_text_results(tmp_path / "r.txt")


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(FormatError, match="no such file"):
        read_text_results(tmp_path / "nope.txt")
    (tmp_path / "empty.txt").write_text("")
    assert read_text_results(tmp_path / "empty.txt").shape == (0, 1)
