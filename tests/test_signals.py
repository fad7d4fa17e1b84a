"""Ctrl-C and SIGTERM at random instants (importing, preparing, driving, localizing, writing):
every file left parses, says whether it is whole (metrics.json / PREFIX.json `interrupted`), and
the exit status says which signal ended it (130, 143), or 0 if the run was already done."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

SCENARIO = """description: two short runs
run: {duration: 15.0}
seeds: [0]
variants:
  - {name: a, run: {localizer: ekf-icp}}
  - {name: b, run: {localizer: amcl}}
"""


def _command(kind: str, tmp_path: Path) -> tuple[list[str], Path]:
    cli = [sys.executable, "-m", "duckiesim.cli"]
    if kind == "run":
        out = tmp_path / "run"
        return [*cli, "run", "--duration", "40", "--save-scans", "--no-progress", "--out", str(out)], out
    if kind == "map":
        out = tmp_path / "maps"
        return [*cli, "map", "--duration", "60", "--no-progress", "--out", str(out / "m")], out
    scenario = tmp_path / "tiny.yaml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "exp"
    return [*cli, "experiment", str(scenario), "--no-progress", "--out", str(out)], out


def _check_files(folder: Path) -> list[dict]:
    """Parse every file left; return the status files (metrics.json, PREFIX.json, summary.json)."""
    statuses = []
    if not folder.exists():
        return statuses
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        assert not path.name.startswith("."), f"temporary or lock file left: {path}"
        if path.suffix == ".json":
            data = json.loads(path.read_text())
            statuses.append(data)
        elif path.suffix == ".tum":
            rows = np.loadtxt(path, ndmin=2)
            assert rows.size == 0 or rows.shape[1] == 8
        elif path.suffix == ".npz":
            with np.load(path) as archive:
                for name in archive.files:
                    archive[name]
        elif path.suffix in (".yaml", ".md"):
            yaml.safe_load(path.read_text()) if path.suffix == ".yaml" else path.read_text()
        elif path.suffix == ".png":
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        elif path.suffix == ".pgm":
            assert path.read_bytes()[:2] == b"P5"
        else:
            raise AssertionError(f"unexpected file {path}")
    return statuses


def _trials(count: int, seed: int):
    rng = np.random.default_rng(seed)
    for index in range(count):
        kind = ("run", "map", "experiment")[index % 3]
        yield kind, (signal.SIGINT, signal.SIGTERM)[rng.integers(2)], float(rng.uniform(0.3, 9.0))


def _interrupt(kind, number, delay, tmp_path):
    tmp_path.mkdir(parents=True, exist_ok=True)
    command, out = _command(kind, tmp_path)
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
    time.sleep(delay)
    process.send_signal(number)
    if number == signal.SIGINT:  # a second Ctrl-C soon after, as an impatient user does
        time.sleep(0.05)
        if process.poll() is None:
            process.send_signal(number)
    _, stderr = process.communicate(timeout=120)
    code = process.returncode
    assert "Traceback" not in stderr, stderr
    expected = 130 if number == signal.SIGINT else 143
    if code == -number:  # only while Python starts, before duckiesim's handlers: nothing done yet
        assert not out.exists(), (code, stderr)
        return code
    assert code in (0, expected), (code, stderr)
    statuses = _check_files(out)
    for status in statuses:
        if "interrupted" in status and code == 0:
            assert status["interrupted"] is False
    if code == expected and statuses:
        assert any(status.get("interrupted") for status in statuses), statuses
    return code


@pytest.mark.parametrize("kind, number, delay", list(_trials(9, seed=2026)))
def test_a_signal_at_a_random_instant_leaves_whole_files(tmp_path, kind, number, delay):
    _interrupt(kind, number, delay, tmp_path)


@pytest.mark.slow
def test_one_hundred_signals(tmp_path):
    codes = [_interrupt(kind, number, delay, tmp_path / f"t{index}")
             for index, (kind, number, delay) in enumerate(_trials(100, seed=7))]
    counts = {code: codes.count(code) for code in set(codes)}
    print(counts)
    assert counts.get(130, 0) + counts.get(143, 0) >= 60  # most land while there is work to stop


def test_an_interrupt_inside_an_import_is_an_interrupt(monkeypatch, capsys):
    """A Ctrl-C inside a C extension's module init arrives as its ImportError("initialization
    failed") from the KeyboardInterrupt: the command says interrupted, no traceback, no error."""
    from duckiesim import cli

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as interrupt:
            raise ImportError("initialization failed") from interrupt

    monkeypatch.setattr(cli, "_cmd_run", interrupted_import)
    assert cli.main(["run", "--duration", "1"]) == 130
    assert capsys.readouterr().err.strip() == "duckiesim: interrupted"
    def broken_import(args):
        raise ImportError("no module named x")

    monkeypatch.setattr(cli, "_cmd_run", broken_import)
    with pytest.raises(ImportError):  # a real import fault is not hidden
        cli.main(["run", "--duration", "1"])
