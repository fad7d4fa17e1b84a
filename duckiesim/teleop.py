"""Keyboard driving in the terminal, in the manner of ROS's ``teleop_twist_keyboard``.

``KeyboardTeleop`` is a driver for ``duckiesim.runner.run``: the run calls ``command(t, map_T_base)``
once per laser scan (40 Hz of wall time with ``--teleop``, which runs in real time). Each call reads
every pending key without blocking (``select`` with a zero timeout, no threads), updates the
motion and redraws the help screen and a status line in place.

Keys (the ``teleop_twist_keyboard`` layout)::

       u    i    o        i/, forward/backward, j/l turn left/right in place,
       j    k    l        u/o forward arcing left/right, m/. backward arcing left/right,
       m    ,    .        k or space stop; any other key stops too; arrow keys drive.

    w/x: linear speed +/-10%     e/c: angular speed +/-10%     q or Ctrl-C: quit

A motion key drives for ``key_timeout`` seconds of wall time (0.6 s by default; ``0`` or ``None``:
until another key). Holding the key down keeps the robot moving, because the terminal repeats it;
the default is a little above the usual 500 ms initial key-repeat delay, so a held key does not
stutter. This is ``teleop_twist_keyboard``'s ``key_timeout`` behaviour.

The terminal goes into a cbreak-like mode on construction (no line buffering, no echo, and no
signal keys, so Ctrl-C arrives as the byte ``\\x03`` and quits like ``q``: the run ends cleanly,
writes its files and exits 0). It is restored on quit, in ``close()``, at interpreter exit
(``atexit``) and when the object is used as a context manager that an exception unwinds. The
screen goes to standard error when that is a terminal (else ``/dev/tty``), so standard output
stays clean.
"""

from __future__ import annotations

import atexit
import math
import os
import select
import sys
import time

from duckiesim.errors import DuckiesimError

DEFAULT_LINEAR = 0.3  # m/s
DEFAULT_ANGULAR = 1.0  # rad/s
MAX_LINEAR = 1.0
MAX_ANGULAR = 3.0
MIN_SPEED = 0.01  # decreasing by 10% never reaches zero; stop here
DEFAULT_KEY_TIMEOUT = 0.6  # s of wall time
REDRAW_PERIOD = 0.1  # s of wall time between status redraws when no key arrives

# key -> (sign of v, sign of w), as in teleop_twist_keyboard ('.' is backward with w > 0: the robot
# backs away to its right; 'm' backs away to its left).
MOVES = {
    "i": (1, 0), "o": (1, -1), "j": (0, 1), "l": (0, -1), "u": (1, 1),
    ",": (-1, 0), ".": (-1, 1), "m": (-1, -1),
    "k": (0, 0), " ": (0, 0),
}
ARROWS = {"A": (1, 0), "B": (-1, 0), "C": (0, -1), "D": (0, 1)}  # final byte of ESC [ A etc.
SPEEDS = {"w": (1.1, 1.0), "x": (0.9, 1.0), "e": (1.0, 1.1), "c": (1.0, 0.9)}
QUIT = {"q", "Q", "\x03", "\x04"}  # q, Ctrl-C, Ctrl-D
NOT_A_TTY = "--teleop needs an interactive terminal (stdin is not a TTY)"


def _help_lines(key_timeout: float | None) -> list[str]:
    if key_timeout:
        hold = (f"A motion key drives for {key_timeout:g} s; hold it down (key repeat) to keep "
                "driving.")
    else:
        hold = "A motion key drives until another key (k or space stops)."
    return [
        "duckiesim teleop: drive the robot with the keyboard",
        "---------------------------",
        "Moving around:     u    i    o      i/, : forward / backward",
        "                   j    k    l      j/l : turn left / right",
        "                   m    ,    .      u/o : forward arc left / right",
        "                                    m/. : backward arc left / right",
        "k or space: stop    (any other key stops too; arrow keys drive)",
        "w/x: linear speed +/-10%    e/c: angular speed +/-10%",
        hold,
        "q or Ctrl-C: quit (the run ends and writes its files)",
        "---------------------------",
    ]


def _describe(sign_v: int, sign_w: int) -> str:
    if sign_v == 0 and sign_w == 0:
        return "stop"
    along = {1: "forward", -1: "backward", 0: ""}[sign_v]
    if sign_v == 0:
        return "turn left" if sign_w > 0 else "turn right"
    if sign_w == 0:
        return along
    # Backing up with w > 0 swings the robot's path to its right (teleop_twist_keyboard's '.').
    side = "left" if sign_w * sign_v > 0 else "right"
    return f"{along} {side}"


