"""Sweeps in scenario files: the cells a grid or a random sweep makes, the settings each run gets,
the statistics per cell (checked by hand), summary.png, and the errors a bad sweep gets."""

import json
import math

import numpy as np
import pytest
from PIL import Image

from duckiesim import experiments
from duckiesim.cli import main
from duckiesim.sweep import mean_std_ci95, parse_sweep

GRID = """description: a grid over laser noise and encoder slip
run: {duration: 2.0, trajectory: figure8}
seeds: [0, 1, 2]
variants:
  - {name: ekf-icp, run: {localizer: ekf-icp}}
  - {name: original, run: {localizer: ekf-icp-original}}
sweep:
  grid:
    robot_args.laser_stddev: ["0.005", "0.05"]
    simulation.encoders.slip: [0.0, 0.03]
  plot: [ate_rmse_m, yaw_rmse_deg]
"""


def test_a_grid_makes_every_combination_and_each_run_gets_its_cells_settings(tmp_path):
    path = tmp_path / "grid.yaml"
    path.write_text(GRID)
    scenario = experiments.load_scenario(str(path))
    assert len(scenario.runs) == 2 * 4 * 3
    assert [run.variant for run in scenario.runs[:12:3]] == [
        "ekf-icp/laser_stddev=0.005,slip=0", "ekf-icp/laser_stddev=0.005,slip=0.03",
        "ekf-icp/laser_stddev=0.05,slip=0", "ekf-icp/laser_stddev=0.05,slip=0.03"]
    for run in scenario.runs:
        values = dict(run.cell.values)
        assert run.config.robot_args["laser_stddev"] == values["robot_args.laser_stddev"]
        assert run.config.simulation.encoders.slip == values["simulation.encoders.slip"]
        assert run.config.localizer == {"ekf-icp": "ekf-icp", "original": "ekf-icp-original"}[run.base_variant]
        assert run.config.duration == 2.0  # the shared settings stay


def test_a_random_sweep_draws_from_its_own_seed_within_the_bounds():
    spec = {"random": {"samples": 50, "seed": 3, "keys": {
        "simulation.encoders.slip": {"uniform": [0.0, 0.05]},
        "simulation.encoders.noise_stddev_per_rad": {"log_uniform": [0.001, 0.1]},
        "localization.min_correspondences": {"integers": [20, 22]},
        "robot_args.laser_stddev": {"choice": ["0.005", "0.01"]}}}}
    first, again, other = (parse_sweep(spec, "s.yaml"), parse_sweep(spec, "s.yaml"),
                           parse_sweep({"random": {**spec["random"], "seed": 4}}, "s.yaml"))
    assert first.cells == again.cells and first.cells != other.cells
    values = np.array([[v for _, v in cell.values][:3] for cell in first.cells], dtype=float)
    assert ((0 <= values[:, 0]) & (values[:, 0] <= 0.05)).all()
    assert ((0.001 <= values[:, 1]) & (values[:, 1] <= 0.1)).all()
    assert np.log10(values[:, 1]).std() > 0.3  # spread over the decades, not bunched at the top
    assert set(values[:, 2]) == {20, 21, 22}  # both ends included
    assert {dict(cell.values)["robot_args.laser_stddev"] for cell in first.cells} == {"0.005", "0.01"}
    assert [cell.name for cell in first.cells[:2]] == ["sample00", "sample01"]


def test_the_confidence_interval_is_students_t():
    values = [0.010, 0.014, 0.011, 0.019]
    stats = mean_std_ci95(values)
    std = math.sqrt(sum((v - 0.0135) ** 2 for v in values) / 3)
    assert stats["mean"] == pytest.approx(0.0135) and stats["std"] == pytest.approx(std)
    assert stats["ci95"] == pytest.approx(3.182446305 * std / 2)  # t(0.975, 3) from the tables
    assert mean_std_ci95([0.2]) == {"n": 1, "mean": 0.2, "std": None, "ci95": None}
    assert mean_std_ci95([None, float("nan")])["n"] == 0


