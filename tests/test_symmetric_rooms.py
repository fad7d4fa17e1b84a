"""A bare room's four walls constrain x, y and yaw but not which of the room's symmetric poses the
robot is at: tracked from a known start, reported as several candidates from an unknown one, and
resolved by a single box."""

import numpy as np
import pytest

from duckiesim import se2
from duckiesim.config import RunConfig
from duckiesim.runner import run
from duckiesim.tum import read_tum

ROOM = """<mujoco model="{name}">
  <worldbody>
    <geom name="floor" type="plane" size="6 6 0.1"/>
    <geom name="wall_n" type="box" pos="0 {hy_wall} 0.3" size="{hx_out} 0.05 0.3"/>
    <geom name="wall_s" type="box" pos="0 -{hy_wall} 0.3" size="{hx_out} 0.05 0.3"/>
    <geom name="wall_e" type="box" pos="{hx_wall} 0 0.3" size="0.05 {hy} 0.3"/>
    <geom name="wall_w" type="box" pos="-{hx_wall} 0 0.3" size="0.05 {hy} 0.3"/>
    {extra}
    <site name="spawn" pos="0.5 -0.3 0" euler="0 0 0"/>
  </worldbody>
</mujoco>
"""


def _room(tmp_path, name, hx, hy, extra=""):
    path = tmp_path / f"{name}.xml"
    path.write_text(ROOM.format(name=name, hx_wall=hx + 0.05, hy_wall=hy + 0.05, hx_out=hx + 0.1, hy=hy, extra=extra))
    return path


def test_a_bare_room_is_tracked_from_a_known_start(tmp_path):
    metrics = run(RunConfig(world=str(_room(tmp_path, "square", 3.0, 3.0)), duration=20.0), progress=False).metrics
    assert metrics["health_lost_s"] == 0 and metrics["corrections_rejected"] == 0
    assert metrics["corrections_applied"] == metrics["scans"]
    assert metrics["ate_max_m"] < 0.03


@pytest.mark.parametrize("name, hx, hy, symmetric", [("square", 3.0, 3.0, 4), ("rectangle", 4.0, 3.0, 2)])
def test_an_unknown_start_in_a_symmetric_room_reports_its_candidates(tmp_path, name, hx, hy, symmetric):
    out = tmp_path / "run"
    metrics = run(RunConfig(world=str(_room(tmp_path, name, hx, hy)), duration=20.0, initial_pose="unknown"), out,
                  progress=False).metrics
    assert metrics["symmetric_candidates_max"] == symmetric
    assert metrics["health_uncertain_s"] > 15.0 and metrics["relocalizations"] == 0  # no confident guess
    _, truth = read_tum(out / "groundtruth.tum")
    candidates = np.array(metrics["symmetric_candidates_last"])
    assert len(candidates) == symmetric
    gaps = [se2.between(truth[-1], c) for c in candidates]
    assert min(np.hypot(g[0], g[1]) + abs(g[2]) for g in gaps) < 0.05  # the truth is one of them
    assert metrics["nees_mean"] < 6.0  # the covariance spans the candidates it does not choose between


def test_one_box_breaks_the_symmetry(tmp_path):
    box = '<geom name="box" type="box" pos="-2.0 1.5 0.3" size="0.3 0.3 0.3"/>'
    out = tmp_path / "run"
    metrics = run(RunConfig(world=str(_room(tmp_path, "square_box", 3.0, 3.0, box)), duration=20.0,
                            initial_pose="unknown"), out, progress=False).metrics
    assert metrics["relocalizations"] >= 1 and metrics["health_tracking_s"] > 10.0
    _, truth = read_tum(out / "groundtruth.tum")
    _, estimate = read_tum(out / "estimate.tum")
    assert np.hypot(*(truth[-1, :2] - estimate[-1, :2])) < 0.05
