"""numba's on-disk cache of composim's compiled functions, kept from breaking a run.

numba caches a function compiled with `cache=True` in an index (`MODULE.FUNCTION-LINE.pyXY.nbi`)
and a data file per signature (`MODULE.FUNCTION-LINE.pyXY.N.nbc`), in `__pycache__/` next to
the source, else in $NUMBA_CACHE_DIR when set or in numba's user-wide cache directory. numba
itself compiles again when the index is of another numba version or of another content of
the source file; but a file it cannot read (overwritten with junk, truncated, emptied) makes
the load raise (pickle's UnpicklingError, EOFError, ...) in every process, until it is deleted.

`compile_cached` loads or compiles a function for one signature. When the load fails, it
removes that function's own index and data files (no other file, not even another
function's in the same directory), compiles again, saves a fresh cache and says so in one
line on stderr (once per process). If the files cannot be removed, the function is compiled
in memory for this process, and the line says so. Processes that find the same broken cache
at once repair it one at a time (a lock on its directory, where the system has one): the
first one rebuilds it and says so, the others load what it wrote. When numba finds no
writable cache directory, or cannot write the cache, the function is compiled in memory,
silently, every time a process first needs it (a few seconds). numba keeps no checksum of
the machine code in a data file: a file that still reads as numba's, its code altered, is
not detected.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys

import numba

try:
    import fcntl
except ImportError:  # pragma: no cover - no flock (Windows): processes repair unordered
    fcntl = None

_said = False  # whether this process has printed its line about the cache


def say_once(message: str) -> None:
    """One line on stderr about the compiled engine's cache, the first time only."""
    global _said
    if not _said:
        _said = True
        print(f"composim: {message}", file=sys.stderr, flush=True)


def compile_cached(function, signature: str, **options):
    """`function` compiled by numba (`njit(**options)`) for `signature` only, loaded from
    numba's disk cache when it holds it, else compiled and saved there; a cache that cannot
    be read is rebuilt, or bypassed (module docstring)."""
    try:
        dispatcher = numba.njit(cache=True, **options)(function)
    except RuntimeError:  # numba: "no locator available" (no writable cache directory)
        return numba.njit(signature, **options)(function)
    if not hasattr(dispatcher, "compile"):  # NUMBA_DISABLE_JIT: the Python function itself
        return dispatcher
    try:
        dispatcher.compile(signature)
    except Exception as error:
        if not dispatcher.overloads:  # the load failed (a failed save leaves the overload)
            return _repair(function, signature, options, dispatcher, error)
    dispatcher.disable_compile()  # as njit(signature): no other signature compiles later
    return dispatcher


def cache_files(dispatcher) -> list[str] | None:
    """The paths of the index and data files of this dispatcher's function in its cache
    directory (those that exist), or None when numba's cache does not say where they are."""
    try:
        directory = dispatcher.stats.cache_path
        base = dispatcher._cache._impl.filename_base  # numba's MODULE.FUNCTION-LINE.pyXY
        names = os.listdir(directory)
    except (AttributeError, OSError):
        return None
    if not isinstance(base, str) or not base:
        return None
    own = re.compile(re.escape(base) + r"\.(nbi|[0-9]+\.nbc)")
    return [os.path.join(directory, n) for n in sorted(names) if own.fullmatch(n)]


def _try_compile(function, signature: str, options: dict):
    """A dispatcher with the cache that holds `signature` (loaded or compiled), or None."""
    try:
        dispatcher = numba.njit(cache=True, **options)(function)
    except RuntimeError:  # no writable cache directory any more
        return None
    try:
        dispatcher.compile(signature)
    except Exception:
        if not dispatcher.overloads:
            return None
    dispatcher.disable_compile()
    return dispatcher


def _repair(function, signature: str, options: dict, broken, error: Exception):
    """`function` compiled again after its cache failed to load with `error`."""
    directory = getattr(getattr(broken, "stats", None), "cache_path", None)
    what = f"the compiled engine's cache in {directory} was unreadable ({type(error).__name__})"
    with _locked(directory):
        # another process may have rebuilt it while this one waited for the lock
        dispatcher = _try_compile(function, signature, options)
        if dispatcher is not None:
            return dispatcher
        files = cache_files(broken)
        if files is not None and _remove(files):
            dispatcher = _try_compile(function, signature, options)
            if dispatcher is not None:
                say_once(f"{what}; rebuilt it")
                return dispatcher
    dispatcher = numba.njit(signature, **options)(function)  # raises what is not the cache's
    say_once(f"{what} and could not be replaced; compiled without it")
    return dispatcher


def _remove(paths: list[str]) -> bool:
    """Remove the files; whether none is left."""
    for path in paths:
        try:
            os.remove(path)
        except FileNotFoundError:
            pass
        except OSError:
            return False
    return True


@contextlib.contextmanager
def _locked(directory: str | None):
    """An exclusive lock on the directory while the block runs, where one can be taken."""
    fd = None
    if fcntl is not None and directory:
        try:
            fd = os.open(directory, os.O_RDONLY)
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            if fd is not None:
                os.close(fd)
            fd = None
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)  # releases the lock
