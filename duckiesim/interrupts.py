"""Ctrl-C (SIGINT) and SIGTERM as requests to stop, taken at safe points.

Outside a run loop, ``install()`` (called by the command line) makes SIGTERM behave like Ctrl-C
(a KeyboardInterrupt), so every ``except KeyboardInterrupt`` also keeps what was done on SIGTERM.
Inside ``deferred()`` both only set a flag: the run loop checks it between scans (a scan's records
are never half-appended), and the writers finish the file they write (a second Ctrl-C does not
cost a file). The exit status says which signal ended the command: 130 or 143.
"""

from __future__ import annotations

import contextlib
import signal
import threading

EXIT_SIGINT = 130
EXIT_SIGTERM = 143

_state = {"last": None}  # the signal that last asked to stop (for the exit status)


class Stop:
    """What ``deferred()`` yields: whether a stop was requested, and by which signal."""

    def __init__(self):
        self.signal: int | None = None

    @property
    def requested(self) -> bool:
        return self.signal is not None


def _raise_interrupt(number, frame):
    _state["last"] = number
    raise KeyboardInterrupt


def install() -> None:
    """SIGTERM raises KeyboardInterrupt like SIGINT does, and both are remembered (main thread
    only): a library that swallows the KeyboardInterrupt while it imports (trimesh keeps it for
    later and then fails with a TypeError) leaves the record that a signal came."""
    if threading.current_thread() is threading.main_thread():
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, _raise_interrupt)


@contextlib.contextmanager
def deferred(stop: Stop | None = None):
    """Within the block SIGINT and SIGTERM set ``stop.signal`` instead of raising."""
    stop = stop or Stop()
    if threading.current_thread() is not threading.main_thread():
        yield stop  # signals reach the main thread only: nothing to defer here
        return

    def request(number, frame):
        stop.signal = number
        _state["last"] = number

    previous = {number: signal.signal(number, request) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def ignore() -> None:
    """SIGINT and SIGTERM ignored from here on (a command that has finished its work)."""
    if threading.current_thread() is threading.main_thread():
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, signal.SIG_IGN)


def exit_status() -> int:
    """130 after Ctrl-C, 143 after SIGTERM."""
    return EXIT_SIGTERM if _state["last"] == signal.SIGTERM else EXIT_SIGINT


def last_signal() -> int | None:
    """The signal that last asked to stop, if any (to pass it on to worker processes)."""
    return _state["last"]


def reset() -> None:
    _state["last"] = None
