"""Keyboard teleop: scripted keys through a pty, a short run ended by q, and the real CLI in tmux."""

from __future__ import annotations

import io
import os
import pty
import re
import select
import shlex
import shutil
import subprocess
import sys
import termios
import time
from pathlib import Path

import numpy as np
import pytest

from duckiesim.errors import DuckiesimError
from duckiesim.teleop import KeyboardTeleop

REPO = Path(__file__).resolve().parents[1]
POSE = np.array([1.0, -2.0, 0.5])


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


@pytest.fixture
def terminal():
    master, slave = pty.openpty()
    yield master, slave
    os.close(master)
    os.close(slave)


@pytest.fixture
def teleop(terminal):
    master, slave = terminal
    clock = FakeClock()
    screen = io.StringIO()
    driver = KeyboardTeleop(slave, screen, clock=clock)
    driver.test_clock, driver.test_screen = clock, screen
    yield driver
    driver.close()


def press(master: int, slave: int, keys: bytes) -> None:
    os.write(master, keys)
    # wait until the bytes reached the slave side (select does not consume them)
    assert select.select([slave], [], [], 2.0)[0], "keys did not arrive"


def test_keys_set_the_motion_and_speeds(terminal, teleop):
    master, slave = terminal
    assert teleop.command(0.0, POSE) == (0.0, 0.0)
    assert not teleop.finished and teleop.keep_running
    press(master, slave, b"i")
    assert teleop.command(0.025, POSE) == pytest.approx((0.3, 0.0))
    press(master, slave, b"w")
    assert teleop.command(0.05, POSE) == pytest.approx((0.33, 0.0))  # a speed key keeps the motion
    assert teleop.linear_speed == pytest.approx(0.33)
    press(master, slave, b"j")
    assert teleop.command(0.075, POSE) == pytest.approx((0.0, 1.0))
    press(master, slave, b"e")
    assert teleop.command(0.1, POSE) == pytest.approx((0.0, 1.1))
    press(master, slave, b"c")
    assert teleop.command(0.1, POSE) == pytest.approx((0.0, 0.99))
    press(master, slave, b"k")
    assert teleop.command(0.125, POSE) == (0.0, 0.0)
    press(master, slave, b"x")
    teleop.command(0.125, POSE)
    assert teleop.linear_speed == pytest.approx(0.297)
    press(master, slave, b"q")
    assert teleop.command(0.15, POSE) == (0.0, 0.0)
    assert teleop.finished and not teleop.keep_running


@pytest.mark.parametrize("keys, expected", [
    (b"u", (0.3, 1.0)), (b"o", (0.3, -1.0)), (b",", (-0.3, 0.0)), (b"l", (0.0, -1.0)),
    (b"m", (-0.3, -1.0)), (b".", (-0.3, 1.0)), (b"i ", (0.0, 0.0)), (b"iz", (0.0, 0.0)),
    (b"\x1b[A", (0.3, 0.0)), (b"\x1b[D", (0.0, 1.0)), (b"\x1bOB", (-0.3, 0.0)),
    (b"ijl,", (-0.3, 0.0)),  # all pending keys are read; the last motion key wins
])
def test_each_motion_key(terminal, teleop, keys, expected):
    master, slave = terminal
    press(master, slave, keys)
    assert teleop.command(0.0, POSE) == pytest.approx(expected)


def test_motion_stops_after_the_key_timeout_unless_the_key_repeats(terminal, teleop):
    master, slave = terminal
    clock = teleop.test_clock
    press(master, slave, b"i")
    assert teleop.command(0.0, POSE) == pytest.approx((0.3, 0.0))
    for _ in range(5):  # a held key: the terminal repeats it every 30-50 ms
        clock.now += 0.4
        press(master, slave, b"i")
        assert teleop.command(0.0, POSE) == pytest.approx((0.3, 0.0))
    clock.now += 0.4
    assert teleop.command(0.0, POSE) == pytest.approx((0.3, 0.0))
    clock.now += teleop.key_timeout  # released
    assert teleop.command(0.0, POSE) == (0.0, 0.0)
    press(master, slave, b"i")  # and it drives again on the next key
    assert teleop.command(0.0, POSE) == pytest.approx((0.3, 0.0))


