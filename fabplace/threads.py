"""How many threads the numeric libraries may use inside fabplace's hot stages.

A fabplace process holds several thread pools, each sized to one thread per core when it
starts: OpenBLAS (numpy's and scipy's copies, pthreads), OpenMP (scikit-learn's bundled
``libgomp``, used by ``MiniBatchKMeans``; the system ``libgomp`` behind numba's ``omp``
threading layer), numba's own thread count, and OpenCV's pthreads pool. On an idle machine
that is the fastest choice. On a machine whose cores are busy with other work it is the
slowest: every BLAS call and every OpenMP region is split into one piece per core, the
call returns only when the last piece is done, and the helper threads busy-wait for work
between calls. A helper that loses its core to another process stalls the whole call for
a scheduler time slice, thousands of times per stage. Measured in one process on 2 cores
with 2 busy processes, 2 threads against 1: scikit-learn's k-means++ seeding (thousands of
small BLAS products) took 5x the wall time and 8x the CPU time; its mini-batch steps
(OpenMP) 9x the wall time; exact quantisation 1.8x. ``fabplace vocab`` was 3-4x slower
than with ``OMP_NUM_THREADS=1`` (benchmarks/bench_loaded.py, results/loaded.json).

:func:`limit_threads` is the one switch. The hot stages (vocabulary fitting and
quantisation of many images, encoding, the Chow-Liu tree, dataset evaluation) and the
``fabplace`` command run inside it. It changes thread counts only for its duration,
restores them on exit, never raises a pool above the count it had before, and never
touches a pool the user configured. Importing fabplace changes nothing.

Policy, from the environment variable ``FABPLACE_NUM_THREADS``:

- unset or ``auto``: at the start of a stage, count the CPUs that are idle now
  (:func:`idle_cpus`: a 50 ms sample of ``/proc/stat`` over the CPUs this process may run
  on; the 1-minute load average where there is no ``/proc``) and give the pools that many
  threads, at least 1. An idle
  machine keeps every thread; a loaded one runs single-threaded, with no helper threads
  to stall or spin. The sample is reused for :data:`AUTO_TTL` seconds.
- an integer ``N >= 1``: at most ``N`` threads in every stage.
- ``off``: fabplace never changes a thread count.

If ``FABPLACE_NUM_THREADS`` is unset and the user set any of :data:`USER_THREAD_VARS`
(``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``NUMBA_NUM_THREADS``, ...), the user is
managing threads: ``auto`` then means ``off``.

OpenCV's pool is left alone: fabplace never calls OpenCV from inside another parallel
region, and on 2 loaded cores SIFT extraction (7.0 s against 7.3 s) and geometric
verification (6.7 s against 6.0 s) took the same time with 2 OpenCV threads as with
``cv2.setNumThreads(1)``.

Thread limits are process-wide (that is how BLAS and OpenMP work): run fabplace stages
from one thread at a time when they are limited.

Results do not depend on the thread count: OpenBLAS splits a matrix product by blocks of
the output, and fabplace's numba kernels write independent outputs, so words, labels,
observation bits and trees are bit-identical with 1 thread and with all of them
(``tests/test_threads.py``). The one difference is in the last bits of scikit-learn's
OpenMP inertia sums (``Vocabulary.inertia_`` of a ``minibatch`` vocabulary). Those sums
also drive ``MiniBatchKMeans``'s early stopping, so near a tie its words could in principle
differ between thread counts, as they already could between machines with different
numbers of cores; ``FABPLACE_NUM_THREADS=1`` makes them independent of the machine's load.
"""
from __future__ import annotations

import contextlib
import contextvars
import logging
import math
import os
import sys
import threading
import time
from typing import Iterator

logger = logging.getLogger(__name__)

__all__ = [
    "ENV_VAR",
    "USER_THREAD_VARS",
    "AUTO_TTL",
    "thread_setting",
    "available_cpus",
    "idle_cpus",
    "auto_threads",
    "limit_threads",
    "current_limit",
]

#: fabplace's own setting: ``auto`` (default), ``off`` or an integer >= 1.
ENV_VAR = "FABPLACE_NUM_THREADS"
#: Variables through which a user sizes the pools themselves (then ``auto`` means ``off``).
USER_THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "GOTO_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMBA_NUM_THREADS",
)
#: Seconds an ``auto`` decision is reused before the idle CPUs are sampled again: short
#: stages called in a loop would otherwise pay the 50 ms sample every time (a 0.25 s
#: Chow-Liu fit took 10% longer with a 2 s reuse); load changes over minutes.
AUTO_TTL = 10.0
# Length of the /proc/stat sample: 5 clock ticks (USER_HZ = 100) per CPU, enough to tell
# a busy core from an idle one, short next to any stage worth limiting.
_SAMPLE_SECONDS = 0.05
# A core counts as free when at least this much of it was idle during the sample.
_FREE_FRACTION = 0.5
_PROC_STAT = "/proc/stat"

