"""Reference trajectories for recorded data, and which of a log's scans each pose belongs to.

A reference is read from
- a CARMEN log (``.log``, ``.gz``, ``.xz``): the pose each FLASER line carries (a corrected log's
  SLAM solution, e.g. GMapping's ``intel.gfs.log``), with the line's ranges;
- a TUM file (``t x y z qx qy qz qw``, yaw from the quaternion), e.g. a previous replay's
  ``estimate.tum``.
(A reference from a bag topic is not supported: convert it to TUM first.)

Matching a reference to a log (``match_reference``), in this order:
1. **identical ranges**, for a reference that carries its scans: a reference scan belongs to the
   log's scan whose ranges are the same numbers (both seen through the shorter of the two range
   limits, so a ROS bag that cut its ranges at 20 m still matches the CARMEN log it came from).
   Used when the reference's scans are found in the log: all of them, or, for a log that is a
   part of the reference's log, an unbroken run of them with none missing inside it. Clocks do
   not matter (GMapping's log restamps every scan), and ``stamp_offset_s`` reports the offset.
2. else **the log's own stamps, scan by scan**: a reference whose stamps are a run of the log's,
   in the same order (a replay's ``estimate.tum``, repeated and backward stamps included);
3. else **stamps**: each log scan takes the reference pose whose stamp is nearest, if within
   ``tolerance_s`` (default 10 ms: a tenth of a 10 Hz laser's period; 5 mm at 0.5 m/s); a pose
   that several scans chose (repeated or close stamps) belongs to the nearest of them alone.
"""

from __future__ import annotations

import gzip
import lzma
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from duckiesim import se2, stamp_matching
from duckiesim.errors import ConfigError

DEFAULT_TOLERANCE_S = 0.01
CARMEN_LINE = re.compile(r"^\s*(FLASER|ROBOTLASER1|ODOM|PARAM|RLASER|RAWLASER\d|NEFF|TRUEPOS|SYNC)\b")
TUM_SUFFIXES = (".tum", ".txt", ".csv")


@dataclass(frozen=True, eq=False)
class ReferenceTrajectory:
    """``stamps`` (N,) on the reference's own clock, ``map_T_base`` (N, 3); ``ranges`` (N, B) the
    scans the poses belong to (a CARMEN reference) with their ``range_max``, else None."""

    stamps: np.ndarray
    map_T_base: np.ndarray
    label: str
    kind: str  # "carmen" | "tum"
    ranges: np.ndarray | None = None
    range_max: float = np.inf

    def __len__(self) -> int:
        return len(self.stamps)


@dataclass(frozen=True, eq=False)
class ReferenceMatch:
    """``index`` (len(log),): the reference pose of each log scan, -1 where it has none."""

    index: np.ndarray
    method: str  # "identical ranges" | "stamps"
    detail: str
    stamp_offset_s: float | None  # median (log stamp - reference stamp) over the matched scans

    @property
    def matched(self) -> np.ndarray:
        return self.index >= 0

    def poses(self, reference: ReferenceTrajectory) -> np.ndarray:
        """(len(log), 3) the reference pose at each log scan, NaN where it has none."""
        poses = np.full((len(self.index), 3), np.nan)
        poses[self.matched] = reference.map_T_base[self.index[self.matched]]
        return poses


def _looks_like_carmen(path: Path) -> bool:
    opener = {".gz": gzip.open, ".xz": lzma.open}.get(path.suffix, open)
    try:
        with opener(path, "rt", encoding="latin-1", errors="replace") as handle:
            for _, line in zip(range(2000), handle):
                if CARMEN_LINE.match(line):
                    return True
    except (OSError, EOFError, lzma.LZMAError):
        return path.suffix in (".gz", ".xz", ".log")  # the log reader says what is wrong
    return False


def load_reference(path) -> ReferenceTrajectory:
    """A reference from a CARMEN log or a TUM file (see the module docstring); every fault a
    one-line ConfigError naming the file."""
    from duckiesim.logs import open_log
    from duckiesim.logs.base import BAG_SUFFIXES
    from duckiesim.tum import TrajectoryFileError, read_tum

    path = Path(path)
    if not path.exists():
        raise ConfigError(f"--reference {path}: no such file")
    if path.is_dir() or path.suffix in BAG_SUFFIXES:
        raise ConfigError(f"--reference {path}: a reference from a bag is not supported; give a corrected "
                          "CARMEN log or a TUM file (t x y z qx qy qz qw)")
    if path.suffix not in TUM_SUFFIXES and _looks_like_carmen(path):
        log = open_log(path)
        if log.log_map_T_base is None:
            raise ConfigError(f"--reference {path}: its scans carry no poses (ROBOTLASER1 lines); "
                              "a reference log needs FLASER lines with the corrected poses")
        return ReferenceTrajectory(log.stamps, log.log_map_T_base, str(path), "carmen", log.ranges,
                                   float(log.sensor.range_max))
    try:
        stamps, poses = read_tum(path, increasing=False)  # a replay of a log whose stamps step back writes them so
    except TrajectoryFileError as error:
        raise ConfigError(f"--reference {error} (a reference is a corrected CARMEN log or a TUM file)") from None
    return ReferenceTrajectory(stamps, poses, str(path), "tum")


