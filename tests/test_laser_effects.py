"""A real laser's effects against ground truth: the sweep and the latency against hand-computed
ranges in a box room at each beam's own instant, the effects' statistics against their
parameters, glass, profiles, determinism, and the deskew that undoes the sweep."""

import dataclasses
import math

import numpy as np
import pytest

from duckiesim import laser_effects as le
from duckiesim.config import RunConfig
from duckiesim.errors import ConfigError
from duckiesim.localization.deskew import body_motion_at, deskew
from duckiesim.runner import execute, prepare
from duckiesim.sim import Simulation
from duckiesim.world import build_world
from tests.test_lidar import BOX_ROOM, START, hand_ranges

ROOM_SIZE = 5.0


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    path = tmp_path_factory.mktemp("worlds") / "box_room.xml"
    path.write_text(BOX_ROOM)
    return path


def noise_free(robot):
    return dataclasses.replace(robot, laser=dataclasses.replace(robot.laser, noise_stddev=0.0, range_resolution=0.0))


def driven(room, robot, effects, v, w, seconds=2.0, seed=0):
    """A simulation in the box room driven at (v, w) for ``seconds`` (servos settled), and the frames."""
    simulation = Simulation(build_world(robot, room, start=START), robot, np.random.default_rng(seed),
                            laser_effects=effects)
    simulation.set_cmd_vel(v, w)
    frames = [simulation.advance_to_next_scan() for _ in range(int(round(seconds / robot.laser.period)))]
    return simulation, frames


def base_pose_at(previous, current, fraction):
    """The base between two stamps at a fraction of the way (constant twist: SE(2)'s exp)."""
    from duckiesim import se2

    motion = se2.between(previous, current)
    theta = motion[2]
    if abs(theta) > 1e-9:  # the twist whose exp over one period is the motion (SE(2)'s log)
        half = theta / 2
        scale = half / math.tan(half)
        vx, vy = scale * motion[0] + half * motion[1], -half * motion[0] + scale * motion[1]
    else:
        vx, vy = motion[0], motion[1]
    step = body_motion_at(np.array([vx, vy, theta]), np.array([fraction]))[0]
    return se2.compose(previous, step)


def expected_swept(frames, times, period, angles):
    """Hand-computed ranges of the last frame's beams, each from the base pose at its own instant
    (times relative to the last stamp, within the last two periods)."""
    ranges = np.empty(len(angles))
    for index, (time, angle) in enumerate(zip(times, angles)):
        back = -time / period  # periods before the last stamp
        later = len(frames) - 1 - int(math.floor(back))
        fraction = 1.0 - (back - math.floor(back))
        pose = base_pose_at(frames[later - 1].map_T_base, frames[later].map_T_base, fraction)
        ranges[index] = hand_ranges(pose, np.array([angle]))[0]
    return ranges


@pytest.mark.parametrize("v, w", [(0.0, 2.0), (0.8, 1.0)])
def test_a_swept_scan_has_each_beam_at_its_own_instant(room, mybot, v, w):
    robot = noise_free(mybot)
    effects = le.LaserEffects(sweep=True)
    simulation, frames = driven(room, robot, effects, v, w)
    times = le.beam_times(robot.laser.samples, robot.laser.angle_increment, robot.laser.period, effects)
    assert times[-1] == 0.0 and times[0] == pytest.approx(-robot.laser.period / 2, rel=0.01)  # 180 of 360 deg
    expected = expected_swept(frames, times, robot.laser.period, robot.laser.angles)
    ranges = frames[-1].ranges.astype(float)
    edge = np.abs(np.gradient(expected)) > 0.02  # corners: a beam's neighbour is on another wall
    error = np.abs(ranges - expected)[~edge]
    assert np.median(error) < 3e-4 and np.percentile(error, 99) < 2e-3
    instant = hand_ranges(frames[-1].map_T_base, robot.laser.angles)
    assert np.percentile(np.abs(instant - expected)[~edge], 90) > 0.01  # the sweep is a real distortion


def test_latency_of_one_period_gives_the_previous_instants_scan(room, mybot):
    robot = noise_free(mybot)
    simulation = Simulation(build_world(robot, room, start=START), robot, np.random.default_rng(0),
                            laser_effects=le.LaserEffects(latency_s=robot.laser.period))
    simulation.set_cmd_vel(0.3, 1.5)
    for _ in range(20):
        simulation.advance_to_next_scan()
    before = simulation.lidar.true_ranges(simulation.data, simulation.world_T_laser()).copy()
    frame = simulation.advance_to_next_scan()
    np.testing.assert_allclose(frame.ranges, before, atol=1e-5)  # float32
    assert np.abs(frame.ranges - hand_ranges(frame.map_T_base, robot.laser.angles)).max() > 0.02


