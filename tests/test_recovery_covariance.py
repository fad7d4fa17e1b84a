"""recovery.cap_variance: a relocalization's covariance capped along its unconstrained directions
stays a covariance (symmetric positive definite), where clipping element by element did not."""

import numpy as np
import pytest

from duckiesim.localization.recovery import cap_variance


def _rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(q))


def _strongly_correlated(rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A corridor-like registration covariance: one direction mixing x, y and yaw barely
    constrained (variance 1e6), the two others well measured."""
    vectors = _rotation(rng)
    values = np.array([1e6, 4e-4, 1e-6])
    return (vectors * values) @ vectors.T, values, vectors


def _is_spd(matrix: np.ndarray) -> bool:
    if not np.allclose(matrix, matrix.T, rtol=0, atol=1e-12):
        return False
    try:
        np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        return False
    return bool(np.linalg.eigvalsh(matrix).min() > 0)


@pytest.mark.parametrize("seed", range(20))
def test_capped_covariance_stays_symmetric_positive_definite(seed):
    rng = np.random.default_rng(seed)
    covariance, values, vectors = _strongly_correlated(rng)
    cap = 1.0
    capped = cap_variance(covariance, cap)
    assert _is_spd(capped)
    capped_values, capped_vectors = np.linalg.eigh(capped)
    assert capped_values.max() == pytest.approx(cap, rel=1e-9)  # the weak direction is capped ...
    # ... and the measured directions keep their variances and their directions (to the rounding
    # that forming a matrix with a 1e6 eigenvalue costs: about 1e6 x machine epsilon)
    np.testing.assert_allclose(capped_values[:2], np.sort(values)[:2], rtol=0, atol=1e-9)
    for k in range(3):
        assert abs(capped_vectors[:, k] @ vectors[:, np.argsort(values)[k]]) == pytest.approx(1.0, abs=1e-5)


def test_element_wise_clipping_was_not_a_covariance():
    """The defect fixed: np.minimum on such a matrix gives an indefinite or singular one."""
    broken = 0
    for seed in range(20):
        covariance, _, _ = _strongly_correlated(np.random.default_rng(seed))
        broken += not _is_spd(np.minimum(covariance, 1.0))
        assert _is_spd(cap_variance(covariance, 1.0))
    assert broken >= 15


def test_a_covariance_under_the_cap_is_unchanged_and_rounding_is_repaired():
    rng = np.random.default_rng(7)
    vectors = _rotation(rng)
    small = (vectors * np.array([0.2, 1e-3, 1e-5])) @ vectors.T
    np.testing.assert_allclose(cap_variance(small, 1.0), small, rtol=0, atol=1e-15)
    # a tiny negative eigenvalue (rounding) and an asymmetry come out positive and symmetric
    nearly = (vectors * np.array([5.0, 1e-3, -1e-18])) @ vectors.T
    nearly[0, 1] += 1e-12
    assert _is_spd(cap_variance(nearly, 1.0))
