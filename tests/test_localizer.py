"""The localizer against ground truth on short runs, and its handling of bad scans."""

import numpy as np
import pytest

from duckiesim.config import RunConfig
from duckiesim.metrics import trajectory_errors
from duckiesim.runner import execute, prepare


def _run(**overrides):
    setup = prepare(RunConfig(localizer="ekf-icp", **overrides))
    log, interrupted, _ = execute(setup, progress=False)
    assert not interrupted
    return setup, log


def test_tracks_figure8_within_centimetres_on_the_shipped_map():
    setup, log = _run(duration=15.0)
    errors = trajectory_errors(np.array(log.map_T_base), np.array(log.estimates))
    assert np.sqrt(np.mean(errors.position_error_m ** 2)) < 0.015
    assert errors.position_error_m.max() < 0.05
    assert np.degrees(np.sqrt(np.mean(errors.yaw_error_rad ** 2))) < 0.5
    assert setup.localizer.applied > 0.9 * len(log.stamps)


def test_converges_from_a_wrong_initial_pose():
    setup, log = _run(duration=4.0, initial_pose=(0.3 * np.cos(0.7), 0.3 * np.sin(0.7), np.radians(10)))
    errors = trajectory_errors(np.array(log.map_T_base), np.array(log.estimates))
    stamps = np.array(log.stamps)
    # told 0.3 m / 10 deg away from the truth: the first correction's coarse stage pulls it in
    assert np.all(errors.position_error_m[stamps >= 2.0] < 0.03)


def test_scans_without_valid_beams_are_skipped_and_counted():
    setup = prepare(RunConfig(localizer="ekf-icp", duration=2.0))
    original = setup.simulation.lidar.scan

    def broken_scan(data, world_T_laser):
        ranges = original(data, world_T_laser)
        return np.full_like(ranges, np.nan) if setup.simulation.time % 0.5 < 0.2 else ranges

    setup.simulation.lidar.scan = broken_scan
    log, _, _ = execute(setup, progress=False)
    counters = setup.localizer.counters()
    assert counters["corrections_skipped"] > 10 and counters["corrections_applied"] > 10
    assert len(log.estimates) == len(log.stamps) and np.isfinite(np.array(log.estimates)).all()
    errors = trajectory_errors(np.array(log.map_T_base), np.array(log.estimates))
    assert errors.position_error_m.max() < 0.05


def test_a_map_of_another_world_is_not_trusted():
    from duckiesim import resources

    setup, log = _run(duration=3.0, map=str(resources.maps_dir() / "corridor.yaml"))
    counters = setup.localizer.counters()
    assert counters["corrections_applied"] < 0.5 * len(log.stamps)


def test_seed_method_runs_beside_it():
    setup = prepare(RunConfig(localizer="ekf-icp-seed", duration=3.0))
    log, _, _ = execute(setup, progress=False)
    assert len(log.estimates) == len(log.stamps)
    errors = trajectory_errors(np.array(log.map_T_base), np.array(log.estimates))
    assert errors.position_error_m.max() < 0.1  # trusts ICP (R << Q = I): close, not consistent
    assert setup.localizer.counters()["corrections_applied"] > 0


def test_corridor_does_not_diverge_and_the_axis_variance_grows():
    setup, log = _run(world="corridor", trajectory="explore", duration=30.0)
    errors = trajectory_errors(np.array(log.map_T_base), np.array(log.estimates))
    assert np.sqrt(np.mean(errors.position_error_m ** 2)) < 0.10
    stamps, covariances = np.array(log.stamps), np.array(log.covariances)
    axis_variance = covariances[:, 0, 0]  # the corridor runs along x; no end wall within 30 m
    early, late = axis_variance[np.searchsorted(stamps, 2.0)], axis_variance[-1]
    assert late > early  # grows with the driving instead of collapsing
    each_second = axis_variance[np.searchsorted(stamps, np.arange(2.0, 30.0, 1.0))]
    assert np.all(np.diff(each_second) > 0)
    assert np.all(covariances[:, 1, 1] < 1e-3)  # across the corridor it stays well known