def test_the_same_seed_gives_the_same_scans(room, mybot):
    effects = le.PROFILES["realistic"].effects
    one = [f.ranges for f in driven(room, mybot, effects, 0.5, 1.0, seconds=1.0, seed=4)[1]]
    two = [f.ranges for f in driven(room, mybot, effects, 0.5, 1.0, seconds=1.0, seed=4)[1]]
    three = [f.ranges for f in driven(room, mybot, effects, 0.5, 1.0, seconds=1.0, seed=5)[1]]
    assert all(np.array_equal(a, b) for a, b in zip(one, two))
    assert not all(np.array_equal(a, b) for a, b in zip(one, three))


# -- the effects' statistics, on hand-made hits ------------------------------------------------------

def statistics(effects, true, cos, geomid=None, surfaces=None, noise_stddev=0.01, scans=200, seed=0):
    rng = np.random.default_rng(seed)
    draws = le.BeamDraws(rng, len(true))
    surfaces = surfaces or le.SurfaceTable.of(["wall"], effects)
    geomid = np.zeros(len(true), dtype=np.int32) if geomid is None else geomid
    return np.array([le.returns(true.copy(), cos, geomid, surfaces, effects, noise_stddev, 0.0, draws.next())
                     for _ in range(scans)])


def test_range_noise_grows_with_range_and_incidence():
    true = np.repeat([1.0, 8.0], 500)
    cos = np.ones(1000)
    effects = le.LaserEffects(range_noise_per_m=0.002)
    ranges = statistics(effects, true, cos)
    near, far = (ranges[:, :500] - 1.0).std(), (ranges[:, 500:] - 8.0).std()
    assert near == pytest.approx(0.01 + 0.002, rel=0.03)
    assert far == pytest.approx(0.01 + 0.016, rel=0.03)
    slanted = statistics(le.LaserEffects(incidence_noise=0.5), np.full(1000, 2.0), np.full(1000, 0.5))
    assert (slanted - 2.0).std() == pytest.approx(0.01 * (1 + 0.5 * (2 - 1)), rel=0.03)


def test_returns_fade_with_incidence_and_with_range_by_reflectivity():
    effects = le.LaserEffects(dropout_incidence_deg=60.0)
    cos = np.repeat([math.cos(math.radians(40)), 0.25], 500)  # 40 deg: kept; cos 0.25 of cos 60 = 0.5: half
    lost = np.isnan(statistics(effects, np.full(1000, 2.0), cos))
    assert lost[:, :500].mean() == 0.0
    assert lost[:, 500:].mean() == pytest.approx(0.5, abs=0.02)
    effects = le.LaserEffects(detection_range_10pct_m=10.0, default_reflectivity=0.4)  # reach 20 m head on
    true = np.repeat([18.0, 22.0], 500)
    lost = np.isnan(statistics(effects, true, np.ones(1000)))
    assert lost[:, :500].mean() == 0.0 and lost[:, 500:].mean() == 1.0


def test_a_dark_surface_drops_returns_at_its_rate():
    effects = le.LaserEffects(materials=(le.Material("black*", reflectivity=0.05, dropout=0.3),))
    surfaces = le.SurfaceTable.of(["wall", "black_sofa"], effects)
    geomid = np.repeat(np.array([0, 1], dtype=np.int32), 500)
    lost = np.isnan(statistics(effects, np.full(1000, 2.0), np.ones(1000), geomid, surfaces))
    assert lost[:, :500].mean() == 0.0
    assert lost[:, 500:].mean() == pytest.approx(0.3, abs=0.02)


