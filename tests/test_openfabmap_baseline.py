"""The same-run openFABMAP baseline of bench_fabmap2_online.py: refusals and the agreement check
(building it needs an openFABMAP checkout, which the tests do not have)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import openfabmap_baseline as ob  # noqa: E402

from fabplace.posterior import posterior  # noqa: E402


def test_build_refuses_a_folder_that_is_not_openfabmap(tmp_path):
    with pytest.raises(SystemExit) as err:
        ob.build(tmp_path, tmp_path)
    assert "not an openFABMAP checkout" in str(err.value) and "\n" not in str(err.value)


def _loglik(seed, n=30):
    rng = np.random.default_rng(seed)
    ll = np.full((n, n + 1), -np.inf)
    for i in range(n):
        ll[i, : i + 1] = rng.normal(0, 3, i + 1)
    return ll


def test_agreement_counts_the_frames_that_pick_the_same_place(tmp_path):
    ll = _loglik(0)
    rows = [[-1, 0.0, 1.0]]
    for i in range(1, ll.shape[0]):
        p = posterior(ll[i, : i + 1], smoothing=0.99)
        b = int(np.argmax(p[1:]))
        rows.append([b, p[1 + b], p[0]])
    dump = tmp_path / "d.txt"
    np.savetxt(dump, rows)
    same = ob.agreement(dump, ll, 0.99)
    assert same["best_place_agreement"] == 1.0 and same["max_abs_posterior_difference"] < 1e-12
    rows[5][0] = (rows[5][0] + 1) % 5  # one frame picks another place
    rows[7][1] += 0.25
    np.savetxt(dump, rows)
    other = ob.agreement(dump, ll, 0.99)
    assert other["best_place_agreement"] == pytest.approx(1 - 1 / (ll.shape[0] - 1))
    assert other["max_abs_posterior_difference"] == pytest.approx(0.25, rel=1e-9)