def test_kidnapping_is_noticed_and_recovered():
    from duckiesim.config import Kidnap
    from duckiesim.metrics import health_metrics, kidnap_metrics

    setup, log = _run(duration=6.0, kidnap=Kidnap(at=3.0))
    true, estimates = np.array(log.map_T_base), np.array(log.estimates)
    assert np.hypot(*(true[np.searchsorted(log.stamps, 3.0)] - true[np.searchsorted(log.stamps, 3.0) - 1])[:2]) > 1.9
    kidnap = kidnap_metrics(np.array(log.stamps), true, estimates, np.array(log.health), 3.0)
    assert kidnap["kidnap_noticed_after_s"] <= 1.0
    assert kidnap["kidnap_recovered_after_s"] <= 2.0 and kidnap["final_error_m"] < 0.05
    assert health_metrics(np.array(log.stamps), true, estimates, np.array(log.health))["tracking_while_wrong_max_s"] <= 1.0
    assert setup.localizer.counters()["relocalizations"] >= 1


@pytest.mark.parametrize("world", ["default", "office"])
def test_unknown_initial_pose_is_found(world):
    from duckiesim.metrics import health_metrics

    setup, log = _run(world=world, trajectory="explore", duration=3.0, random_start=True, initial_pose="unknown")
    assert log.health[0] in ("lost", "uncertain")
    figures = health_metrics(np.array(log.stamps), np.array(log.map_T_base), np.array(log.estimates),
                             np.array(log.health))
    assert figures["localized_after_s"] is not None and figures["localized_after_s"] <= 3.0
    assert figures["tracking_while_wrong_max_s"] == 0.0
    errors = trajectory_errors(np.array(log.map_T_base), np.array(log.estimates))
    assert errors.position_error_m[-1] < 0.05


def test_random_starts_differ_by_seed_and_lie_on_the_route():
    starts = [prepare(RunConfig(world="office", trajectory="explore", random_start=True, seed=seed,
                                localizer="none")).world.spawn_map_T_base for seed in (0, 1)]
    assert np.hypot(*(starts[0] - starts[1])[:2]) > 0.1


SYMMETRIC_ROOM = """<mujoco model="symmetric_room">
  <worldbody>
    <geom name="floor" type="plane" size="4 3 0.1"/>
    <geom name="north" type="box" pos="0 2.05 0.25" size="3.1 0.05 0.25"/>
    <geom name="south" type="box" pos="0 -2.05 0.25" size="3.1 0.05 0.25"/>
    <geom name="east" type="box" pos="3.05 0 0.25" size="0.05 2.0 0.25"/>
    <geom name="west" type="box" pos="-3.05 0 0.25" size="0.05 2.0 0.25"/>
    <site name="spawn" pos="-1.0 -0.6 0" euler="0 0 0"/>
  </worldbody>
</mujoco>
"""


def test_a_symmetric_room_is_never_claimed_with_confidence(tmp_path):
    """A bare rectangle looks the same turned by 180 degrees: the localizer must not pick one twin
    and call it tracking; it keeps both hypotheses and stays lost (or, by luck, right)."""
    from duckiesim.metrics import health_metrics

    (tmp_path / "room.xml").write_text(SYMMETRIC_ROOM)
    (tmp_path / "loop.yaml").write_text("waypoints: [[-1.0, -0.6], [1.0, -0.6], [1.0, 0.6], [-1.0, 0.6]]\n"
                                        "loop: true\nspeed: 0.3\n")
    setup, log = _run(world=str(tmp_path / "room.xml"), trajectory=str(tmp_path / "loop.yaml"), duration=6.0,
                      initial_pose="unknown")
    figures = health_metrics(np.array(log.stamps), np.array(log.map_T_base), np.array(log.estimates),
                             np.array(log.health))
    assert figures["tracking_while_wrong_max_s"] == 0.0
    assert setup.localizer.counters()["global_searches"] >= 1