def test_short_returns_and_mixed_pixels():
    effects = le.LaserEffects(short_return_probability=0.01)
    ranges = statistics(effects, np.full(1000, 5.0), np.ones(1000), noise_stddev=0.0)
    short = ranges < 4.9
    assert short.mean() == pytest.approx(0.01, rel=0.1)
    assert ranges[short].min() >= 0.0 and ranges[short].max() < 5.0
    # an edge: beams 0-9 on a wall at 2 m, 10-19 on one at 4 m; every edge beam mixes
    effects = le.LaserEffects(mixed_pixel_probability=1.0, mixed_pixel_edge_m=0.5)
    true = np.repeat([2.0, 4.0], 10)
    ranges = statistics(effects, true, np.ones(20), noise_stddev=0.0, scans=50)
    mixed = ranges[:, 9]
    assert np.all((mixed > 2.0) & (mixed < 4.0)) and mixed.std() > 0.3  # anywhere between
    np.testing.assert_array_equal(ranges[:, [8, 10, 11]], np.tile([2.0, 4.0, 4.0], (50, 1)))


def test_no_return_as_range_max_is_ignored_by_ekf_icp(mybot):
    config = RunConfig(duration=4.0, sensor_profile="realistic", laser_effects={"no_return": "max"},
                       world="corridor", trajectory="square")
    setup = prepare(config)
    frame = setup.simulation.advance_to_next_scan()
    assert np.any(frame.ranges == np.float32(mybot.laser.range_max))
    points = setup.localizer._scan_points(frame.ranges)
    assert len(points) == np.count_nonzero(np.isfinite(frame.ranges) & (frame.ranges < mybot.laser.range_max))


def test_glass_passes_the_beam_except_near_normal_incidence(tmp_path, mybot):
    pane = BOX_ROOM.replace("</worldbody>", '<geom name="glass_pane" type="box" pos="1.2 0 0.25" '
                                             'size="0.01 1.5 0.25"/></worldbody>')
    path = tmp_path / "glass_room.xml"
    path.write_text(pane)
    robot = noise_free(mybot)
    effects = le.LaserEffects(materials=(le.Material("glass*", reflectivity=1.0, transparent=True),))
    simulation = Simulation(build_world(robot, path, start=START), robot, np.random.default_rng(0),
                            laser_effects=effects)
    frame = simulation.advance_to_next_scan()
    ranges = frame.ranges.astype(float)
    behind = hand_ranges(frame.map_T_base, robot.laser.angles)  # the room without the pane
    x, y, yaw = frame.map_T_base
    lx = x + 0.15 * math.cos(yaw)
    towards = np.cos(yaw + robot.laser.angles)
    with np.errstate(divide="ignore"):
        pane_range = np.where(towards > 0, (1.19 - lx) / towards, np.inf)
    crosses = pane_range < behind
    incidence = np.degrees(np.arccos(np.clip(np.abs(towards), 0, 1)))
    passing = crosses & (incidence > le.SPECULAR_DEG + 1)
    reflecting = crosses & (incidence < le.SPECULAR_DEG - 1)
    assert passing.sum() > 100 and reflecting.sum() > 20
    np.testing.assert_allclose(ranges[passing], behind[passing], atol=5e-4)  # (the robot settles: sub-mm)
    np.testing.assert_allclose(ranges[reflecting], pane_range[reflecting], atol=5e-4)  # reflectivity 1


# -- profiles and configuration -----------------------------------------------------------------------

@pytest.mark.parametrize("name, beams, rate", [("sick-lms", 181, 75.0), ("hokuyo-utm30lx", 1081, 40.0),
                                               ("low-cost-360", 360, 5.0), ("realistic", 720, 40.0),
                                               ("sick-lms-intel", 181, 75.0)])
def test_a_profile_sets_the_fan_and_rate_and_localizes(name, beams, rate):
    setup = prepare(RunConfig(duration=6.0, sensor_profile=name, trajectory="figure8"))
    assert setup.sensor.beams == beams and setup.robot.laser.update_rate == rate
    assert setup.simulation.steps_per_scan * setup.simulation.timestep == pytest.approx(1 / rate)
    assert setup.sensor.beam_times is not None and setup.sensor.beam_times[0] < 0  # declared: it sweeps
    log, _, _ = execute(setup, progress=False)
    truth, estimate = np.array(log.map_T_base), np.array(log.estimates)
    error = np.linalg.norm(truth[:, :2] - estimate[:, :2], axis=1)
    assert np.sqrt(np.mean(error ** 2)) < 0.03


def test_bad_effects_are_refused_with_the_key():
    with pytest.raises(ConfigError, match="laser_effects: unknown key 'sweeep'"):
        RunConfig(laser_effects={"sweeep": True})
    with pytest.raises(ConfigError, match="latency_s must be a number in"):
        RunConfig(laser_effects={"latency_s": -0.01})
    with pytest.raises(ConfigError, match="sensor_profile must be one of"):
        RunConfig(sensor_profile="velodyne")
    with pytest.raises(ConfigError, match="reflectivity"):
        RunConfig(laser_effects={"materials": [{"geoms": "glass*", "reflectivity": 0}]})
    with pytest.raises(ConfigError, match="no_return"):
        RunConfig(laser_effects={"no_return": "nan"})