def _scan_keys(ranges: np.ndarray, range_max: float) -> list[bytes]:
    """Each scan's ranges as bytes, seen through ``range_max`` (at or beyond it: no return) with one
    NaN pattern."""
    ranges = np.array(ranges, dtype=np.float32)
    ranges[ranges >= np.float32(range_max)] = np.inf
    ranges[np.isnan(ranges)] = np.float32(np.nan)
    return [row.tobytes() for row in ranges]


def _match_ranges(reference: ReferenceTrajectory, log_ranges: np.ndarray, range_max: float) -> np.ndarray:
    """(len(reference),) the log scan with the same ranges (in order where scans repeat), or -1."""
    where: dict[bytes, list[int]] = {}
    for index, key in enumerate(_scan_keys(log_ranges, range_max)):
        where.setdefault(key, []).append(index)
    found = np.full(len(reference), -1, dtype=np.int64)
    previous = -1
    for number, key in enumerate(_scan_keys(reference.ranges, range_max)):
        candidates = where.get(key)
        if candidates:
            later = [index for index in candidates if index > previous]
            found[number] = later[0] if later else candidates[0]
            candidates.remove(int(found[number]))
            previous = int(found[number])
    return found


def _match_stamps(reference: ReferenceTrajectory, log_stamps: np.ndarray, tolerance_s: float) -> np.ndarray:
    """(len(log),) the reference pose nearest each log stamp within the tolerance, or -1."""
    order = np.argsort(reference.stamps, kind="stable")
    nearest, gap = stamp_matching.nearest(reference.stamps[order], log_stamps)
    index = np.where(gap <= tolerance_s, order[nearest], -1)
    # one scan per pose: of the scans that chose a pose (repeated or near stamps), the nearest keeps it
    chosen = np.nonzero(index >= 0)[0]
    ranked = chosen[np.lexsort((gap[chosen], index[chosen]))]  # by pose, nearest first
    first = np.ones(len(ranked), dtype=bool)
    first[1:] = index[ranked][1:] != index[ranked][:-1]
    index[ranked[~first]] = -1
    return index


SAME_STAMP_S = 1e-6  # TUM files print 9 decimals; a 1e9 s stamp in float64 is good to ~1e-7 s


def _match_sequence(reference: ReferenceTrajectory, log_stamps: np.ndarray) -> np.ndarray | None:
    """(len(log),) the reference pose of each scan where the reference's stamps are a run of the
    log's in order, else None."""
    count = len(reference)
    for start in np.nonzero(np.abs(log_stamps - reference.stamps[0]) <= SAME_STAMP_S)[0][:100]:
        window = log_stamps[start:start + count]
        if len(window) == count and np.all(np.abs(window - reference.stamps) <= SAME_STAMP_S):
            index = np.full(len(log_stamps), -1, dtype=np.int64)
            index[start:start + count] = np.arange(count)
            return index
    return None


def match_reference(reference: ReferenceTrajectory, log, tolerance_s: float = DEFAULT_TOLERANCE_S) -> ReferenceMatch:
    """Which reference pose each of ``log``'s scans has (a ``logs.RecordedLog``; rules in the
    module docstring)."""
    log_stamps = np.asarray(log.stamps, dtype=float)
    if reference.ranges is not None and reference.ranges.shape[1] == log.ranges.shape[1]:
        found = _match_ranges(reference, log.ranges, min(reference.range_max, float(log.sensor.range_max)))
        hits = np.nonzero(found >= 0)[0]
        if len(hits) and (found[hits[0]:hits[-1] + 1] >= 0).all():
            index = np.full(len(log_stamps), -1, dtype=np.int64)
            index[found[hits]] = hits
            part = "all" if len(hits) == len(reference) else f"an unbroken run ({hits[0]}..{hits[-1]})"
            offset = float(np.median(log_stamps[found[hits]] - reference.stamps[hits]))
            return ReferenceMatch(index, "identical ranges",
                                  f"{part} of the reference's {len(reference)} scans found by identical ranges",
                                  offset)
    index = _match_sequence(reference, log_stamps)
    if index is not None:
        return ReferenceMatch(index, "the log's own stamps", f"the reference's {len(reference)} stamps are a run of "
                              "the log's, scan by scan", 0.0)
    index = _match_stamps(reference, log_stamps, tolerance_s)
    matched = index >= 0
    offset = float(np.median(log_stamps[matched] - reference.stamps[index[matched]])) if matched.any() else None
    return ReferenceMatch(index, "stamps", f"nearest reference stamp within {tolerance_s:g} s", offset)


def pose_at_first(poses: np.ndarray, odom_T_base: np.ndarray) -> tuple[np.ndarray, int] | None:
    """The reference's pose at the first of a sequence of scans: its own there if it has one,
    else its first pose carried back to the first scan by the wheel odometry between the two
    (a short stretch: the reference starts a few scans in). (pose, index of the reference pose
    used), or None where the reference has none."""
    have = np.nonzero(np.isfinite(poses[:, 0]))[0]
    if not len(have):
        return None
    first = int(have[0])
    return se2.compose(poses[first], se2.between(odom_T_base[first], odom_T_base[0])), first
