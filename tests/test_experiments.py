"""Experiments: listing, validation of scenario files, summaries, and Ctrl-C between runs."""

import json

import pytest

from duckiesim import experiments
from duckiesim.cli import main

TINY = """description: two variants, two seeds, one second each
run:
  duration: 1.0
  localizer: ekf-icp
seeds: [0, 1]
variants:
  - name: plain
  - name: removed
    run:
      world_changes: {remove: [box_ne]}
"""


def test_list_names_every_shipped_scenario(capsys):
    assert main(["experiment", "--list"]) == 0
    listed = {line.split()[0] for line in capsys.readouterr().out.strip().splitlines()}
    assert {"nominal", "map-mismatch", "kidnapped", "noise-sweep", "original-vs-duckiesim", "corridor"} <= listed


def test_every_shipped_scenario_is_valid():
    for name in experiments.known_scenarios():
        scenario = experiments.load_scenario(name)
        assert scenario.runs and scenario.description


def test_unknown_scenario_lists_the_known_ones(capsys):
    assert main(["experiment", "no-such-thing"]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error.startswith("duckiesim: error: unknown scenario 'no-such-thing'") and "nominal" in error


@pytest.mark.parametrize("text, key", [
    (TINY.replace("seeds:", "seedz:"), "seedz"),
    (TINY.replace("  localizer: ekf-icp", "  localiser: ekf-icp"), "localiser"),
    (TINY.replace("remove: [box_ne]", "remove: [box_ne], paint: red"), "paint"),
    ("run: [1, 2\n", "not valid YAML"),
])
def test_malformed_scenario_exits_2_naming_file_and_key(tmp_path, capsys, text, key):
    path = tmp_path / "broken.yaml"
    path.write_text(text)
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(path) in error and key in error
    assert not (tmp_path / "out").exists()


def test_a_scenario_writes_every_run_and_a_summary(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "out" / "tiny" / "summary.json").read_text())
    assert [(row["variant"], row["seed"]) for row in summary["runs"]] == [
        ("plain", 0), ("plain", 1), ("removed", 0), ("removed", 1)]
    for row in summary["runs"]:
        assert 0 < row["ate_rmse_m"] < 0.03
        assert (tmp_path / "out" / "tiny" / row["variant"] / f"seed{row['seed']}" / "estimate.tum").is_file()
    markdown = (tmp_path / "out" / "tiny" / "summary.md").read_text()
    assert "| plain | 0 |" in markdown and "| removed | 2 |" in markdown


def test_ctrl_c_keeps_finished_runs_whole_and_exits_nonzero(tmp_path, capsys, monkeypatch):
    import duckiesim.runner as run_module

    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    real_run, calls = run_module.run, []  # experiments call duckiesim.runner.run

    def run_then_interrupt(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_run(*args, **kwargs)

    monkeypatch.setattr(run_module, "run", run_then_interrupt)
    code = main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 130
    assert "finished runs' files are whole in" in capsys.readouterr().err
    first = tmp_path / "out" / "tiny" / "plain" / "seed0"
    assert json.loads((first / "metrics.json").read_text())["scans"] == 40
    summary = json.loads((tmp_path / "out" / "tiny" / "summary.json").read_text())
    assert summary["interrupted"] and len(summary["runs"]) == 1