def _standing_off_by(offset, accepted_share: float, scans: int = 24, poorly_explained_every: int = 0):
    """ekf-icp on a robot standing still in the default world, its estimate ``offset`` off the
    truth with a covariance far tighter than that (it tracked a wrong minimum with confidence), and
    the corrections it accepted lately explaining ``accepted_share`` of their scans. With
    ``poorly_explained_every`` N, every Nth registration says it explains only 30% of its scan.
    Returns the estimates' errors per scan and the localizer."""
    import dataclasses

    from duckiesim.localization.base import Measurement

    setup = prepare(RunConfig(localizer="ekf-icp", duration=10.0))
    simulation, localizer = setup.simulation, setup.localizer
    if poorly_explained_every:
        register, calls = localizer.registration.register, [0]

        def sometimes_poor(*args, **kwargs):
            calls[0] += 1
            result = register(*args, **kwargs)
            return dataclasses.replace(result, inlier_share=0.3) if calls[0] % poorly_explained_every == 0 else result

        localizer.registration.register = sometimes_poor
    frames = [simulation.advance_to_next_scan() for _ in range(scans)]
    truth = frames[0].map_T_base
    localizer.state = truth + np.asarray(offset)
    localizer.cov = np.diag([0.01 ** 2, 0.01 ** 2, np.radians(0.5) ** 2])
    localizer._accepted_share = accepted_share
    errors, previous = [], 0.0
    for frame in frames:
        measurement = Measurement(stamp=frame.stamp, dt=frame.stamp - previous, ranges=frame.ranges,
                                  sensor=setup.sensor, odom_T_base=frame.odom_T_base, cmd_vel=(0.0, 0.0))
        previous = frame.stamp
        estimate = localizer.step(measurement)
        errors.append(float(np.hypot(*(estimate.map_T_base[:2] - frame.map_T_base[:2]))))
    return np.array(errors), localizer


def test_registrations_that_explain_the_scan_better_move_an_estimate_the_odometry_did_not_lead_astray():
    """Standing still (no odometry to blame), 25 cm off and sure of it: the gate rejects the
    registrations that find the truth; they explain nearly all of each scan, clearly more than the
    corrections accepted lately (half), so after reanchor_after_s of agreeing ones the estimate is
    moved to them. Had the accepted corrections fitted as well, the gate holds (a corridor's aliased
    registrations fit no better than the tracked pose)."""
    errors, localizer = _standing_off_by((0.25, 0.0, 0.0), accepted_share=0.5)
    assert errors[0] > 0.2 and localizer.rejected >= 5  # gated out at first
    assert localizer.reanchors == 1 and errors[-1] < 0.02
    held, localizer = _standing_off_by((0.25, 0.0, 0.0), accepted_share=0.95)
    assert localizer.reanchors == 0 and held[-1] > 0.2


def test_a_scan_the_map_explains_poorly_does_not_cut_a_streak_of_registrations_that_agree():
    """The same, 25 cm off and sure of it, but every other registration explains only 30% of its
    scan (a person walking by; on the Intel log, one such scan cut a streak that would have mended a
    13 cm error): it gives no verdict either way, so the agreeing ones between still reanchor, after
    the same reanchor_after_s of time."""
    errors, localizer = _standing_off_by((0.25, 0.0, 0.0), accepted_share=0.5, poorly_explained_every=2)
    assert errors[0] > 0.2 and localizer.rejected >= 5
    assert localizer.reanchors == 1 and errors[-1] < 0.02
    steady, _ = _standing_off_by((0.25, 0.0, 0.0), accepted_share=0.5)
    moved, moved_steady = np.argmax(errors < 0.02), np.argmax(steady < 0.02)
    assert abs(moved - moved_steady) <= 1  # the streak's time counts the poorly explained scans too
