"""The relation-based error metric of Kuemmerle et al. 2009 ("On measuring the accuracy of SLAM
algorithms", Autonomous Robots 27(4)), for planar trajectories.

A relation ``(t1, t2, delta_ref)`` is the hand-verified motion of the robot from its pose at t1 to
its pose at t2 (the pose at t2 seen from the pose at t1). A trajectory is scored on each relation by
the motion it implies, ``delta_est = inverse(pose(t1)) * pose(t2)``, and the error pose
``delta_est (-) delta_ref = inverse(delta_ref) * delta_est`` (the paper's inverse-compositional
operator). Its translational error is the norm of the error's (x, y); its rotational error the
absolute wrapped yaw. The paper's metric is ``1/N sum trans^2 + rot^2``; its tables give, per data
set, the mean +/- standard deviation of the absolute translational error (m), of the squared one
(m^2), of the absolute rotational error (deg) and of the squared one (deg^2): ``summary()``
reports those four pairs. Standard deviations are the population's (ddof=0).

Relations files (the paper's format): one relation a line, ``t1 t2 x y z roll pitch yaw``; blank
lines and ``#`` comments are skipped; z is ignored, roll and pitch must be zero (a 2D metric).

Time: ``time_offset_s`` is what the relations' clock reads when the trajectory's reads 0
(relation stamp = trajectory stamp + offset). Matching a relation's end to the trajectory:

1. the pose whose stamp is nearest to ``t - offset``, if within ``time_tolerance_s`` (stamps need
   not be sorted; the nearest wins);
2. else, only when ``interpolate_max_gap_s`` is given: the pose interpolated linearly (x, y, and
   yaw the short way round) between the two poses around ``t - offset``, if they are at most that
   far apart in time;
3. else the relation is unmatched, and counted with its reason.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from duckiesim import se2, stamp_matching
from duckiesim.errors import ConfigError

DEFAULT_TIME_TOLERANCE_S = 1e-4  # exact stamps (CARMEN prints microseconds); some logs have scans 1 ms apart
PLANAR_TOLERANCE_RAD = 1e-6  # roll and pitch beyond this make a relation 3D
GRID_POINTS = 16  # offsets examined around each candidate, a fifth of the tolerance apart
NEAR_BEST = 0.95  # an offset scoring this share of the best one's score is as good (the offset's precision)


@dataclass(frozen=True, eq=False)
class Relations:
    """K relations: ``t1``, ``t2`` (K,) stamps and ``delta`` (K, 3) x, y, yaw of the pose at t2 seen
    from the pose at t1; ``source`` names the file they came from."""

    t1: np.ndarray
    t2: np.ndarray
    delta: np.ndarray
    source: str = ""

    def __len__(self) -> int:
        return len(self.t1)


def load_relations(path) -> Relations:
    """Read a relations file; a missing file or a bad line is a one-line ConfigError naming both."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as error:
        raise ConfigError(f"relations {path}: cannot be read ({error.strerror or error})") from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split("#", 1)[0].split()
        if not tokens:
            continue
        where = f"relations {path}, line {number}"
        if len(tokens) != 8:
            raise ConfigError(f"{where}: expected 8 numbers (t1 t2 x y z roll pitch yaw), got {len(tokens)} fields")
        try:
            values = [float(token) for token in tokens]
        except ValueError:
            bad = next(token for token in tokens if not _is_float(token))
            raise ConfigError(f"{where}: {bad[:40]!r} is not a number") from None
        if not all(np.isfinite(values)):
            raise ConfigError(f"{where}: a value is not finite (nan or inf)")
        if abs(values[5]) > PLANAR_TOLERANCE_RAD or abs(values[6]) > PLANAR_TOLERANCE_RAD:
            raise ConfigError(f"{where}: roll and pitch must be 0 (a planar relation), "
                              f"got {values[5]:g}, {values[6]:g}")
        rows.append(values)
    if not rows:
        raise ConfigError(f"relations {path}: no relations in it")
    table = np.array(rows)
    delta = np.column_stack([table[:, 2], table[:, 3], se2.wrap_angle(table[:, 7])])
    return Relations(t1=table[:, 0], t2=table[:, 1], delta=delta, source=str(path))


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """inverse(a) * b for (K, 3) arrays of poses."""
    cos, sin = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    return np.column_stack([cos * dx + sin * dy, -sin * dx + cos * dy, se2.wrap_angle(b[:, 2] - a[:, 2])])