def _default_output():
    try:
        if sys.stderr is not None and sys.stderr.isatty():
            return sys.stderr, False
    except (AttributeError, ValueError):
        pass
    try:
        return open("/dev/tty", "w", encoding="utf-8"), True
    except OSError:
        return None, False


class KeyboardTeleop:
    """A ``Driver`` reading keys from a terminal; see the module docstring for the keys."""

    def __init__(self, input=None, output=None, *, key_timeout: float | None = DEFAULT_KEY_TIMEOUT,
                 linear_speed: float = DEFAULT_LINEAR, angular_speed: float = DEFAULT_ANGULAR,
                 max_linear: float = MAX_LINEAR, max_angular: float = MAX_ANGULAR, clock=time.monotonic):
        """``input``: a file object or descriptor of a terminal (default standard input);
        ``output``: where the screen goes (default standard error if a terminal, else /dev/tty);
        ``clock``: wall-clock seconds, for the key timeout."""
        import termios

        stream = sys.stdin if input is None else input
        try:
            self._fd = stream if isinstance(stream, int) else stream.fileno()
        except (AttributeError, ValueError, OSError):
            raise DuckiesimError(NOT_A_TTY) from None
        if not os.isatty(self._fd):
            raise DuckiesimError(NOT_A_TTY)
        self.key_timeout = key_timeout if key_timeout and key_timeout > 0 else None
        self.max_linear = float(max_linear)
        self.max_angular = float(max_angular)
        self.linear_speed = min(float(linear_speed), self.max_linear)
        self.angular_speed = min(float(angular_speed), self.max_angular)
        self._clock = clock
        self._move = (0, 0)
        self._last_key = None  # wall time of the last key that set or kept the motion
        self._quit = False
        self._pending = b""  # an escape sequence split across reads
        self._command = (0.0, 0.0)
        self._sim_time = None
        self._pose = None
        self._drawn = False
        self._last_draw = -math.inf
        self._status_row = 0
        self._closed = False
        if output is None:
            self._out, self._owns_out = _default_output()
        else:
            self._out, self._owns_out = output, False
        self._saved = termios.tcgetattr(self._fd)
        mode = termios.tcgetattr(self._fd)
        mode[0] &= ~(termios.IXON | termios.ICRNL | termios.BRKINT | termios.ISTRIP | termios.INPCK)
        mode[3] &= ~(termios.ICANON | termios.ECHO | termios.ISIG | termios.IEXTEN)
        mode[6] = list(mode[6])
        mode[6][termios.VMIN] = 1
        mode[6][termios.VTIME] = 0
        termios.tcsetattr(self._fd, termios.TCSAFLUSH, mode)
        self._raw = True
        atexit.register(self.close)

    # -- the Driver interface -----------------------------------------------------------------

    @property
    def finished(self) -> bool:
        """True once q or Ctrl-C was pressed (or the terminal went away)."""
        return self._quit

    @property
    def keep_running(self) -> bool:
        """The run goes on until the user quits (no route to end); False once finished."""
        return not self._quit

    def command(self, t: float, map_T_base) -> tuple[float, float]:
        now = self._clock()
        self._sim_time = float(t)
        self._pose = tuple(float(value) for value in map_T_base[:3]) if map_T_base is not None else None
        keyed = False
        if not self._quit:
            keyed = self._handle(self._read(), now)
        if not self._quit and self.key_timeout is not None and self._move != (0, 0) \
                and self._last_key is not None and now - self._last_key > self.key_timeout:
            self._move = (0, 0)
            keyed = True
        if self._quit:
            self._command = (0.0, 0.0)
        else:
            self._command = (self._move[0] * self.linear_speed, self._move[1] * self.angular_speed)
        if keyed or not self._drawn or now - self._last_draw >= REDRAW_PERIOD:
            self._draw(now)
        if self._quit:
            self._restore_terminal()
        return self._command

    # -- input -----------------------------------------------------------------------------------

    def _read(self) -> bytes:
        if not self._raw:
            return b""
        data = b""
        while True:
            try:
                ready, _, _ = select.select([self._fd], [], [], 0)
            except (OSError, ValueError):
                ready = None
            if ready is None:
                self._quit = True
                break
            if not ready:
                break
            try:
                chunk = os.read(self._fd, 1024)
            except OSError:  # the terminal went away (EIO on a hung-up pty)
                chunk = b""
            if not chunk:
                self._quit = True
                break
            data += chunk
        if self._pending and not data:
            self._pending = b""  # a lone ESC with nothing after it: drop it
        return data

    def _keys(self, data: bytes):
        """Yield one key per byte; an ESC [ / ESC O sequence yields its final byte prefixed by ESC."""
        data = self._pending + data
        self._pending = b""
        index = 0
        while index < len(data):
            byte = data[index]
            if byte != 0x1B:
                yield chr(byte)
                index += 1
                continue
            if index + 1 >= len(data):
                self._pending = data[index:]
                return
            if data[index + 1] not in (ord("["), ord("O")):
                index += 1  # a bare ESC: ignore it
                continue
            end = index + 2
            while end < len(data) and 0x30 <= data[end] <= 0x3F:  # parameter bytes
                end += 1
            if end >= len(data):
                self._pending = data[index:]
                return
            yield "\x1b" + chr(data[end])
            index = end + 1

    def _handle(self, data: bytes, now: float) -> bool:
        handled = False
        for key in self._keys(data):
            handled = True
            if key in QUIT:
                self._quit = True
                self._move = (0, 0)
                return True
            if key in MOVES:
                self._move = MOVES[key]
                self._last_key = now
            elif key.startswith("\x1b"):
                if key[1:] in ARROWS:
                    self._move = ARROWS[key[1:]]
                    self._last_key = now
                # other escape sequences (function keys etc.) are ignored
            elif key in SPEEDS:
                linear, angular = SPEEDS[key]
                self.linear_speed = min(self.max_linear, max(MIN_SPEED, self.linear_speed * linear))
                self.angular_speed = min(self.max_angular, max(MIN_SPEED, self.angular_speed * angular))
                self._last_key = now  # like teleop_twist_keyboard: a speed key keeps the motion going
            else:
                self._move = (0, 0)  # anything else: stop
                self._last_key = now
        return handled

    # -- screen ----------------------------------------------------------------------------------

    def status_lines(self) -> list[str]:
        v, w = self._command
        state = "quit: ending the run, writing its files" if self._quit else _describe(*self._move)
        lines = [f"speed {self.linear_speed:.2f} m/s (max {self.max_linear:g})   "
                 f"turn {self.angular_speed:.2f} rad/s (max {self.max_angular:g})",
                 f"command v {v:+.2f} m/s  w {w:+.2f} rad/s  ({state})"]
        where = "t    -.-- s" if self._sim_time is None else f"t {self._sim_time:7.2f} s"
        if self._pose is not None:
            x, y, yaw = self._pose
            where += f"   pose x {x:+7.3f} m  y {y:+7.3f} m  yaw {math.degrees(yaw):+7.1f} deg"
        lines.append(where)
        return lines

    def _write(self, text: str) -> None:
        if self._out is None:
            return
        try:
            self._out.write(text)
            self._out.flush()
        except (OSError, ValueError):
            self._out = None  # the terminal went away: drive on without a screen

    def _draw(self, now: float) -> None:
        self._last_draw = now
        parts = []
        if not self._drawn:
            help_lines = _help_lines(self.key_timeout)
            self._status_row = len(help_lines) + 1
            # hide the cursor, clear the screen, draw the help once
            parts.append("\x1b[?25l\x1b[H\x1b[2J" + "\r\n".join(help_lines))
            self._drawn = True
        for offset, line in enumerate(self.status_lines()):
            parts.append(f"\x1b[{self._status_row + offset};1H\x1b[2K{line}")
        # park the cursor on the line below, where anything else written (a warning) goes
        parts.append(f"\x1b[{self._status_row + 3};1H")
        self._write("".join(parts))

    # -- terminal ----------------------------------------------------------------------------------

    def _restore_terminal(self) -> None:
        if not self._raw:
            return
        self._raw = False
        import termios

        try:
            # TCSAFLUSH: keys still queued (a held key) do not spill into the shell afterwards
            termios.tcsetattr(self._fd, termios.TCSAFLUSH, self._saved)
        except (OSError, termios.error):
            pass
        if self._drawn:
            self._write("\x1b[?25h\r\n")

    def close(self) -> None:
        """Restore the terminal (idempotent); also run at interpreter exit."""
        if self._closed:
            return
        self._closed = True
        self._restore_terminal()
        if self._drawn:
            self._write("\x1b[?25h")
        if self._owns_out and self._out is not None:
            try:
                self._out.close()
            except OSError:
                pass
        self._out = None
        atexit.unregister(self.close)

    def __enter__(self) -> "KeyboardTeleop":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
