"""The summary of ``benchmarks/bench_service.py`` (no server is started here: see test_service.py)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_service.py"
_spec = importlib.util.spec_from_file_location("bench_service", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_summarize_percentiles_and_throughput():
    lat = [0.010 * k for k in range(1, 101)]  # 10 ms .. 1000 ms
    s = bench.summarize(lat, wall_s=20.0)
    assert s["n"] == 100
    assert s["p50_ms"] == pytest.approx(np.percentile(1e3 * np.array(lat), 50))  # 505 ms
    assert s["p50_ms"] == pytest.approx(505.0)
    assert s["p99_ms"] == pytest.approx(990.1)
    assert s["max_ms"] == pytest.approx(1000.0)
    assert s["mean_ms"] == pytest.approx(505.0)
    # throughput counts requests over the wall time of all clients, not the sum of latencies
    assert s["fps"] == pytest.approx(5.0)


def test_summarize_nothing_ran():
    s = bench.summarize([], wall_s=0.0)
    assert s["n"] == 0 and s["fps"] == 0.0
    assert s["p50_ms"] is None and s["p99_ms"] is None


@pytest.mark.parametrize("lat, wall", [([0.1, -0.01], 1.0), ([0.1, float("nan")], 1.0), ([0.1], 0.0)])
def test_summarize_refuses_bad_input(lat, wall):
    with pytest.raises(ValueError):
        bench.summarize(lat, wall_s=wall)