class _Trajectory:
    """Stamps sorted once, with the matching rules of the module docstring."""

    def __init__(self, stamps, poses):
        stamps = np.asarray(stamps, dtype=float)
        poses = np.asarray(poses, dtype=float)
        if stamps.ndim != 1 or poses.shape != (len(stamps), 3) or len(stamps) == 0:
            raise ValueError(f"need stamps (N,) and poses (N, 3) with N > 0, got {stamps.shape} and {poses.shape}")
        if not (np.isfinite(stamps).all() and np.isfinite(poses).all()):
            raise ValueError("stamps and poses must be finite")
        order = np.argsort(stamps, kind="stable")
        self.stamps, self.poses = stamps[order], poses[order]

    def nearest(self, query: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
        """(index, found): the nearest stamp's index, and whether it is within ``tolerance``."""
        index, gap = stamp_matching.nearest(self.stamps, query)
        return index, gap <= tolerance

    def poses_at(self, query: np.ndarray, tolerance: float, max_gap: float | None):
        """(poses (K, 3), how (K,) of 'nearest' | 'interpolated' | a reason it is missing)."""
        index, found = self.nearest(query, tolerance)
        poses = np.full((len(query), 3), np.nan)
        poses[found] = self.poses[index[found]]
        how = np.where(found, "nearest", "").astype(object)
        outside = ~found & ((query < self.stamps[0]) | (query > self.stamps[-1]))
        how[outside] = "outside the trajectory's time span"
        inside = ~found & ~outside
        how[inside] = f"no pose within {tolerance:g} s"
        if max_gap is not None and inside.any():
            right = np.searchsorted(self.stamps, query[inside], side="right")
            left = right - 1
            gap = self.stamps[right] - self.stamps[left]
            ok = (gap > 0) & (gap <= max_gap)
            where = np.nonzero(inside)[0]
            how[where[~ok]] = f"no pose within {tolerance:g} s and a gap over {max_gap:g} s"
            where, left, right, gap = where[ok], left[ok], right[ok], gap[ok]
            fraction = (query[where] - self.stamps[left]) / gap
            a, b = self.poses[left], self.poses[right]
            poses[where, :2] = a[:, :2] + fraction[:, None] * (b[:, :2] - a[:, :2])
            poses[where, 2] = se2.wrap_angle(a[:, 2] + fraction * se2.wrap_angle(b[:, 2] - a[:, 2]))
            how[where] = "interpolated"
        return poses, how


@dataclass(frozen=True, eq=False)
class RelationErrors:
    """Per-relation errors. ``used`` (K,) says which relations were scored; for the others
    ``error`` is NaN and ``reason`` says why (``""`` for the used ones). ``error`` (K, 3) is
    ``inverse(delta_ref) * delta_est``."""

    relations: Relations
    used: np.ndarray
    error: np.ndarray
    reason: np.ndarray
    interpolated_ends: int
    time_offset_s: float
    time_tolerance_s: float

    @property
    def translational_m(self) -> np.ndarray:
        """(K,) norm of the error's x, y (NaN where unused)."""
        return np.hypot(self.error[:, 0], self.error[:, 1])

    @property
    def rotational_rad(self) -> np.ndarray:
        """(K,) |wrapped yaw error| (NaN where unused)."""
        return np.abs(self.error[:, 2])

    def summary(self) -> dict:
        """Plain numbers for metrics.json: the paper's four mean +/- std pairs over the used
        relations, the counts, and the unmatched relations by reason. With no relation used, every
        statistic is None (never NaN) and ``note`` says so."""
        trans = self.translational_m[self.used]
        rot_deg = np.degrees(self.rotational_rad[self.used])
        figures = {"relations_used": int(self.used.sum()),
                   "relations_unmatched": int((~self.used).sum()),
                   "unmatched_reasons": dict(Counter(self.reason[~self.used].tolist())),
                   "interpolated_ends": self.interpolated_ends,
                   "time_offset_s": self.time_offset_s,
                   "time_tolerance_s": self.time_tolerance_s}
        columns = {"translational": (trans, "m"), "translational_sq": (trans**2, "m2"),
                   "rotational": (rot_deg, "deg"), "rotational_sq": (rot_deg**2, "deg2")}
        for name, (values, unit) in columns.items():
            figures[f"{name}_mean_{unit}"] = float(np.mean(values)) if len(values) else None
            figures[f"{name}_std_{unit}"] = float(np.std(values)) if len(values) else None
        if not len(trans):
            figures["note"] = "no relation matched the trajectory: nothing scored"
        return figures


def relation_errors(stamps, poses, relations: Relations, time_tolerance_s: float = DEFAULT_TIME_TOLERANCE_S,
                    time_offset_s: float = 0.0, interpolate_max_gap_s: float | None = None) -> RelationErrors:
    """Score a trajectory (``stamps`` (N,), ``poses`` (N, 3) x, y, yaw) on ``relations``; matching
    and ``time_offset_s`` as in the module docstring (no interpolation unless a gap is given)."""
    if not time_tolerance_s >= 0.0:
        raise ValueError(f"time_tolerance_s must be >= 0, got {time_tolerance_s}")
    trajectory = _Trajectory(stamps, poses)
    start, how_start = trajectory.poses_at(relations.t1 - time_offset_s, time_tolerance_s, interpolate_max_gap_s)
    end, how_end = trajectory.poses_at(relations.t2 - time_offset_s, time_tolerance_s, interpolate_max_gap_s)
    matched = ("nearest", "interpolated")
    ok_start, ok_end = np.isin(how_start, matched), np.isin(how_end, matched)
    used = ok_start & ok_end
    reason = np.full(len(relations), "", dtype=object)
    reason[~ok_start] = ["t1: " + how for how in how_start[~ok_start]]
    only_end = ok_start & ~ok_end
    reason[only_end] = ["t2: " + how for how in how_end[only_end]]
    error = np.full((len(relations), 3), np.nan)
    if used.any():
        estimate = _between(start[used], end[used])
        error[used] = _between(relations.delta[used], estimate)
    interpolated = int(np.sum(used & (how_start == "interpolated")) + np.sum(used & (how_end == "interpolated")))
    return RelationErrors(relations, used, error, reason.astype(str), interpolated, float(time_offset_s),
                          float(time_tolerance_s))


@dataclass(frozen=True)
class TimeOffsetEstimate:
    """The constant offset (relation stamp = trajectory stamp + offset) that makes the most
    relations both match the trajectory and agree with it. ``consistent``: relations with both ends
    within the tolerance and errors under the thresholds at that offset; ``matched``: with both ends
    within the tolerance; the runner-up is the best offset more than two tolerances away (another
    alignment), ``typical_consistent`` the median over all candidate offsets examined (chance)."""

    offset_s: float
    consistent: int
    matched: int
    runner_up_offset_s: float | None
    runner_up_consistent: int
    typical_consistent: float
    candidates: int
    plateau_s: tuple[float, float]  # the offsets near the best that score at least 95% of its score

    def summary(self) -> dict:
        return {"time_offset_s": self.offset_s, "offset_consistent_relations": self.consistent,
                "offset_matched_relations": self.matched, "offset_runner_up_s": self.runner_up_offset_s,
                "offset_runner_up_consistent": self.runner_up_consistent,
                "offset_typical_consistent": self.typical_consistent, "offset_candidates": self.candidates,
                "offset_plateau_s": list(self.plateau_s)}


def estimate_time_offset(stamps, poses, relations: Relations, time_tolerance_s: float = 0.05, *,
                         max_translation_error_m: float = 0.2, max_rotation_error_deg: float = 2.0,
                         search_range_s: tuple[float, float] | None = None,
                         candidates: int = 100) -> TimeOffsetEstimate:
    """Find the constant clock offset between ``relations`` and a trajectory, for when the two were
    stamped by different clocks (use it only then: it costs time and the stamps normally agree).

    Counting stamps that match within a tolerance alone is not enough: a robot's scans come at a
    near-regular rate, so many wrong offsets line up nearly as many stamps as the right one. So:
    (1) every (relation stamp - trajectory stamp) difference inside ``search_range_s`` (default:
    every offset at which the two time spans overlap) votes into bins one tolerance wide, and the
    ``candidates`` best-voted offsets, at least two tolerances apart, are kept; (2) around each, on
    a grid of a fifth of the tolerance, the relations are matched (nearest stamp within the
    tolerance) and the offset scores the number that agree with the trajectory: translational
    error under ``max_translation_error_m`` and rotational under ``max_rotation_error_deg``
    (a wrong offset pairs the relation with the motion of another moment, which rarely agrees). The
    best score wins (the first of equal ones). Cost: |relation stamps| x N differences.
    """
    if not time_tolerance_s > 0.0:
        raise ValueError(f"time_tolerance_s must be > 0, got {time_tolerance_s}")
    trajectory = _Trajectory(stamps, poses)
    if not len(relations):
        raise ValueError("no relations")
    ends = np.unique(np.concatenate([relations.t1, relations.t2]))
    lo, hi = search_range_s if search_range_s is not None else (ends[0] - trajectory.stamps[-1],
                                                                ends[-1] - trajectory.stamps[0])
    width = time_tolerance_s
    bins = int(np.ceil((hi - lo) / width)) + 1
    if bins > 50_000_000:
        raise ValueError(f"search range {lo:g}..{hi:g} s is too wide for a {width:g} s tolerance: give search_range_s")
    votes = np.zeros(bins)
    pieces = min(len(ends), max(1, len(ends) * len(trajectory.stamps) // 2_000_000))
    for chunk in np.array_split(ends, pieces):
        differences = (chunk[:, None] - trajectory.stamps[None, :]).ravel()
        differences = differences[(differences >= lo) & (differences <= hi)]
        votes += np.bincount(((differences - lo) / width).astype(np.int64), minlength=bins)[:bins]
    # a difference d matches offsets d +/- tolerance: sum each bin with its neighbours
    coverage = np.convolve(votes, np.ones(3), mode="same")
    chosen: list[int] = []
    taken = np.zeros(bins, dtype=bool)
    for index in np.argsort(-coverage, kind="stable"):
        if len(chosen) == candidates or coverage[index] <= 0:
            break
        if not taken[index]:
            chosen.append(int(index))
            taken[max(0, index - 2):index + 3] = True
    thresholds = (max_translation_error_m, np.radians(max_rotation_error_deg))
    scored = []  # (offset, consistent, matched) on every grid point examined
    for index in chosen:
        centre = lo + (index + 0.5) * width
        for offset in centre + width * np.linspace(-1.5, 1.5, GRID_POINTS):
            scored.append((offset, *_consensus(trajectory, relations, offset, time_tolerance_s, thresholds)))
    if not scored:
        raise ValueError("no relation stamp is within the search range of any trajectory stamp")
    per_candidate = np.array(scored)[:, 1].reshape(len(chosen), -1).max(axis=1)
    table = np.array(sorted(scored))
    best = int(np.argmax(table[:, 1]))
    near = (np.abs(table[:, 0] - table[best, 0]) <= 2 * width) & (table[:, 1] >= NEAR_BEST * table[best, 1])
    offset, consistent, matched = table[best]
    away = np.abs(table[:, 0] - offset) > 2 * width
    runner = int(np.argmax(np.where(away, table[:, 1], -1))) if away.any() else None
    return TimeOffsetEstimate(
        offset_s=float(offset), consistent=int(consistent), matched=int(matched),
        runner_up_offset_s=None if runner is None else float(table[runner, 0]),
        runner_up_consistent=0 if runner is None else int(table[runner, 1]),
        typical_consistent=float(np.median(per_candidate)), candidates=len(chosen),
        plateau_s=(float(table[near, 0].min()), float(table[near, 0].max())))


def _consensus(trajectory: _Trajectory, relations: Relations, offset: float, tolerance: float,
               thresholds: tuple[float, float]) -> tuple[int, int]:
    """(relations agreeing within the thresholds, relations with both ends matched) at ``offset``."""
    first, found_first = trajectory.nearest(relations.t1 - offset, tolerance)
    second, found_second = trajectory.nearest(relations.t2 - offset, tolerance)
    both = found_first & found_second
    if not both.any():
        return 0, 0
    estimate = _between(trajectory.poses[first[both]], trajectory.poses[second[both]])
    error = _between(relations.delta[both], estimate)
    agree = (np.hypot(error[:, 0], error[:, 1]) < thresholds[0]) & (np.abs(error[:, 2]) < thresholds[1])
    return int(agree.sum()), int(both.sum())