def test_the_ideal_profile_is_the_laser_as_before(mybot):
    setup = prepare(RunConfig(duration=1.0))
    assert not setup.simulation.lidar.scheduled and setup.sensor.beam_times is None
    assert setup.robot.laser == mybot.laser


# -- deskew ---------------------------------------------------------------------------------------------

def test_deskew_brings_every_beam_to_the_stamps_laser_frame():
    """Points of a fixed world point cloud seen by a laser moving at a known twist, each at its own
    instant: deskewed, they are the points as the laser sees them at the stamp."""
    from duckiesim import se2

    rng = np.random.default_rng(0)
    base_T_laser = np.array([0.15, 0.02, 0.1])
    twist = np.array([0.9, 0.05, 1.7])
    times = np.linspace(-0.0125, 0.0, 300)
    world = rng.uniform(-5, 5, (300, 2))  # in the laser frame at the stamp
    seen = np.empty_like(world)
    for index, time in enumerate(times):
        base_then = body_motion_at(twist, np.array([time]))[0]
        laser_then = se2.compose(se2.compose(se2.inverse(base_T_laser), base_then), base_T_laser)
        seen[index] = se2.transform_points(se2.inverse(laser_then), world[index:index + 1])[0]
    np.testing.assert_allclose(deskew(seen, times, twist, base_T_laser), world, atol=1e-9)
    assert np.abs(seen - world).max() > 0.01
    np.testing.assert_array_equal(deskew(seen, np.zeros(300), twist, base_T_laser), seen)


def fast_run(deskewed: bool) -> dict:
    from duckiesim.config import override

    config = override(RunConfig(duration=15.0, trajectory="fast", laser_effects={"sweep": True}),
                      {"localization": {"deskew": deskewed}})
    setup = prepare(config)
    log, _, _ = execute(setup, progress=False)
    truth, estimate = np.array(log.map_T_base), np.array(log.estimates)
    error = np.linalg.norm(truth[:, :2] - estimate[:, :2], axis=1)
    speed = np.linalg.norm(np.diff(truth[:, :2], axis=0), axis=1).max() / setup.robot.laser.period
    return {"ate": float(np.sqrt(np.mean(error ** 2))), "speed": speed}


def test_deskew_removes_the_sweeps_bias_at_1_m_per_s():
    with_deskew, without = fast_run(True), fast_run(False)
    assert with_deskew["speed"] > 0.9
    assert with_deskew["ate"] < 0.01
    assert without["ate"] > 1.5 * with_deskew["ate"]


@pytest.mark.parametrize("effects", [le.PROFILES["realistic"].effects,
                                     le.LaserEffects(sweep=True, no_return="max", short_return_probability=0.05,
                                                     mixed_pixel_probability=0.5, detection_range_10pct_m=3.0,
                                                     materials=(le.Material("box*", reflectivity=0.05, dropout=0.3),))])
def test_the_compiled_scan_is_the_numpy_one(mybot, monkeypatch, effects):
    """laser_kernel's one pass over the beams gives the scans laser_effects.returns gives (the same
    draws, every effect), in the default world with the robot driving and turning."""
    from duckiesim import laser_kernel, lidar

    if not laser_kernel.AVAILABLE:
        pytest.skip("numba is not installed: the numpy path is the only one")
    scans = {}
    for compiled in (True, False):
        monkeypatch.setattr(lidar, "USE_KERNEL", compiled)
        simulation = Simulation(build_world(mybot, "default"), mybot, np.random.default_rng(9), laser_effects=effects)
        assert simulation.lidar._schedule.compiled is compiled
        simulation.set_cmd_vel(0.6, 1.2)
        scans[compiled] = np.array([simulation.advance_to_next_scan().ranges for _ in range(60)])
    one, other = scans[True], scans[False]
    np.testing.assert_array_equal(np.isfinite(one), np.isfinite(other))
    np.testing.assert_array_equal(one[~np.isfinite(one)], other[~np.isfinite(other)])
    np.testing.assert_allclose(one[np.isfinite(one)], other[np.isfinite(other)], atol=1e-6)


