"""numba kernels; the only subpackage that imports numba.

Every kernel here is private: call the validating public functions elsewhere in fabplace.
Each kernel is written as a plain Python function and compiled with :func:`jit`, so the
same source gives a serial and, where useful, a ``parallel=True`` variant.

Compilation cache
-----------------
Kernels are compiled with numba's ``cache=True``, so only the first process on a machine pays
the compile time (10-20 s for all kernels); later processes load the machine code from disk.

Where the cache lives:

- ``FABPLACE_CACHE_DIR`` (environment variable), if set: fabplace's kernels cache there, and
  only there (numba's ``NUMBA_CACHE_DIR`` applied to fabplace's kernels alone, so other numba
  code in the process is not affected). It is read when this package is first imported.
- ``FABPLACE_CACHE_DIR=off``: no cache; every process compiles (what fabplace did before).
  For many short-lived processes on a shared file system, where compiling beats reading
  (numba issue 4549), or to rule the cache out when hunting a bug.
- otherwise numba's own choice: ``NUMBA_CACHE_DIR`` if set, else ``__pycache__`` beside these
  sources when the package folder is writable, else the user cache folder
  (``~/.cache/numba`` on Linux).

When no cache location is writable (``FABPLACE_CACHE_DIR`` not writable, or none of numba's),
the kernels are compiled without a cache, as before, and one INFO line on the
``fabplace._kernels`` logger says so: caching never turns into an error. The check is made
when the kernels are defined (at import); a folder that becomes unwritable later makes numba's
save fail at the first call, as with numba's own ``cache=True``.

Why a cached kernel is never stale: numba discards a kernel's cache index when the content
hash (sha256) of its source file or numba's version changes, and looks entries up by signature,
CPU (target, name, features) and bytecode hash; editing the file, upgrading numba or moving to
another CPU recompiles. What numba does not see is (a) the compile options (``parallel`` etc.) and (b) code in *other* files. For (a),
:func:`jit` gives each option set its own cache entry name (a serial and a parallel variant of
one function would otherwise share one entry and load each other's code). For (b), kernels
call only kernels of their own file, and the options live in this file's :func:`jit`, whose
name tag includes a hash of them.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import tempfile
import types

import numba
from numba.core import config as _numba_config

logger = logging.getLogger(__name__)

CACHE_DIR_ENV = "FABPLACE_CACHE_DIR"


def _env_cache_dir() -> tuple[bool, str | None]:
    """``FABPLACE_CACHE_DIR`` as (off, absolute path or None); numba joins the path with
    sub-folders, so a relative one would move with the working directory."""
    value = os.environ.get(CACHE_DIR_ENV, "").strip()
    if value.lower() == "off":
        return True, None
    return False, (os.path.abspath(os.path.expanduser(value)) if value else None)


# read once, at import: every kernel of the process uses the same folder
_CACHE_OFF, _CACHE_DIR = _env_cache_dir()


@functools.lru_cache(maxsize=None)
def _unwritable_reason(path: str) -> str | None:
    """None if ``path`` exists (or can be made) and takes a new file, else why not.

    The same test numba's cache locators make (``makedirs`` + a temporary file).
    """
    try:
        os.makedirs(path, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


_fallback_logged = False


def _log_fallback(reason: str) -> None:
    """One INFO line per process (not one per kernel) when kernels compile uncached."""
    global _fallback_logged
    if not _fallback_logged:
        _fallback_logged = True
        logger.info("numba kernels compile without a cache (each process recompiles): %s", reason)


@contextlib.contextmanager
def _numba_cache_dir(path: str | None):
    """numba's ``NUMBA_CACHE_DIR`` set to ``path`` while a kernel is defined, then restored.

    numba picks a kernel's cache folder when the kernel is defined (``njit(cache=True)``), from
    ``numba.config.CACHE_DIR`` (which ``NUMBA_CACHE_DIR`` sets when numba is imported); setting
    it only around fabplace's definitions works even if numba was imported before fabplace, and
    leaves other numba code in the process alone.
    """
    if path is None:
        yield
        return
    old = _numba_config.CACHE_DIR
    _numba_config.CACHE_DIR = path
    try:
        yield
    finally:
        _numba_config.CACHE_DIR = old


def _variant(f: types.FunctionType, options: dict) -> types.FunctionType:
    """A copy of ``f`` whose ``__qualname__`` names the compile options.

    numba names a cache entry after the function's module, qualname and first line, and keys
    it on the signature and bytecode, not on ``parallel`` or ``fastmath``: compiling one Python
    function twice (serial and parallel) with ``cache=True`` would give two dispatchers one
    entry, and each could load the other's machine code. The copy shares the code object,
    globals (so calls to other kernels resolve as before), defaults and docstring.
    """
    tag = "parallel" if options.get("parallel") else "serial"
    digest = hashlib.sha1(repr(sorted(options.items())).encode()).hexdigest()[:8]
    g = types.FunctionType(f.__code__, f.__globals__, f.__name__, f.__defaults__, f.__closure__)
    g.__kwdefaults__ = f.__kwdefaults__
    g.__dict__.update(f.__dict__)
    g.__doc__ = f.__doc__
    g.__module__ = f.__module__
    g.__qualname__ = f"{f.__qualname__}__{tag}_{digest}"
    return g


def jit(fn=None, *, parallel=False, cache=True):
    """Compile ``fn`` with ``nopython=True, nogil=True`` and, where possible, numba's disk cache.

    Parameters
    ----------
    fn : callable, optional
        The plain Python kernel; without it, ``jit`` returns a decorator.
    parallel : bool, default False
        numba's ``parallel`` (``prange`` loops run on numba's thread pool).
    cache : bool, default True
        Cache the machine code on disk (see the module docstring for where, and for the
        fallback to an uncached kernel when no cache folder is writable).

    Returns
    -------
    numba dispatcher
        Callable from Python and from other kernels; ``.py_func`` runs the same code in the
        interpreter (``prange`` is ``range`` there).
    """
    options = {"nogil": True, "parallel": parallel, "fastmath": False}

    def wrap(f):
        if cache and _CACHE_OFF:
            _log_fallback(f"{CACHE_DIR_ENV}=off")
        elif cache:
            if _CACHE_DIR is not None and (why := _unwritable_reason(_CACHE_DIR)) is not None:
                _log_fallback(f"{CACHE_DIR_ENV}={_CACHE_DIR} is not writable ({why})")
            else:
                try:
                    with _numba_cache_dir(_CACHE_DIR):
                        return numba.njit(_variant(f, options), cache=True, **options)
                except RuntimeError as exc:  # numba: "cannot cache function ...: no locator available"
                    _log_fallback(str(exc))
        return numba.njit(f, cache=False, **options)

    return wrap(fn) if fn is not None else wrap
