"""Worlds made from ROS maps, and bad maps given on the command line."""

import mujoco
import numpy as np
import pytest

from duckiesim import resources
from duckiesim.cli import main
from duckiesim.maps import OccupancyGrid, load_map, raycast_grid, save_map
from duckiesim.sim import Simulation
from duckiesim.world import build_world


def test_world_from_a_shipped_map_steps_and_scans_like_the_grid(mybot):
    path = resources.maps_dir() / "office.yaml"
    world = build_world(mybot, path)
    simulation = Simulation(world, mybot, np.random.default_rng(0))
    simulation.set_cmd_vel(0.2, 0.2)
    for _ in range(40):
        frame = simulation.advance_to_next_scan()
    assert not any(w.number for w in simulation.data.warning)
    grid = load_map(path)
    true = simulation.lidar.true_ranges(simulation.data, simulation.world_T_laser())
    true = np.where(true < 0, np.inf, true)
    expected = raycast_grid(grid, frame.map_T_laser, mybot.laser.angles, mybot.laser.range_max)
    assert np.array_equal(np.isinf(true), np.isinf(expected))
    finite = np.isfinite(true)
    assert finite.sum() > 600
    assert np.abs(true[finite] - expected[finite]).max() < grid.resolution


def _building(size=2000, resolution=0.05):
    """A synthetic building: outer walls, a grid of rooms with doors, some pillars."""
    occupancy = np.zeros((size, size), dtype=np.int8)
    occupancy[:4, :] = occupancy[-4:, :] = occupancy[:, :4] = occupancy[:, -4:] = 100
    for k in range(100, size - 100, 200):
        occupancy[k:k + 4, :] = 100
        occupancy[:, k:k + 4] = 100
        for door in range(150, size, 200):
            occupancy[k:k + 4, door:door + 20] = 0
            occupancy[door:door + 20, k:k + 4] = 0
    for r in range(50, size, 97):
        occupancy[r:r + 6, (r * 7) % size:(r * 7) % size + 6] = 100
    return OccupancyGrid(occupancy=occupancy, resolution=resolution, origin=(-50.0, -50.0, 0.0))


def test_a_2000_by_2000_map_stays_within_a_few_thousand_geoms(mybot, tmp_path):
    save_map(_building(), tmp_path / "building")
    world = build_world(mybot, tmp_path / "building.yaml")
    assert world.model.ngeom < 5000
    data = mujoco.MjData(world.model)
    mujoco.mj_step(world.model, data)
    assert not any(w.number for w in data.warning)


def _write_map(folder, name, yaml_text, image=b"P5\n3 2\n255\n" + bytes([0, 254, 254, 254, 254, 254])):
    (folder / f"{name}.pgm").write_bytes(image)
    (folder / f"{name}.yaml").write_text(yaml_text.format(image=f"{name}.pgm"))
    return folder / f"{name}.yaml"


GOOD = "image: {image}\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"


@pytest.mark.parametrize("name, yaml_text, image, message", [
    ("no_resolution", GOOD.replace("resolution: 0.05\n", ""), None, "resolution"),
    ("absent_image", GOOD.replace("{image}", "nowhere.pgm"), None, "nowhere.pgm"),
    ("truncated", GOOD, b"P5\n3 2\n255\n" + bytes([0, 254]), "truncated.pgm"),
    ("not_pgm", GOOD, b"hello, I am not an image", "not_pgm.pgm"),
    ("zero_resolution", GOOD.replace("0.05", "0"), None, "resolution"),
    ("two_origin", GOOD.replace("[0, 0, 0]", "[0, 0]"), None, "origin"),
    ("thresholds", GOOD.replace("0.196", "0.9"), None, "thresh"),
    ("empty", GOOD, b"P5\n3 2\n255\n" + bytes([254] * 6), "no occupied cell"),
    ("no_room", GOOD, None, "no free cell to start in"),
])
def test_bad_maps_exit_2_with_one_line_naming_the_file(tmp_path, capsys, name, yaml_text, image, message):
    path = _write_map(tmp_path, name, yaml_text, image) if image else _write_map(tmp_path, name, yaml_text)
    if name == "absent_image":
        (tmp_path / f"{name}.pgm").unlink()
    code = main(["run", "--no-progress", "--world", str(path), "--duration", "1", "--out", str(tmp_path / "out")])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2
    assert error.startswith("duckiesim: error: ") and message in error and name in error, error
    assert not (tmp_path / "out").exists()


def test_a_bad_localization_map_exits_2(tmp_path, capsys):
    path = _write_map(tmp_path, "broken", GOOD.replace("[0, 0, 0]", "[0, zero, 0]"))
    code = main(["run", "--no-progress", "--localizer", "ekf-icp", "--map", str(path), "--duration", "1"])
    assert code == 2 and "broken.yaml" in capsys.readouterr().err


def test_map_command_rejects_a_bad_resolution(tmp_path, capsys):
    assert main(["map", "--resolution", "0", "--out", str(tmp_path / "m"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "--resolution: mapping.resolution must be a positive number" in error[0]
    assert not list(tmp_path.iterdir())