def test_no_timeout_holds_until_stopped(terminal):
    master, slave = terminal
    clock = FakeClock()
    screen = io.StringIO()
    driver = KeyboardTeleop(slave, screen, key_timeout=0, clock=clock)
    try:
        press(master, slave, b"i")
        driver.command(0.0, POSE)
        clock.now += 60.0
        assert driver.command(0.0, POSE) == pytest.approx((0.3, 0.0))
        assert "drives until another key" in screen.getvalue()
    finally:
        driver.close()


def test_speed_limits(terminal, teleop):
    master, slave = terminal
    press(master, slave, b"w" * 40 + b"e" * 40 + b"o")
    assert teleop.command(0.0, POSE) == pytest.approx((1.0, -3.0))
    press(master, slave, b"x" * 200 + b"c" * 200 + b"u")
    v, w = teleop.command(0.0, POSE)
    assert 0 < v <= 0.011 and 0 < w <= 0.011


@pytest.mark.parametrize("key", [b"q", b"\x03"])
def test_quit_keys_finish_and_restore_the_terminal(terminal, key):
    master, slave = terminal
    before = termios.tcgetattr(slave)
    driver = KeyboardTeleop(slave, io.StringIO(), clock=FakeClock())
    try:
        mode = termios.tcgetattr(slave)
        assert not mode[3] & (termios.ICANON | termios.ECHO | termios.ISIG)  # Ctrl-C arrives as a byte
        press(master, slave, b"i" + key)
        assert driver.command(1.0, POSE) == (0.0, 0.0)
        assert driver.finished and not driver.keep_running
        assert termios.tcgetattr(slave) == before  # restored at once, before the run writes files
    finally:
        driver.close()
    driver.close()  # idempotent
    assert termios.tcgetattr(slave) == before


def test_close_restores_the_terminal(terminal):
    master, slave = terminal
    before = termios.tcgetattr(slave)
    with KeyboardTeleop(slave, io.StringIO()) as driver:
        assert termios.tcgetattr(slave) != before
        driver.command(0.0, POSE)
    assert termios.tcgetattr(slave) == before
    with pytest.raises(RuntimeError):  # an exception unwinding restores it too
        with KeyboardTeleop(slave, io.StringIO()):
            raise RuntimeError("boom")
    assert termios.tcgetattr(slave) == before


def test_screen_shows_help_and_status_in_place(terminal, teleop):
    master, slave = terminal
    press(master, slave, b"i")
    teleop.command(12.5, POSE)
    text = teleop.test_screen.getvalue()
    assert "u    i    o" in text and "q or Ctrl-C: quit" in text and "0.6 s" in text
    assert "speed 0.30 m/s" in text and "turn 1.00 rad/s" in text
    assert "v +0.30 m/s" in text and "(forward)" in text
    assert "t   12.50 s" in text and "x  +1.000 m" in text and "y  -2.000 m" in text and "+28.6 deg" in text
    assert "\x1b[2J" in text and "\x1b[12;1H\x1b[2K" in text  # cleared once, status at a fixed row
    teleop.test_clock.now += 1.0
    teleop.command(12.525, POSE)
    assert teleop.test_screen.getvalue().count("\x1b[2J") == 1  # redrawn in place, not scrolled


def test_not_a_tty_is_a_user_error():
    read, write = os.pipe()
    try:
        with pytest.raises(DuckiesimError, match="--teleop needs an interactive terminal"):
            KeyboardTeleop(read, io.StringIO())
    finally:
        os.close(read)
        os.close(write)


