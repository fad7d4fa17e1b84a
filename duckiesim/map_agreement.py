"""Where the map puts a reference's own scans: each scan registered against the map, started at the
reference's pose.

A reference from SLAM (GMapping's solution of a log) is not the truth, and a map built from its
poses is a frame of its own: where two passes through a corridor disagree by 10 cm along it, the
map holds the walls of both, and a scan of one pass fits it where the other passes put those walls.
A localizer that follows the map is then about that far from the reference there, however good
it is.

So, for every scored scan: register it against the map from the reference's pose, with the
reference's stated uncertainty as the guess's (an oracle handed the answer, asking the map only),
and measure how far the registration moves it (``offsets``, in the reference pose's own frame:
forward, left, yaw). Where that is beyond 10 cm, the map and the reference disagree at that scan.

What it can tell: a scan where a localizer is far from the reference while the map at the
reference is near (the localizer is at fault there), or far too (the map itself puts the scan
there). What it cannot: it is one registration of one scan, with that registration's own error
(a filter that averages scans may do better than it, or worse), so it is no bound; and a scan the
map explains poorly (clutter) moves for that reason too. Swept scans are not deskewed here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from duckiesim import se2
from duckiesim.metrics import WITHIN_M
from duckiesim.scan import scan_to_points


@dataclass(frozen=True, eq=False)
class MapAtReference:
    """``offsets`` (K, 3): each scan's registered base pose in its reference pose's frame (forward
    m, left m, yaw rad), NaN where the registration failed (``reasons`` says why, else "")."""

    offsets: np.ndarray
    reasons: np.ndarray

    @property
    def distances_m(self) -> np.ndarray:
        return np.hypot(self.offsets[:, 0], self.offsets[:, 1])

    def summary(self, estimate_far: np.ndarray | None = None) -> dict:
        """Plain numbers for metrics.json; with ``estimate_far`` (K,) bool, the scans where the
        estimate is beyond 10 cm of the reference: at how many of them the map is too."""
        distances = self.distances_m
        registered = np.isfinite(distances)
        found = distances[registered]
        figures = {"map_at_reference_scans": int(len(distances)),
                   "map_at_reference_failed": int((~registered).sum()),
                   "map_at_reference_median_m": float(np.median(found)) if len(found) else None,
                   "map_at_reference_within_10cm_share": float(np.mean(found <= WITHIN_M)) if len(found) else None,
                   "map_at_reference_beyond_10cm": int(np.sum(found > WITHIN_M))}
        if estimate_far is not None:
            estimate_far = np.asarray(estimate_far, dtype=bool)
            figures["beyond_10cm_where_map_at_reference_is_too"] = int(np.sum(
                estimate_far & registered & (np.nan_to_num(distances) > WITHIN_M)))
        return figures


def map_at_reference(registration, base_T_laser, angles, range_max: float, reference_map_T_base,
                     ranges, reference_cov) -> MapAtReference:
    """Register each scan ``ranges`` (K, B) (beams at ``angles``, readings at or beyond
    ``range_max`` are no return) with ``registration`` (a ScanToMapRegistration), started at
    ``reference_map_T_base`` (K, 3) with ``reference_cov`` (3, 3) of the base pose as the guess's."""
    poses = np.asarray(reference_map_T_base, dtype=float).reshape(-1, 3)
    ranges = np.asarray(ranges, dtype=float)
    if ranges.shape[0] != len(poses):
        raise ValueError(f"{len(poses)} reference poses and {ranges.shape[0]} scans")
    base_T_laser = np.asarray(base_T_laser, dtype=float)
    laser_T_base = se2.inverse(base_T_laser)
    offsets = np.full((len(poses), 3), np.nan)
    reasons = np.full(len(poses), "", dtype=object)
    for k, (map_T_base, scan) in enumerate(zip(poses, ranges)):
        if not np.isfinite(map_T_base).all():
            reasons[k] = "no reference pose"
            continue
        jacobian = se2.compose_jacobian(map_T_base, base_T_laser)
        points = scan_to_points(np.where(scan < range_max, scan, np.nan), angles)
        result = registration.register(points, se2.compose(map_T_base, base_T_laser),
                                       jacobian @ reference_cov @ jacobian.T)
        if not result.success:
            reasons[k] = result.reason
            continue
        offsets[k] = se2.between(map_T_base, se2.compose(result.map_T_laser, laser_T_base))
    return MapAtReference(offsets, reasons.astype(str))
