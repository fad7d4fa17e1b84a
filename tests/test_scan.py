"""Scan helpers against hand-made geometry."""

import numpy as np

from duckiesim.scan import scan_to_points, shadow_filter


def _wall_scan(angles, wall_x=2.0):
    """Ranges to the line x = wall_x from the origin (beams pointing away from it: inf)."""
    with np.errstate(divide="ignore"):
        ranges = wall_x / np.cos(angles)
    return np.where(np.cos(angles) > 1e-9, ranges, np.inf)


def test_shadow_filter_drops_grazing_returns_only():
    angles = np.linspace(-np.pi / 2, np.pi / 2, 720)
    ranges = _wall_scan(angles)
    filtered = shadow_filter(ranges, angles, min_angle_deg=10.0)
    incidence_from_wall = np.degrees(np.pi / 2 - np.abs(angles))  # angle between beam and wall
    kept, dropped = np.isfinite(filtered), np.isnan(filtered)
    assert np.all(kept[(incidence_from_wall > 11) & np.isfinite(ranges)])
    assert np.all(dropped[(incidence_from_wall < 9) & np.isfinite(ranges)])
    np.testing.assert_array_equal(filtered[kept], ranges[kept])


def test_scan_to_points_keeps_valid_beams():
    points = scan_to_points(np.array([1.0, np.inf, -np.inf, np.nan, 2.0]), np.array([0, 0.1, 0.2, 0.3, np.pi / 2]))
    np.testing.assert_allclose(points, [[1.0, 0.0], [0.0, 2.0]], atol=1e-12)