def test_a_run_ends_cleanly_on_q(terminal):
    """run.execute's contract: keep_running while driving, the loop stops once finished."""
    from duckiesim.config import RunConfig
    from duckiesim.runner import execute, prepare

    master, slave = terminal
    driver = KeyboardTeleop(slave, io.StringIO(), key_timeout=None)
    try:
        setup = prepare(RunConfig(duration=10.0), driver)
        press(master, slave, b"i")

        def on_step(index, frame, estimate):
            if index == 79:
                os.write(master, b"q")
                select.select([slave], [], [], 2.0)

        log, interrupted, _ = execute(setup, progress=False, on_step=on_step)
    finally:
        driver.close()
    assert not interrupted
    assert len(log.stamps) == 81  # q read by the command of scan 81, which is the last one
    assert log.map_T_base[-1][0] > 0.3  # 2 s forward at 0.3 m/s


def _pane(tmux, target: str) -> str:
    return subprocess.run([*tmux, "capture-pane", "-p", "-J", "-S", "-200", "-t", target],
                          capture_output=True, text=True, check=True).stdout


def _duckiesim_command() -> str:
    """The console script installed beside this Python (any venv, or none), else the module."""
    script = Path(sys.executable).parent / "duckiesim"
    if script.is_file() and os.access(script, os.X_OK):
        return shlex.quote(str(script))
    return f"{shlex.quote(sys.executable)} -m duckiesim.cli"


def test_cli_teleop_in_tmux(tmp_path):
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed")
    tmux = ["tmux", "-L", f"duckiesim-test-{os.getpid()}", "-f", "/dev/null"]
    out = tmp_path / "teleop"
    rc_file, before, after = tmp_path / "rc", tmp_path / "stty-before", tmp_path / "stty-after"
    q = shlex.quote
    script = (f"cd {q(str(REPO))} && stty -g > {q(str(before))}; "
              f"{_duckiesim_command()} run --teleop --duration 30 --out {q(str(out))} --no-progress; "
              f"echo $? > {q(str(rc_file))}; stty -g > {q(str(after))}; stty -a; echo TELEOP-TEST-DONE; sleep 60")
    subprocess.run([*tmux, "new-session", "-d", "-s", "teleop", "-x", "100", "-y", "40", script], check=True)
    try:
        deadline = time.monotonic() + 15.0
        while "pose x" not in _pane(tmux, "teleop"):  # the loop is running
            assert time.monotonic() < deadline, _pane(tmux, "teleop")
            time.sleep(0.1)
        for _ in range(6):
            subprocess.run([*tmux, "send-keys", "-t", "teleop", "i"], check=True)
            time.sleep(0.25)
        screen = _pane(tmux, "teleop")
        assert "duckiesim teleop" in screen and "u    i    o" in screen and "q or Ctrl-C: quit" in screen
        assert "speed 0.30 m/s" in screen and "(forward)" in screen and "pose x" in screen
        assert screen.count("duckiesim teleop") == 1  # drawn in place, not scrolling
        subprocess.run([*tmux, "send-keys", "-t", "teleop", "q"], check=True)
        deadline = time.monotonic() + 20.0
        while "TELEOP-TEST-DONE" not in (screen := _pane(tmux, "teleop")):
            assert time.monotonic() < deadline, screen
            time.sleep(0.1)
    finally:
        subprocess.run([*tmux, "kill-server"], capture_output=True)
    assert rc_file.read_text().strip() == "0", screen
    assert "results in" in screen
    stty = screen.split("TELEOP-TEST-DONE")[0].split("results in")[-1]  # the stty -a after the exit
    assert re.search(r"(?<![-\w])icanon\b", stty) and re.search(r"(?<![-\w])echo\b", stty), stty
    assert not re.search(r"-icanon\b|-echo\b", stty), stty
    assert after.read_text() == before.read_text()  # every terminal setting restored
    rows = np.loadtxt(out / "groundtruth.tum", ndmin=2)
    assert rows[-1, 1] > 0.1, rows[-1]
