"""The back end of ``duckiesim map`` against the simulator's truth: loops close where they should
and never between look-alike places; the pose graph's optimizer and its robust kernel on known
geometry."""

import json

import numpy as np
import pytest

from duckiesim import se2
from duckiesim.config import RunConfig, from_dict, to_dict
from duckiesim.drive import REAL_ROBOT_ENCODERS
from duckiesim.mapmaker import build_map
from duckiesim.posegraph import LOOP, PoseGraph

ROOM_CENTRES = (3.0, 7.5, 12.0)  # identical rooms north of one corridor, 4.5 m apart
CORRIDOR_END = 15.0


def _box(name, x0, y0, x1, y1):
    return (f'<geom name="{name}" type="box" pos="{(x0 + x1) / 2:.3f} {(y0 + y1) / 2:.3f} 0.3" '
            f'size="{max((x1 - x0) / 2, 0.05):.3f} {max((y1 - y0) / 2, 0.05):.3f} 0.3"/>')


def _identical_rooms_world(path):
    """A corridor (y in [-1, 1]) with three identical rooms (3 x 3 m, a 1 m door, a box in the same
    corner) opening north: a scan in one room fits the others exactly."""
    geoms = [_box("south", 0.0, -1.05, CORRIDOR_END, -0.95), _box("west", -0.05, -1.0, 0.05, 1.0),
             _box("east", CORRIDOR_END - 0.05, -1.0, CORRIDOR_END + 0.05, 1.0)]
    x = 0.0
    for k, centre in enumerate(ROOM_CENTRES):
        geoms.append(_box(f"north{k}", x, 0.95, centre - 0.5, 1.05))  # the corridor's wall up to the door
        x = centre + 0.5
        geoms += [_box(f"room{k}_w", centre - 1.55, 1.0, centre - 1.45, 4.0),
                  _box(f"room{k}_e", centre + 1.45, 1.0, centre + 1.55, 4.0),
                  _box(f"room{k}_n", centre - 1.55, 3.95, centre + 1.55, 4.05),
                  _box(f"room{k}_box", centre + 0.5, 2.8, centre + 0.9, 3.2)]
    geoms.append(_box("north_end", x, 0.95, CORRIDOR_END, 1.05))
    path.write_text('<mujoco model="identical_rooms"><worldbody>'
                    '<geom name="floor" type="plane" size="20 20 0.1"/>' + "".join(geoms) +
                    '<site name="spawn" pos="1 0 0" euler="0 0 0"/></worldbody></mujoco>')
    return path


def _there_and_back(path):
    """Along the corridor into every room and out, then back the same way."""
    out = [[1.0, 0.0]]
    for centre in ROOM_CENTRES:
        out += [[centre, 0.0], [centre, 2.2], [centre, 0.0]]
    out.append([CORRIDOR_END - 1.0, 0.0])
    route = out + out[-2::-1]
    path.write_text("speed: 0.35\nwaypoints:\n" + "".join(f"  - [{x}, {y}]\n" for x, y in route))
    return path


