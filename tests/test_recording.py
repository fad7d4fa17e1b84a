"""A run's rerun recording passes `rerun rrd verify` and holds everything the viewer needs; the
viewer draws what a localizer's drawables() and Estimate give (particles, inliers, diagnostics) and
opens on a top view of the map beside separate position and yaw error plots; the ATE in
metrics.json is what evo computes from the written TUM files."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from duckiesim.cli import main

EXPECTED = {
    "/world", "/world/obstacles", "/world/map", "/world/truth", "/world/truth/footprint", "/world/estimate",
    "/world/estimate/footprint", "/world/paths/truth", "/world/paths/estimate", "/world/paths/odometry",
    "/world/scan", "/world/estimate_ellipse", "/errors/position/x", "/errors/position/y",
    "/errors/position/norm", "/errors/yaw/error", "/errors/yaw/plus_3sigma", "/errors/yaw/minus_3sigma",
    "/consistency/nees", "/consistency/chi2_99", "/localizer/inlier_share", "/localizer/corrected",
    "/localizer/tracking", "/health",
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
    _check_layout(recorded_run / "run.rrd")


def _rows(rrd: Path, entity: str, column: str, blueprint: bool = False) -> list:
    """Every logged value of one component of one entity, in logging order."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    store = reader.blueprints()[0] if blueprint else None
    values = []
    for chunk in reader.stream(store=store).to_chunks():
        if str(chunk.entity_path) != entity:
            continue
        batch = chunk.to_record_batch()
        if column in batch.schema.names:
            values.extend(batch.column(column).to_pylist())
    return values


def _views(rrd: Path) -> dict[str, dict]:
    """The blueprint's views by display name: class, origin, contents and 2D bounds."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    found: dict[str, dict] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        path = str(chunk.entity_path)
        for row in chunk.to_record_batch().to_pylist():
            found.setdefault(path.removesuffix("/ViewContents").removesuffix("/VisualBounds2D"), {}).update(row)
    views = {}
    for path, row in found.items():
        if path.startswith("/view/") and "ViewBlueprint:display_name" in row:
            views[row["ViewBlueprint:display_name"][0]] = {
                "class": row["ViewBlueprint:class_identifier"][0], "origin": row["ViewBlueprint:space_origin"][0],
                "contents": row.get("ViewContents:query"), "bounds": row.get("VisualBounds2D:range")}
    return views


def _check_layout(rrd: Path) -> None:
    views = _views(rrd)
    top = views["map (top view)"]
    # a 2D view always looks straight down; its origin is the parent of the mirrored map frame
    assert top["class"] == "2D" and top["origin"] == "/" and top["contents"] == ["+ /world/**"], top
    assert top["bounds"] and top["bounds"][0]["x_range"][0] < top["bounds"][0]["x_range"][1]
    assert _rows(rrd, "/world", "Transform3D:scale") == [[[1.0, -1.0, 1.0]]]  # map y up on the screen
    # metres and radians no longer share an axis
    assert views["position errors (m)"] == {"class": "TimeSeries", "origin": "errors/position",
                                            "contents": ["$origin/**"], "bounds": None}
    assert views["yaw error and its 3-sigma bound (deg)"]["origin"] == "errors/yaw"
    assert not any(view["origin"] == "errors" for view in views.values())
    assert {"NEES and its chi2 99% bound", "localizer", "health"} <= set(views)


def test_viewer_draws_the_drawables_and_diagnostics(tmp_path, mybot):
    """RerunViz alone, fed as the run loop feeds it: particles (subsampled, colored by weight,
    cleared once gone), scan inliers, every diagnostics key, an empty Drawables and no estimate."""
    from duckiesim.localization.base import Drawables, Estimate
    from duckiesim.sim import SensorFrame
    from duckiesim.viz import MAX_PARTICLES_DRAWN, RerunViz, particle_subset
    from duckiesim.world import build_world

    world = build_world(mybot, "default")
    rrd = tmp_path / "viz.rrd"
    viz = RerunViz(rrd)
    rng = np.random.default_rng(3)
    viz.log_world(world, mybot, Drawables(map_points=rng.uniform(-4, 4, (300, 2))))
    beams = len(mybot.laser.angles)
    ranges = np.full(beams, 2.0)
    ranges[:20] = np.inf  # 20 beams without a return: inliers cover the valid beams only
    inliers = np.arange(beams - 20) % 3 == 0
    particles = rng.normal(size=(5000, 3))
    weights = rng.uniform(size=5000)
    for index in range(6):
        pose = np.array([0.1 * index, 0.0, 0.0])
        frame = SensorFrame(0.025 * (index + 1), ranges, pose.copy(), pose.copy(), pose.copy())
        estimate = None if index == 1 else Estimate(pose + 0.01, np.diag([1e-4, 1e-4, 1e-4]), True, "tracking",
                                                    {"inlier_share": 0.5 + 0.1 * index, "particles used": 5000.0})
        drawables = (Drawables(particles=particles, particle_weights=weights, scan_inliers=inliers) if index < 4
                     else Drawables())
        viz.log_step(index, frame, estimate, drawables)
    viz.close()

    clouds = _rows(rrd, "/world/particles", "Points2D:positions")
    assert len(clouds) == 4 and all(0 < len(cloud) <= MAX_PARTICLES_DRAWN for cloud in clouds)
    drawn = particle_subset(len(particles))
    np.testing.assert_allclose(clouds[0], particles[drawn, :2], atol=1e-6)
    red = np.array(_rows(rrd, "/world/particles", "Points2D:colors")[0]) >> 24  # 0xRRGGBBAA
    assert len(set(red)) > 100 and np.corrcoef(red, weights[drawn])[0, 1] > 0.99  # by weight
    assert _rows(rrd, "/world/particles", "Clear:is_recursive") == [[False]]  # gone when the localizer has none
    scans = _rows(rrd, "/world/scan", "Points2D:colors")
    assert len(scans) == 6 and all(len(scan) == beams - 20 for scan in scans)
    assert len(set(scans[0])) == 2 and len(set(scans[5])) == 1  # inliers marked, then none given
    assert len(_rows(rrd, "/localizer/inlier_share", "Scalars:scalars")) == 5  # no estimate at scan 1
    assert len(_rows(rrd, "/localizer/particles\\ used", "Scalars:scalars")) == 5
    yaw_bound = _rows(rrd, "/errors/yaw/plus_3sigma", "Scalars:scalars")
    assert yaw_bound[0] == pytest.approx([np.degrees(3 * 0.01)])
    assert len(_rows(rrd, "/world/map", "Points2D:positions")[0]) == 300
    _check_layout(rrd)


def test_viewer_without_a_localizer(tmp_path, mybot):
    from duckiesim.localization.base import Drawables
    from duckiesim.sim import SensorFrame
    from duckiesim.viz import RerunViz
    from duckiesim.world import build_world

    rrd = tmp_path / "none.rrd"
    viz = RerunViz(rrd)
    viz.log_world(build_world(mybot, "default"), mybot, Drawables())
    frame = SensorFrame(0.025, np.full(len(mybot.laser.angles), 3.0), np.zeros(3), np.zeros(3), np.zeros(3))
    viz.log_step(0, frame, None, Drawables())
    viz.close()
    assert not _rows(rrd, "/world/map", "Points2D:positions") and not _rows(rrd, "/world/particles",
                                                                             "Points2D:positions")
    assert len(_rows(rrd, "/world/scan", "Points2D:positions")[0]) == len(mybot.laser.angles)
    _check_layout(rrd)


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