_state_lock = threading.Lock()
_auto_cache: tuple[float, int] | None = None  # (monotonic time, threads)
# The explicit count of the innermost active limit_threads (None: auto or none active).
_explicit: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "fabplace_thread_limit", default=None
)
# The count the innermost active limit_threads applied (for current_limit and tests).
_applied: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "fabplace_thread_applied", default=None
)
# Thread counts the pools had before the outermost limit_threads changed them (keyed by
# library path; "numba" for numba), so a nested stage can go back up when load drops.
_baseline: dict[str, int] = {}
_depth = 0


# ----------------------------------------------------------------------------- policy
def thread_setting() -> int | str:
    """fabplace's thread policy from the environment.

    Returns
    -------
    int or {"auto", "off"}
        An integer >= 1 from ``FABPLACE_NUM_THREADS``; ``"off"`` when it says so, or when it
        is unset or ``auto`` and one of :data:`USER_THREAD_VARS` is set; else ``"auto"``.

    Raises
    ------
    ValueError
        ``FABPLACE_NUM_THREADS`` is neither ``auto``, ``off`` nor an integer >= 1.
    """
    raw = os.environ.get(ENV_VAR, "").strip().lower()
    if raw in ("", "auto"):
        user = [v for v in USER_THREAD_VARS if os.environ.get(v, "").strip()]
        return "off" if user else "auto"
    if raw == "off":
        return "off"
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(
            f"{ENV_VAR}={os.environ.get(ENV_VAR)!r}: use auto, off or a number of threads >= 1"
        )
    return n


