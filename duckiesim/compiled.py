"""Compiled loops (numba) where a per-scan path is many small array operations: whether numba is
here, and the one way duckiesim compiles a function (cached on disk, no GIL held). Without numba
every kernel runs as plain Python over numpy arrays and each caller takes its numpy path."""

from __future__ import annotations

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps the numpy paths usable
    numba = None

AVAILABLE = numba is not None


def jit(function):
    return numba.njit(cache=True, nogil=True)(function) if AVAILABLE else function
