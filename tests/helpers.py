"""Helpers shared by the test files: data paths, random trees and observations, fuzz damage.

Imported as ``from helpers import ...`` (pytest puts ``tests/`` on ``sys.path``, as for
``naive.py``). Slow literal reference implementations live in ``naive.py``; this module holds
only the inputs the tests build.
"""
from __future__ import annotations

import importlib.util
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import strategies as st

from naive import random_tree_parents

TESTS = Path(__file__).resolve().parent

#: The vendored openFABMAP fixture (see its README.md and PROVENANCE.md). Tests that read it
#: carry ``@pytest.mark.oracle``; conftest turns their skips into failures.
OPENFABMAP_FIXTURE = TESTS / "data" / "openfabmap-fixture"

#: The real datasets, outside the repository (``../shared/data``); tests on them skip with a
#: reason when it is absent.
SHARED_DATA = TESTS.parents[1] / "shared" / "data"


def load_fixture(name: str) -> np.ndarray:
    """One array of the vendored openFABMAP fixture, e.g. ``load_fixture("tree.npy")``."""
    return np.load(OPENFABMAP_FIXTURE / name)


# ----------------------------------------------------------------- trees and observations
def random_tree(V: int, seed: int, *, lo: float = 0.01, hi: float = 0.99,
                correlated: bool = False):
    """A random Chow-Liu tree over ``V`` words (parents from :func:`naive.random_tree_parents`).

    p(z) is uniform in [lo, hi). By default p(z | parent) and p(z | not parent) are too,
    independently; ``correlated=True`` puts p(z | parent) above p(z) and p(z | not parent)
    below it (both clipped to [0.01, 0.99]), so words co-occur with their parents as in learnt
    trees. The roots' conditionals equal their marginals.

    Returns
    -------
    ChowLiuTree
    """
    from fabplace.chow_liu import ChowLiuTree

    rng = np.random.default_rng(seed)
    parent = random_tree_parents(V, rng)
    p = rng.uniform(lo, hi, V)
    if correlated:
        c1 = np.clip(p + rng.uniform(0.0, 0.35, V), 0.01, 0.99)
        c0 = np.clip(p * rng.uniform(0.3, 1.0, V), 0.01, 0.99)
    else:
        c1 = rng.uniform(lo, hi, V)
        c0 = rng.uniform(lo, hi, V)
    c1[parent < 0] = p[parent < 0]
    c0[parent < 0] = p[parent < 0]
    return ChowLiuTree.from_arrays(parent, p, c1, c0)


def correlated_random_tree(V: int, seed: int, *, lo: float = 0.02, hi: float = 0.6):
    """:func:`random_tree` with ``correlated=True`` and the narrower default range of the
    fast-variant tests (their bail-out bounds then have work to do)."""
    return random_tree(V, seed, lo=lo, hi=hi, correlated=True)


def random_obs(n: int, V: int, rng: np.random.Generator, density: float = 0.3) -> np.ndarray:
    """Random binary observations, uint8 (n, V), each bit 1 with probability ``density``."""
    return (rng.random((n, V)) < density).astype(np.uint8)