@pytest.mark.parametrize("resolution", [0.0, 0.01])
def test_the_compiled_ideal_scan_is_the_numpy_one(mybot, monkeypatch, resolution):
    """The ideal laser's compiled pass (noise, quantization, no return, too near) gives the numpy
    path's scans float for float, in the default world with the robot driving and turning."""
    import dataclasses

    from duckiesim import laser_kernel, lidar

    if not laser_kernel.AVAILABLE:
        pytest.skip("numba is not installed: the numpy path is the only one")
    # limits some beams fall outside of on either side (the nearest wall is 2.9 m from the spawn)
    laser = dataclasses.replace(mybot.laser, range_resolution=resolution, range_min=3.2, range_max=5.0)
    robot = dataclasses.replace(mybot, laser=laser)
    scans = {}
    for compiled in (True, False):
        monkeypatch.setattr(lidar, "USE_KERNEL", compiled)
        simulation = Simulation(build_world(robot, "default"), robot, np.random.default_rng(4))
        simulation.set_cmd_vel(0.5, 0.8)
        scans[compiled] = np.array([simulation.advance_to_next_scan().ranges for _ in range(40)])
    np.testing.assert_array_equal(scans[True], scans[False])
    assert np.isposinf(scans[True]).any() and np.isneginf(scans[True]).any()
    if resolution:
        finite = scans[True][np.isfinite(scans[True])]
        np.testing.assert_allclose(finite / resolution, np.rint(finite / resolution), atol=1e-4)


def test_the_compiled_detection_ramp_is_the_formula_at_its_top():
    """Returns just inside and just beyond the distance where detection starts to fade (the compiled
    pass skips the square root below it): lost exactly where laser_effects' formula says, with a
    draw that loses any return seen with a probability under 1."""
    from duckiesim import laser_kernel

    if not laser_kernel.AVAILABLE:
        pytest.skip("numba is not installed: the numpy path is the only one")
    rng = np.random.default_rng(3)
    beams, detection_range = 4000, 7.0
    reflectivity = np.array([0.02, 0.1, 0.35, 1.0, 0.1])  # the last: geom -1's default surface
    geomid = rng.integers(-1, 4, beams).astype(np.int32)
    incidence = rng.uniform(0.0, 1.4, beams)
    vec = np.column_stack([np.ones(beams), np.zeros(beams), np.zeros(beams)])
    normal = np.column_stack([-np.cos(incidence), np.sin(incidence), np.zeros(beams)])
    cos = np.maximum(np.cos(incidence), 1e-3)
    ramp_top = (np.sqrt(reflectivity[geomid] * cos / le.REFERENCE_REFLECTIVITY) * detection_range
                * (1.0 - le.DETECTION_SOFTNESS))
    dist = ramp_top * (1.0 + rng.choice([-1, 1], beams) * 10.0 ** rng.uniform(-15, -3, beams))
    lose = np.full(beams, np.nextafter(1.0, 0.0))
    noise, odd = np.zeros(beams), np.full(beams, 0.5)
    setting = laser_kernel.settings(
        noise_stddev=0.0, noise_mean=0.0, range_noise_per_m=0.0, incidence_noise=0.0, fade_cos=0.0,
        detection_range=detection_range, softness=le.DETECTION_SOFTNESS, reference_reflectivity=le.REFERENCE_REFLECTIVITY,
        short_share=0.0, mixed_share=0.0, mixed_edge=0.3, resolution=0.0, range_min=0.0, range_max=100.0,
        no_return=np.inf, swept=False, use_dropout=False)
    out = np.empty(beams, dtype=np.float32)
    laser_kernel.scan(dist, geomid, normal, vec, np.zeros(beams), np.zeros(3), reflectivity, np.zeros(5), setting,
                      noise, lose, odd, np.empty((2, beams)), np.empty(beams, dtype=bool), out)
    effects = le.LaserEffects(detection_range_10pct_m=detection_range)
    surfaces = le.SurfaceTable.of(["a", "b", "c", "d"], effects)
    surfaces.reflectivity[:] = reflectivity
    expected = le.returns(dist, cos, geomid, surfaces, effects, 0.0, 0.0, (noise, lose, odd))
    lost = np.isnan(expected)
    assert 0.2 < lost.mean() < 0.8  # both sides of the ramp's top are tried
    np.testing.assert_array_equal(np.isposinf(out), lost)
    np.testing.assert_allclose(out[~lost], dist[~lost].astype(np.float32))
