"""The single-filter fast paths of ekf.py (written out for the 3x3 case that runs once a scan)
give what the batched, broadcasting paths give."""

import numpy as np
import pytest

from duckiesim import se2
from duckiesim.localization import ekf
from duckiesim.localization.settings import MotionNoise


def _spd(rng, low, high):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return (q * np.exp(rng.uniform(np.log(low), np.log(high), 3))) @ q.T


@pytest.mark.parametrize("seed", range(20))
def test_one_prediction_equals_the_batched_one(seed):
    rng = np.random.default_rng(seed)
    noise = MotionNoise(**{name: float(rng.uniform(0.0, 0.05)) for name in vars(MotionNoise())})
    state = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
    cov = _spd(rng, 1e-8, 1e-1)
    previous = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
    current = se2.compose(previous, [rng.normal(0, 0.05), rng.normal(0, 0.01), rng.normal(0, 0.1)])
    dt = float(rng.uniform(0.0, 0.1))
    one_state, one_cov = ekf.predict_from_odometry(state, cov, previous, current, noise, dt=dt)
    batch_state, batch_cov = ekf.predict_from_odometry(state[None], cov[None], previous, current, noise, dt=dt)
    np.testing.assert_allclose(one_state, batch_state[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(one_cov, batch_cov[0], rtol=1e-12, atol=1e-18)
    assert np.array_equal(one_cov, one_cov.T)


def test_between_in_floats_is_se2_between():
    rng = np.random.default_rng(3)
    for _ in range(100):
        a = np.array([*rng.uniform(-9, 9, 2), rng.uniform(-np.pi, np.pi)])
        b = np.array([*rng.uniform(-9, 9, 2), rng.uniform(-np.pi, np.pi)])
        np.testing.assert_allclose(ekf.between(a, b), se2.between(a, b), atol=1e-12)


@pytest.mark.parametrize("rank", [3, 2, 1, 0])
@pytest.mark.parametrize("seed", range(10))
def test_one_update_equals_the_batched_one(rank, seed):
    rng = np.random.default_rng(100 + seed)
    state = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
    cov = _spd(rng, 1e-6, 1e-1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    information = (q[:, :rank] * np.exp(rng.uniform(np.log(1e2), np.log(1e7), rank))) @ q[:, :rank].T
    z = state + rng.normal(0, 0.02, 3)
    for gate in (0.999, None):
        one = ekf.update_pose(state, cov, z, information=information, gate_probability=gate)
        batch = ekf.update_pose(state[None], cov[None], z[None], information=information[None], gate_probability=gate)
        assert one.accepted == bool(batch.accepted[0]) and one.dof == int(batch.dof[0]) == rank
        assert one.gate_threshold == pytest.approx(float(batch.gate_threshold[0]))
        assert one.mahalanobis_sq == pytest.approx(float(batch.mahalanobis_sq[0]), rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(one.state, batch.state[0], atol=1e-12)
        np.testing.assert_allclose(one.cov, batch.cov[0], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(one.innovation, batch.innovation[0], atol=1e-15)
        given = ekf.update_pose(state, cov, z, information=information, gate_probability=gate,
                                information_rank=ekf.rank_of_eigenvalues(np.linalg.eigvalsh(information)))
        assert given.dof == rank and np.array_equal(given.state, one.state) and np.array_equal(given.cov, one.cov)


def test_rank_of_eigenvalues_is_matrix_rank():
    rng = np.random.default_rng(5)
    for _ in range(200):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        values = rng.choice([0.0, 1e-20, 1e-3, 1.0, 1e6], 3)
        matrix = (q * values) @ q.T
        assert ekf.rank_of_eigenvalues(np.linalg.eigvalsh(matrix)) == np.linalg.matrix_rank(matrix, hermitian=True)


def test_a_rejected_update_leaves_the_prior():
    state, cov = np.zeros(3), np.eye(3) * 1e-4
    result = ekf.update_pose(state, cov, np.array([1.0, 0.0, 0.0]), information=np.eye(3) * 1e6)
    assert not result.accepted
    assert np.array_equal(result.state, state) and np.array_equal(result.cov, cov)
    assert result.state is not state and result.cov is not cov


@pytest.mark.parametrize("seed", range(10))
def test_a_fully_measured_update_floors_to_the_measurement_covariance(seed):
    """What ekf-icp's fast path relies on: after an update with a full-rank information L, the floor
    (no posterior more certain than one scan) gives L^-1, so only the gate and the mean are needed."""
    from duckiesim.localization.ekf_icp import _directions, _floor_covariance

    rng = np.random.default_rng(200 + seed)
    state = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
    cov = _spd(rng, 1e-7, 10.0)
    information = _spd(rng, 1e2, 1e8)
    z = state + rng.normal(0, 1e-3, 3)
    full = ekf.update_pose(state, cov, z, information=information, gate_probability=None)
    mean_only = ekf.gated_mean_update(state, cov, z, information, gate_probability=None)
    assert mean_only.cov is None and mean_only.accepted and mean_only.dof == 3
    np.testing.assert_allclose(mean_only.state, full.state, atol=1e-12)
    assert mean_only.mahalanobis_sq == pytest.approx(full.mahalanobis_sq, rel=1e-12)
    floored = _floor_covariance(full.cov, _directions(information))
    np.testing.assert_allclose(floored, np.linalg.inv(information), rtol=1e-6, atol=1e-14)


def test_the_compiled_update_is_the_numpy_one(monkeypatch):
    """ekf_kernel's fully measured update gives ekf-icp's numpy path's state, covariance and verdict:
    accepted, gated out, and handing a scan that misses a direction (a corridor) back to it."""
    from types import SimpleNamespace

    from duckiesim import runner
    from duckiesim.config import RunConfig
    from duckiesim.localization import ekf_icp, ekf_kernel

    if not ekf_kernel.AVAILABLE:
        pytest.skip("numba is not installed: the numpy path is the only one")
    localizer = runner.prepare(RunConfig(duration=1.0, localizer="ekf-icp")).localizer
    rng = np.random.default_rng(17)
    outcomes = {"accepted": 0, "rejected": 0, "partial": 0}
    for trial in range(60):
        state = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
        cov = _spd(rng, 1e-6, 1e-2)
        information = _spd(rng, 1e3, 1e7)
        if trial % 3 == 2:  # nothing along one direction
            values, vectors = np.linalg.eigh(information)
            information = (vectors[:, 1:] * values[1:]) @ vectors[:, 1:].T
        far = 0.5 if trial % 4 == 1 else 1e-3
        measured = state + rng.normal(0, far, 3)
        jacobian = localizer._laser_jacobian(state)
        result = SimpleNamespace(information=information)
        answers = {}
        for compiled in (False, True):
            monkeypatch.setattr(ekf_icp, "USE_KERNEL", compiled)
            localizer.state, localizer.cov = state.copy(), cov.copy()
            accepted = localizer._fuse(measured.copy(), result, jacobian)
            answers[compiled] = (accepted, localizer.state.copy(), localizer.cov.copy())
        assert answers[True][0] == answers[False][0]
        np.testing.assert_allclose(answers[True][1], answers[False][1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(answers[True][2], answers[False][2], rtol=1e-9, atol=1e-18)
        outcomes["partial" if trial % 3 == 2 else "accepted" if answers[True][0] else "rejected"] += 1
    assert all(outcomes.values()), outcomes