def available_cpus() -> int:
    """CPUs this process may run on: its affinity mask, capped by a cgroup v2 CPU quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    try:
        with open("/sys/fs/cgroup/cpu.max") as f:
            quota, period = f.read().split()[:2]
        if quota != "max":
            n = min(n, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return max(1, n)


def _affinity() -> set[int] | None:
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def _proc_stat(cpus: set[int] | None) -> tuple[int, int, int] | None:
    """(total, idle, n_cpus) clock ticks since boot of the CPUs ``cpus`` (None: all).

    From the per-CPU lines of ``/proc/stat``, so a process pinned to some CPUs (taskset, a
    container's cpuset) sees only the load on its own CPUs; None without ``/proc/stat``.
    """
    try:
        with open(_PROC_STAT) as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    total = idle = n = 0
    for line in lines:
        fields = line.split()
        if not fields or not fields[0].startswith("cpu") or fields[0] == "cpu":
            continue
        try:
            index = int(fields[0][3:])
            ticks = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
        except ValueError:
            continue
        if len(ticks) < 4 or (cpus is not None and index not in cpus):
            continue
        total += sum(ticks)
        idle += ticks[3] + (ticks[4] if len(ticks) > 4 else 0)
        n += 1
    return (total, idle, n) if n else None


def idle_cpus(interval: float = _SAMPLE_SECONDS) -> float | None:
    """How many of this process's CPUs are idle right now.

    Parameters
    ----------
    interval : float
        Seconds between the two ``/proc/stat`` samples (the call sleeps this long).

    Returns
    -------
    float or None
        Idle CPUs among those the process may run on (0 .. :func:`available_cpus`). From the
        1-minute load average where ``/proc/stat`` is missing; None when neither exists.

    Notes
    -----
    The calling process should be quiet while it samples (fabplace samples between stages):
    its own running threads count as load.
    """
    n_cpu = available_cpus()
    cpus = _affinity()
    first = _proc_stat(cpus)
    if first is not None:
        time.sleep(interval)
        second = _proc_stat(cpus)
        if second is not None and second[2] == first[2] and second[0] > first[0]:
            idle_fraction = (second[1] - first[1]) / (second[0] - first[0])
            return max(0.0, min(float(n_cpu), idle_fraction * first[2]))
    try:
        return max(0.0, float(n_cpu) - os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def auto_threads() -> int | None:
    """Threads for a stage starting now under the ``auto`` policy (cached :data:`AUTO_TTL` s).

    Returns
    -------
    int or None
        The number of free CPUs, at least 1; None when the load cannot be measured (then the
        pools are left as they are).
    """
    global _auto_cache
    now = time.monotonic()
    with _state_lock:
        if _auto_cache is not None and now - _auto_cache[0] < AUTO_TTL:
            return _auto_cache[1]
    idle = idle_cpus()
    if idle is None:
        return None
    n = max(1, min(available_cpus(), int(idle + (1.0 - _FREE_FRACTION))))
    with _state_lock:
        _auto_cache = (time.monotonic(), n)
    logger.debug("%.2f of %d CPUs idle: %d thread(s) per pool", idle, available_cpus(), n)
    return n


def current_limit() -> int | None:
    """The thread count the innermost active :func:`limit_threads` applied (None outside)."""
    return _applied.get()


# ----------------------------------------------------------------------------- pools
def _numba_module():
    # Only a numba that is already imported: importing it costs half a second, and a stage
    # that uses numba has imported its kernels before it enters limit_threads.
    return sys.modules.get("numba")


def _pools():
    """[(key, get, set)] for every pool loaded now: threadpoolctl's libraries, then numba."""
    out = []
    numba = _numba_module()
    if numba is not None:
        try:
            numba.get_num_threads()  # starts numba's threading layer (and loads its libgomp)
            out.append(("numba", numba.get_num_threads, numba.set_num_threads))
        except Exception as exc:  # a broken threading layer must not stop the stage
            logger.debug("numba thread count unavailable: %s", exc)
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # comes with scikit-learn; without it only numba is limited
        return out
    for lib in ThreadpoolController().lib_controllers:
        out.append((lib.filepath, lib.get_num_threads, lib.set_num_threads))
    return out


def _resolve(n) -> tuple[int | None, bool]:
    """(thread count or None for "leave alone", True when it came from the auto policy)."""
    if n is not None and n != "auto":
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n_threads must be an integer >= 1, 'auto' or None; got {n!r}")
        return int(n), False
    outer = _explicit.get()
    if outer is not None:  # inside an explicit limit: keep its count
        return outer, False
    setting = thread_setting()
    if setting == "off":
        return None, False
    if isinstance(setting, int):
        return setting, False
    return auto_threads(), True


@contextlib.contextmanager
def limit_threads(n_threads: int | str | None = None) -> Iterator[int | None]:
    """Run a block with at most ``n_threads`` threads in each BLAS, OpenMP and numba pool.

    Parameters
    ----------
    n_threads : int, "auto" or None
        An explicit count (>= 1), or None / ``"auto"`` for the ``FABPLACE_NUM_THREADS``
        policy (see the module docstring): free CPUs now, a fixed count, or no change.

    Yields
    ------
    int or None
        The count applied; None when the pools are left alone (policy ``off``, or the load
        cannot be measured).

    Notes
    -----
    Only pools already loaded are limited: enter the context after importing the modules
    whose pools the block uses (numba kernels, ``sklearn.cluster``). Pools are never raised
    above the count they had before the outermost ``limit_threads``, and are restored on
    exit; under ``auto`` with every CPU free they are not even looked at. Nested calls
    re-decide (``auto``) or keep the explicit count of the enclosing call. Libraries keep
    their own settings inside: scikit-learn still limits BLAS to 1 thread inside its OpenMP
    loops. A library whose thread count cannot be read or set is left as it is (logged at
    debug level): limiting threads never stops a stage.
    """
    global _depth
    n, auto = _resolve(n_threads)
    with _state_lock:
        # every CPU free and no enclosing limit to undo: the pools keep their own counts, and
        # the stage skips the library scan (~5 ms; tiny stages run in a few ms)
        skip = auto and n is not None and n >= available_cpus() and not _baseline
    explicit_token = _explicit.set(int(n_threads) if isinstance(n_threads, int) else _explicit.get())
    changed: list[tuple[object, int]] = []
    applied_token = _applied.set(n if n is not None else _applied.get())
    with _state_lock:
        _depth += 1
    try:
        if n is not None and not skip:
            try:
                pools = _pools()
            except Exception as exc:  # noqa: BLE001 - threadpoolctl failing must not stop the stage
                logger.debug("thread pools not inspected: %s", exc)
                pools = []
            for key, get, set_ in pools:
                try:
                    now = int(get())
                    with _state_lock:
                        base = _baseline.setdefault(key, now)
                    target = max(1, min(base, n))
                    if target != now:
                        set_(target)
                        changed.append((set_, now))
                except Exception as exc:  # noqa: BLE001 - this pool is left as it is
                    logger.debug("thread pool %s not limited: %s", key, exc)
        yield n
    finally:
        for set_, before in reversed(changed):
            try:
                set_(before)
            except Exception as exc:  # noqa: BLE001 - restoring must not mask the stage's error
                logger.debug("could not restore a thread count: %s", exc)
        with _state_lock:
            _depth -= 1
            if _depth == 0:
                _baseline.clear()
        _applied.reset(applied_token)
        _explicit.reset(explicit_token)