@pytest.fixture(scope="module")
def identical_rooms(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rooms")
    config = from_dict(RunConfig, {
        "world": str(_identical_rooms_world(folder / "rooms.xml")),
        "trajectory": str(_there_and_back(folder / "route.yaml")), "duration": 200.0,
        # a real robot's odometry: the front end alone drifts centimetres, and the rooms invite closures
        "simulation": {"encoders": to_dict(REAL_ROBOT_ENCODERS)},
        "mapping": {"front_end": {"local_map_keyframes": 40}}}, "test")
    figures = build_map(config, folder / "map", progress=False)
    return figures, json.loads((folder / "map.graph.json").read_text()), np.loadtxt(folder / "map.tum")


def test_identical_rooms_close_loops_but_never_between_rooms(identical_rooms):
    figures, graph, _ = identical_rooms
    back_end = figures["back_end"]
    assert back_end["closures_accepted"] >= 5
    # every accepted closure's measurement is within a few cm of the true relative pose along the
    # directions its scan fixes, and none is off by more than 0.3 m at all; one between two rooms
    # would be 4.5 m off
    assert back_end["closures_false_accepted"] == 0
    assert back_end["closures_true_error_max_fixed_m"] < 0.15
    loops = [edge for edge in graph["edges"] if edge["kind"] == LOOP]
    assert sum(edge["enabled"] for edge in loops) >= 5
    # the front end's chain alone drifts centimetres (its yaw search holds it against the real
    # odometry's turns); the closures bring the map's poses nearer the truth, never further
    assert back_end["front_end_only_ate_rmse_m"] > 0.05
    assert figures["ate_rmse_m"] < min(0.06, back_end["front_end_only_ate_rmse_m"])


def test_graph_file_holds_the_nodes_edges_and_closures(identical_rooms):
    figures, graph, _ = identical_rooms
    assert len(graph["nodes"]) == figures["back_end"]["nodes"]
    stamps = [node["stamp"] for node in graph["nodes"]]
    assert stamps == sorted(stamps)
    odometry = [edge for edge in graph["edges"] if edge["kind"] == "odometry"]
    assert [(edge["i"], edge["j"]) for edge in odometry] == [(k, k + 1) for k in range(len(graph["nodes"]) - 1)]
    statuses = [closure["status"] for closure in graph["closures"]]
    assert statuses.count("accepted") == figures["back_end"]["closures_accepted"]
    for closure in graph["closures"]:
        if closure["edge"] is not None:
            edge = graph["edges"][closure["edge"]]
            assert (edge["i"], edge["j"]) == (closure["anchor"], closure["node"])


def test_a_scan_that_is_a_node_sits_at_the_node(identical_rooms):
    """Every scan that became a node is where the optimized graph puts the node, the scans whose
    closures re-anchored the front end too (they were once shifted by the correction)."""
    _, graph, trajectory = identical_rooms
    at_stamp = {round(row[0], 6): row for row in trajectory}
    for node in graph["nodes"]:
        x, y, yaw = node["pose"]
        row = at_stamp[round(node["stamp"], 6)]
        qz, qw = row[6], row[7]
        assert np.hypot(row[1] - x, row[2] - y) < 1e-6
        assert abs(se2.wrap_angle(2 * np.arctan2(qz, qw) - yaw)) < 1e-6


def _ring(count=200, step=0.1):
    """Poses around a circle: node k at angle 2 pi k / count."""
    turn = 2 * np.pi / count
    poses = [np.zeros(3)]
    for _ in range(count):
        poses.append(se2.compose(poses[-1], [step, 0.0, turn]))
    return np.array(poses)


def test_optimizer_closes_a_drifted_ring_and_shrugs_off_a_false_closure():
    truth = _ring()
    rng = np.random.default_rng(3)
    graph = PoseGraph(cauchy_scale=3.0)
    drifted = [truth[0]]
    information = np.diag([0.01 ** -2, 0.01 ** -2, np.radians(0.5) ** -2])
    for k in range(1, len(truth)):
        # a bias (the odometry's scale and yaw errors) and noise, both within the edges' stated sigma
        step = (se2.between(truth[k - 1], truth[k]) + np.array([0.003, 0.0, np.radians(0.15)])
                + rng.normal(0, [0.005, 0.005, np.radians(0.25)]))
        drifted.append(se2.compose(drifted[-1], step))
    for pose in drifted:
        graph.add_node(pose)
    for k in range(1, len(truth)):
        graph.add_edge(k - 1, k, se2.between(drifted[k - 1], drifted[k]), information)
    closure = np.diag([0.02 ** -2, 0.02 ** -2, np.radians(1.0) ** -2])
    for k in (50, 100, 150, 200):
        graph.add_edge(0, k, se2.between(truth[0], truth[k]), closure, LOOP, robust=True)
    # a false closure: node 60 "seen" 3 m from where node 20 is
    false_edge = graph.add_edge(20, 60, [3.0, 0.0, 0.0], closure, LOOP, robust=True)
    before = np.hypot(*(np.array(drifted)[:, :2] - truth[:, :2]).T).max()
    report = graph.optimize()
    assert report.chi2_after < report.chi2_before
    switched_off = graph.disable_outliers(60.0)
    assert switched_off == [false_edge]
    graph.optimize()
    after = np.hypot(*(graph.poses[:, :2] - truth[:, :2]).T).max()
    assert before > 1.0 and after < 0.15


def test_optimizer_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    graph = PoseGraph()
    for pose in rng.normal(size=(2, 3)):
        graph.add_node(pose)
    graph.add_edge(0, 1, rng.normal(size=3), np.eye(3))
    error, jacobian_i, jacobian_j = graph._errors(graph.poses)
    numeric = np.zeros((3, 6))
    for k in range(6):
        moved = graph.poses.copy()
        moved.reshape(-1)[k] += 1e-7
        numeric[:, k] = (graph._errors(moved)[0] - error)[0] / 1e-7
    np.testing.assert_allclose(numeric, np.hstack([jacobian_i[0], jacobian_j[0]]), atol=1e-5)


def test_map_recording_shows_the_graph_and_its_closures_as_they_happen(tmp_path):
    """`map --rrd`: the nodes' path grows over the scan_time timeline, closures appear as segments
    between the nodes they join, and the map comes last; the recording verifies."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from rerun.chunk import RrdReader

    from duckiesim.cli import main

    rrd = tmp_path / "map.rrd"
    assert main(["map", "--world", "office", "--duration", "100", "--no-progress", "--out", str(tmp_path / "m"),
                 "--rrd", str(rrd)]) == 0
    rerun_cli = Path(sys.executable).parent / "rerun"
    command = [str(rerun_cli)] if rerun_cli.exists() else [shutil.which("rerun")]
    assert subprocess.run([*command, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    strips: dict[str, list] = {}
    node_times: list = []
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        batch = chunk.to_record_batch()
        if str(chunk.entity_path) == "/graph/nodes" and "scan_time" in batch.schema.names:
            node_times.extend(batch.column("scan_time").to_pylist())
        if "LineStrips2D:strips" in batch.schema.names:
            strips.setdefault(str(chunk.entity_path), []).extend(batch.column("LineStrips2D:strips").to_pylist())
        if str(chunk.entity_path) == "/graph/map":
            assert len(batch.column("Points2D:positions").to_pylist()[0]) > 100
    figures = json.loads((tmp_path / "m.json").read_text())
    graph = json.loads((tmp_path / "m.graph.json").read_text())
    assert len(node_times) == len(strips["/graph/nodes"]) and node_times == sorted(node_times)
    nodes = [len(row[0]) for row in strips["/graph/nodes"]]
    assert nodes == sorted(nodes) and nodes[-1] == figures["back_end"]["nodes"] and len(nodes) > 10
    closures = [len(row) for row in strips["/graph/closures"]]
    assert closures[0] == 0 and closures[-1] == figures["back_end"]["closures_accepted"] > 0
    # the last segments join the nodes the graph file says, at their optimized poses
    poses = np.array([node["pose"] for node in graph["nodes"]])
    loops = [edge for edge in graph["edges"] if edge["kind"] == LOOP and edge["enabled"]]
    np.testing.assert_allclose(np.array(strips["/graph/closures"][-1]),
                               [[poses[e["i"], :2], poses[e["j"], :2]] for e in loops], atol=1e-4)


def _room_scan(position, angles, half=(3.0, 2.0)):
    """Points (laser frame, yaw 0) of the walls of a rectangle centred at the origin seen from ``position``."""
    direction = np.column_stack([np.cos(angles), np.sin(angles)])
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.min(np.stack([np.where(direction[:, k] == 0, np.inf,
                                          (np.sign(direction[:, k]) * half[k] - position[k]) / direction[:, k])
                                 for k in range(2)]), axis=0)
    return direction * reach[:, None]


def test_graph_slam_takes_empty_scans_and_an_odometry_jump_in_its_stride():
    from duckiesim.graphslam import GraphSlam
    from duckiesim.mapping import BackEndConfig, FrontEndConfig

    angles = np.radians(np.arange(-90.0, 90.0, 1.0))
    slam = GraphSlam(np.zeros(3), np.zeros(3), FrontEndConfig(local_map_keyframes=40),
                     BackEndConfig(min_separation_nodes=5), np.radians(1.0))
    for k in range(300):
        x = -2.0 + 0.013 * (k % 150)  # back and forth along the room
        odometry = np.array([x + (1e5 if k >= 200 else 0.0), 0.0, 0.0])  # a glitch: 100 km in one step
        points = np.zeros((0, 2)) if k % 40 == 7 else _room_scan((x, 0.0), angles)
        if k % 40 == 9:
            points = np.full_like(points, np.nan)  # a scan with no valid beam
        slam.step(0.1 * k, odometry, points)
    slam.finish()
    poses = slam.scan_poses()
    assert poses.shape == (300, 3) and np.all(np.isfinite(poses))
    assert slam.front_end.failed_scans == 16  # the empty and the all-NaN scans, counted
    assert slam.figures()["nodes"] == len(slam.graph) == len(slam.graph_document()["nodes"])
    # the scans after the jump are placed 100 km on, where the odometry says (nothing to match there)
    assert poses[-1, 0] - poses[199, 0] > 9e4
