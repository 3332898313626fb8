"""Shared test configuration: the hypothesis profile and the fuzz-case counter.

Hypothesis profile "ci" (loaded by default; ``pytest --hypothesis-profile=NAME`` or the
environment variable ``FABPLACE_HYPOTHESIS_PROFILE`` picks another): derandomised, so
every run generates the same cases and a CI failure reproduces locally; no deadline
(shared CI machines have noisy timings); no example database (nothing written into the
tree). Each test sets its own ``max_examples``.

The fuzz tests (``tests/test_fuzz_*.py``) report every generated case to the session
fixture ``fuzz_check``; the terminal summary prints how many ran and how long they took.

Oracle tests (``@pytest.mark.oracle``, optionally naming the fixture files they read) compare
against openFABMAP's outputs in the vendored ``tests/data/openfabmap-fixture``. The fixture is
part of the repository, so an oracle is never legitimately skipped: a missing fixture file, or
any other skip of an oracle test, is reported as a failure, unless the environment variable
``FABPLACE_ALLOW_ORACLE_SKIP=1`` is set (for a packaged copy of the tests without data).
Shared helpers (paths, random trees and observations, fuzz damage) are in ``helpers.py``.
"""
from __future__ import annotations

import os
import time
from collections import Counter

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("FABPLACE_HYPOTHESIS_PROFILE", "ci"))


class FuzzCheck:
    """Run a loader on one fuzzed input and check the outcome is clean.

    Clean means: the loader returns an object, or raises an exception of one of the
    ``allowed`` types (fabplace's FormatError / ImageError / DatasetError / FabplaceError,
    all ValueErrors) whose message is one line and names the input. Anything else (an
    AttributeError, a cv2.error, a NotImplementedError from zipfile...) fails the test.
    """

    def __init__(self):
        self.cases = Counter()
        self.seconds = Counter()  # wall time inside the loaders
        self.cpu = Counter()  # CPU time of the whole test call (generation included)

    def __call__(self, loader, path, *args, names=None, allowed=None, **kwargs):
        """Return ``loader(path, *args, **kwargs)``, or None when it raised a clean error.

        Parameters
        ----------
        names : sequence of str, optional
            Strings of which one must appear in the error message (default: the path or
            the file name).
        allowed : tuple of exception types, optional
            Default: ``fabplace.exceptions.FabplaceError``.
        """
        from fabplace.exceptions import FabplaceError

        test = os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0]
        self.cases[test] += 1
        t0 = time.perf_counter()
        try:
            return loader(path, *args, **kwargs)
        except (allowed or FabplaceError) as exc:
            msg = str(exc)
            wanted = names or [os.fspath(path), os.path.basename(os.fspath(path))]
            assert any(str(n) in msg for n in wanted), \
                f"error does not name the input {path}: {type(exc).__name__}: {msg}"
            assert "\n" not in msg.strip(), f"error is not one line: {msg!r}"
            assert len(msg) < 2000, f"error message is {len(msg)} characters long"
            return None
        finally:
            self.seconds[test] += time.perf_counter() - t0


ORACLE_SKIP_OPT_OUT = "FABPLACE_ALLOW_ORACLE_SKIP"


def _oracle_skip_allowed() -> bool:
    return os.environ.get(ORACLE_SKIP_OPT_OUT, "").strip().lower() in {"1", "true", "yes"}


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Skip an oracle test whose fixture files are missing (a failure, see the makereport hook)."""
    markers = list(item.iter_markers("oracle"))  # module- and function-level marks together
    if not markers:
        return
    from helpers import OPENFABMAP_FIXTURE

    wanted = dict.fromkeys(["tree.npy", *(name for m in markers for name in m.args)])
    missing = [name for name in wanted if not (OPENFABMAP_FIXTURE / name).is_file()]
    if missing:
        pytest.skip(f"openFABMAP fixture files {missing} not found in {OPENFABMAP_FIXTURE}")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Turn the skip of an ``oracle`` test into a failure, unless explicitly allowed.

    A skipped oracle looks like a pass in a summary line; since the fixture is vendored, a
    skip means a broken clone or a broken test, and the run must say so.
    """
    outcome = yield
    report = outcome.get_result()
    if (report.skipped and not hasattr(report, "wasxfail")
            and item.get_closest_marker("oracle") is not None and not _oracle_skip_allowed()):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = (f"oracle test skipped ({reason}); the openFABMAP fixture is vendored "
                           f"in tests/data, so this is a failure. Set {ORACLE_SKIP_OPT_OUT}=1 to "
                           f"allow oracle skips.")


_FUZZ = FuzzCheck()
_SESSION_START = time.perf_counter()


@pytest.fixture(scope="session")
def fuzz_check() -> FuzzCheck:
    """The session's :class:`FuzzCheck` (session scope: hypothesis re-runs test bodies)."""
    return _FUZZ


@pytest.fixture
def start_server(tmp_path):
    """Factory of ``fabplace serve`` subprocesses on 127.0.0.1 (``helpers.ServiceServer``):
    ``start_server(data=None, *args, env=None)``; every server is SIGKILLed afterwards."""
    from helpers import ServiceServer

    started = []

    def start(data=None, *args: str, env: dict | None = None) -> ServiceServer:
        s = ServiceServer(data or tmp_path / "data", *args, env=env)
        started.append(s)
        return s

    yield start
    for s in started:
        s.kill()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    t0 = time.process_time()
    yield
    # CPU seconds (not wall): comparable across runs on a shared, loaded machine
    _FUZZ.cpu[item.nodeid] += time.process_time() - t0


def pytest_terminal_summary(terminalreporter):
    total = sum(_FUZZ.cases.values())
    if not total:
        return
    elapsed = time.perf_counter() - _SESSION_START
    cpu = sum(_FUZZ.cpu[t] for t in _FUZZ.cases)
    terminalreporter.write_sep("-", "fuzz cases")
    terminalreporter.write_line("  cases   CPU s  loader wall s  test")
    for test, n in sorted(_FUZZ.cases.items()):
        terminalreporter.write_line(
            f"{n:7d} {_FUZZ.cpu[test]:7.1f} {_FUZZ.seconds[test]:14.1f}  {test}")
    terminalreporter.write_line(
        f"fuzz: {total} generated cases in {len(_FUZZ.cases)} tests, {cpu:.1f} CPU s in the "
        f"test calls; session wall time {elapsed:.1f} s, session CPU {time.process_time():.1f} s")


@pytest.fixture(scope="module")
def dask_workers():
    """A local Dask cluster of 2 worker processes on 127.0.0.1, one per test module (start-up
    takes seconds); skipped without the [dask] extra."""
    pytest.importorskip("distributed")
    from fabplace.cluster import dask_client

    with dask_client(workers=2) as c:
        c.wait_for_workers(2, timeout=60)
        yield c
