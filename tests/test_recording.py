"""A run's rerun recording passes `rerun rrd verify` and holds everything the viewer needs; the
ATE in metrics.json is what evo computes from the written TUM files."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from duckiesim.cli import main

EXPECTED = {
    "/world/obstacles", "/world/map", "/world/truth", "/world/truth/footprint", "/world/estimate",
    "/world/estimate/footprint", "/world/paths/truth", "/world/paths/estimate", "/world/paths/odometry",
    "/world/scan", "/world/estimate_ellipse", "/errors/x", "/errors/y", "/errors/yaw", "/errors/position",
    "/errors/yaw_sigma3", "/consistency/nees", "/consistency/chi2_99", "/localizer/inlier_share",
    "/localizer/corrected", "/localizer/tracking", "/health",
}


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recorded")
    code = main(["run", "--duration", "3", "--localizer", "ekf-icp", "--no-progress", "--out", str(folder / "out"),
                 "--rrd", str(folder / "run.rrd")])
    assert code == 0
    return folder


def test_recording_verifies_and_holds_every_item(recorded_run):
    rerun_cli = Path(sys.executable).parent / "rerun"
    command = [str(rerun_cli)] if rerun_cli.exists() else [shutil.which("rerun")]
    result = subprocess.run([*command, "rrd", "verify", str(recorded_run / "run.rrd")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    from rerun.chunk import RrdReader

    chunks = RrdReader(str(recorded_run / "run.rrd")).stream().to_chunks()
    paths = {str(chunk.entity_path) for chunk in chunks}
    assert EXPECTED <= paths, EXPECTED - paths


def test_metrics_ate_equals_evo_ape_on_the_written_files(recorded_run):
    from evo.core import metrics as evo_metrics
    from evo.core import sync
    from evo.tools import file_interface

    out = recorded_run / "out"
    reference = file_interface.read_tum_trajectory_file(str(out / "groundtruth.tum"))
    estimate = file_interface.read_tum_trajectory_file(str(out / "estimate.tum"))
    reference, estimate = sync.associate_trajectories(reference, estimate)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((reference, estimate))
    ours = json.loads((out / "metrics.json").read_text())
    # the TUM files carry 9 decimals: agreement to well under a micrometre
    assert ours["ate_rmse_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), abs=1e-8)
    assert ours["ate_max_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.max), abs=1e-8)
    estimate_npz = np.load(out / "estimate.npz")
    assert estimate_npz["covariances"].shape == (120, 3, 3) and estimate_npz["corrected"].dtype == bool


def test_spawn_without_a_display_is_a_clear_error(capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["run", "--spawn", "--duration", "1", "--no-progress"]) == 2
    assert "--spawn needs a display" in capsys.readouterr().err