def train_test_observations(seed: int, n_train: int, n_test: int, V: int = 12):
    """Training and test observations, uint8 (n_train, V) and (n_test, V), from the same
    per-word rates (uniform in [0.05, 0.4)): a small matrix problem for the batch CLI."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0.05, 0.4, V)
    return (rng.random((n_train, V)) < p).astype(np.uint8), \
        (rng.random((n_test, V)) < p).astype(np.uint8)


# ----------------------------------------------------------------------- shared datasets
def lip6_image(index: int) -> np.ndarray:
    """Image ``index`` (in name order) of ``../shared/data/lip6-outdoor``; skip when absent."""
    folder = SHARED_DATA / "lip6-outdoor" / "images"
    if not folder.is_dir():
        pytest.skip(f"shared dataset not found at {folder}")
    from fabplace.images import read_image

    return read_image(sorted(folder.iterdir())[index])


# ------------------------------------------------------------------------------- fuzzing
#: A damage is (how, where/xor pairs, length, blob): flip up to three bytes, truncate, or
#: replace a block by other bytes; positions are taken modulo the file length.
DAMAGE = st.tuples(st.sampled_from(["flip", "flip", "flip", "truncate", "splice"]),
                   st.lists(st.tuples(st.integers(0, 2**24), st.integers(1, 255)),
                            min_size=1, max_size=3),
                   st.integers(0, 30), st.binary(max_size=30))


def damaged(raw: bytes, damage) -> bytes:
    """``raw`` with one :data:`DAMAGE` applied."""
    how, flips, length, blob = damage
    out = bytearray(raw)
    if how == "flip":
        for where, xor in flips:
            out[where % len(out)] ^= xor
        return bytes(out)
    i = flips[0][0] % len(out)
    if how == "truncate":
        return bytes(out[:i])
    return bytes(out[:i]) + blob + bytes(out[i + length:])


# ------------------------------------------------------------------- the service's server
#: Skip marker of the tests that start ``fabplace serve`` (they need the ``[serve]`` extra).
_SERVE_MISSING = [m for m in ("fastapi", "uvicorn", "httpx") if importlib.util.find_spec(m) is None]
needs_serve = pytest.mark.skipif(bool(_SERVE_MISSING), reason=f"needs the [serve] extra (pip install "
                                 f"'fabplace[serve]'); missing: {', '.join(_SERVE_MISSING)}")

SERVER_HTTP_TIMEOUT = 60.0  # seconds per request (a loaded 2-core machine; encoding is ~0.1 s)
SERVER_START_TIMEOUT = 90.0  # seconds for a server to answer /health


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServiceServer:
    """One ``python -m fabplace serve`` subprocess on 127.0.0.1 (the ``start_server`` fixture of
    ``conftest.py`` starts them and SIGKILLs them afterwards).

    Its output goes to ``data.parent / server-<port>.log``; readiness is a bounded poll of
    ``/health``; every request has a timeout.
    """

    def __init__(self, data: Path, *args: str, env: dict | None = None):
        import httpx

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(data.parent / f"server-{self.port}.log", "w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "fabplace", "serve", "--port", str(self.port), "--data", str(data), *args],
            stdout=self.log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
        self.headers = {}
        deadline = time.monotonic() + SERVER_START_TIMEOUT
        while True:
            if self.proc.poll() is not None:
                self.log.seek(0)
                pytest.fail(f"the server exited with {self.proc.returncode}: {self.log.read()[-2000:]}")
            try:
                # any answer (even 401) means it is listening
                httpx.get(f"{self.url}/health", timeout=2.0)
                return
            except httpx.TransportError:
                if time.monotonic() > deadline:
                    self.kill()
                    pytest.fail(f"the server did not answer within {SERVER_START_TIMEOUT} s")
                time.sleep(0.2)

    def request(self, method: str, path: str, **kw):
        import httpx

        headers = {**self.headers, **kw.pop("headers", {})}
        return httpx.request(method, f"{self.url}{path}", headers=headers, timeout=SERVER_HTTP_TIMEOUT, **kw)

    def post_image(self, path: str, image: Path, content_type: str = "image/png"):
        return self.request("POST", path, content=image.read_bytes(), headers={"Content-Type": content_type})

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=30)
        self.log.close()


def demo_revisit_folder(folder: Path, n: int) -> Path:
    """``folder`` with the demo's first ``n`` frames and the first ``n`` of its revisit
    (demo frames 24 on), as symlinks: a short run in which loop closures happen."""
    from importlib import resources

    demo = Path(str(resources.files("fabplace") / "data" / "demo" / "images"))
    paths = sorted(demo.glob("*.png"))
    for p in paths[:n] + paths[24:24 + n]:
        (folder / p.name).symlink_to(p)
    return folder