def test_a_sweep_runs_and_summarizes_each_cell(tmp_path):
    path = tmp_path / "grid.yaml"
    path.write_text(GRID.replace("seeds: [0, 1, 2]", "seeds: [0, 1]").replace(
        '["0.005", "0.05"]', '["0.005"]'))
    out = tmp_path / "out"
    assert main(["experiment", str(path), "--out", str(out), "--no-progress", "--workers", "2"]) == 0
    folder = out / "grid"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["sweep"] == {"mode": "grid", "keys": ["robot_args.laser_stddev", "simulation.encoders.slip"],
                                "plot": ["ate_rmse_m", "yaw_rmse_deg"], "cells": 2}
    assert len(summary["runs"]) == 8 and len(summary["variants"]) == 4
    for entry in summary["variants"]:  # each cell's statistics, from its runs' own metrics.json
        runs = [json.loads((folder / entry["variant"] / f"seed{seed}" / "metrics.json").read_text())
                for seed in (0, 1)]
        ates = [run["ate_rmse_m"] for run in runs]
        assert entry["ate_rmse_m_mean"] == pytest.approx(np.mean(ates))
        assert entry["ate_rmse_m_std"] == pytest.approx(np.std(ates, ddof=1))
        assert entry["ate_rmse_m_ci95"] == pytest.approx(12.70620474 * np.std(ates, ddof=1) / math.sqrt(2))
        config = (folder / entry["variant"] / "seed0" / "config.yaml").read_text()
        assert f"slip: {entry['sweep']['simulation.encoders.slip']}" in config
    slipping = [e for e in summary["variants"] if e["sweep"]["simulation.encoders.slip"] == 0.03]
    assert all(e["ate_rmse_m_mean"] > 0 for e in slipping)
    markdown = (folder / "summary.md").read_text()
    assert "Per sweep cell" in markdown and "| ekf-icp | 0.005 | 0.03 | 2 |" in markdown
    image = np.asarray(Image.open(folder / "summary.png").convert("L"), dtype=float)
    assert image.shape[1] > 600 and image.std() > 10  # 2 x 2 panels with lines, not a blank page


@pytest.mark.parametrize("sweep, expected", [
    ("sweep: {grid: {robot_args.laser_stddev: []}}", "a non-empty list of values"),
    ("sweep: {grid: {seed: [1, 2]}}", "seed is set by 'seeds'"),
    ("sweep: {grid: {x: [1]}, random: {samples: 2, keys: {x: {uniform: [0, 1]}}}}", "one of them"),
    ("sweep: {grids: {x: [1]}}", "unknown key 'grids'"),
    ("sweep: {random: {samples: 0, keys: {x: {uniform: [0, 1]}}}}", "samples is a whole number"),
    ("sweep: {random: {samples: 2, keys: {x: {uniform: [1, 0]}}}}", "LOW <= HIGH"),
    ("sweep: {random: {samples: 2, keys: {x: {log_uniform: [0, 1]}}}}", "LOW > 0"),
    ("sweep: {random: {samples: 2, keys: {x: {gauss: [0, 1]}}}}", "one of {uniform"),
    ("sweep: {grid: {simulation.encoders.slipp: [0.1]}}", "slipp"),
    ("sweep: {grid: {simulation.encoders.slip: [.nan]}}", "not a finite number"),
    ("sweep: {grid: {duration: [1.0]}, plot: [no_such_metric]}", "no_such_metric"),
    ("sweep: {grid: {duration: [1.0, 1.0]}}", "more than once"),
    ("sweep: {grid: {duration: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]}, plot: [ate_rmse_m]}\nseeds: "
     + str(list(range(1001))), "runs a scenario may have"),
])
def test_a_bad_sweep_exits_2_naming_the_file_and_what(tmp_path, capsys, sweep, expected):
    path = tmp_path / "bad.yaml"
    path.write_text("description: bad\nrun: {duration: 1.0}\n" + sweep + "\n")
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and error[0].startswith("duckiesim: error: ") and str(path) in error[0]
    assert expected in error[0]
    assert not (tmp_path / "out").exists()
