"""Registration alone on a shipped map: simulated scans at known poses, registered from a nearby
guess; its result is unbiased and its covariance honest (NEES of a 3-DoF Gaussian is 3)."""

import numpy as np
from duckiesim import se2
from duckiesim.config import RunConfig
from duckiesim.runner import prepare
from duckiesim.scan import scan_to_points
from duckiesim.sim import Simulation
from duckiesim.world import build_world


def test_registration_bias_and_nees_on_the_default_map(mybot):
    localizer = prepare(RunConfig(localizer="ekf-icp")).localizer
    world = build_world(mybot, "default")
    simulation = Simulation(world, mybot, np.random.default_rng(11))
    rng = np.random.default_rng(5)
    guess_cov = np.diag([0.02 ** 2, 0.02 ** 2, np.radians(1.0) ** 2])
    errors, nees = [], []
    wanted, max_draws = 200, 2000  # about 4 draws in 5 are kept (about 250 draws): far from the bound
    skipped = {"too close to an obstacle": 0, "registration failed": 0, "unconstrained": 0}
    for _ in range(max_draws):
        if len(errors) == wanted:
            break
        x, y = rng.uniform([-4.3, -3.3], [4.3, 3.3])
        pose = np.array([x, y, rng.uniform(-np.pi, np.pi)])
        if _too_close(world, pose):
            skipped["too close to an obstacle"] += 1
            continue
        simulation.teleport(pose)
        map_T_laser = se2.compose(pose, mybot.base_T_laser)
        ranges = simulation.lidar.scan(simulation.data, simulation.world_T_laser())
        guess = map_T_laser + rng.multivariate_normal(np.zeros(3), guess_cov)
        result = localizer.registration.register(scan_to_points(ranges, mybot.laser.angles), guess, guess_cov)
        if not result.success or result.num_unconstrained:
            skipped["registration failed" if not result.success else "unconstrained"] += 1
            continue
        error = result.map_T_laser - map_T_laser
        error[2] = se2.wrap_angle(error[2])
        errors.append(error)
        nees.append(error @ np.linalg.solve(result.covariance, error))
    assert len(errors) == wanted, (f"only {len(errors)} of {wanted} registrations usable in {max_draws} "
                                   f"random poses; skipped: {skipped}")
    errors = np.array(errors)
    bias = errors.mean(axis=0)
    assert np.all(np.abs(bias[:2]) <= 0.003), bias
    # 3 is exact; the shipped map's points now sit on the surfaces by its measured offset (bias ~0.3 mm),
    # while the covariance's map term is still sized by the points' spread about a 3 mm bias: conservative
    assert 1.0 <= np.mean(nees) <= 4.5, np.mean(nees)


def _too_close(world, pose, clearance=0.45):
    from duckiesim.maps import signed_distance
    from duckiesim.world import obstacle_shapes

    polygons, circles = obstacle_shapes(world.obstacles)
    return signed_distance(np.array([pose[:2]]), polygons, circles)[0] < clearance
