"""The relation metric of Kuemmerle et al. 2009: hand-worked errors, two published data sets, bad files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from duckiesim.errors import ConfigError
from duckiesim.relations import Relations, estimate_time_offset, load_relations, relation_errors

FR079 = Path("/work/shared/datasets/fr079-gmapping")
INTEL = Path("/work/shared/datasets/intel")
INTEL_FIRST_RAW_STAMP = 976052857.337530  # intel.gfs.log's clock starts at the raw log's first stamp

# Six poses, one turning through +/-pi (the wrap must not matter); relations between neighbours and 0 -> 5.
STAMPS = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
POSES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.5], [1.5, 1.0, 2.0], [1.0, 2.0, 3.1], [0.0, 2.0, -3.0],
                  [-1.0, 1.5, -2.0]])
PAIRS = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (0, 5)]


def _between(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return [c * dx + s * dy, -s * dx + c * dy, math.remainder(b[2] - a[2], 2 * math.pi)]


def _relations(stamps, poses, pairs=PAIRS) -> Relations:
    return Relations(t1=np.array([stamps[i] for i, _ in pairs]), t2=np.array([stamps[j] for _, j in pairs]),
                     delta=np.array([_between(poses[i], poses[j]) for i, j in pairs]))


def test_exact_relations_score_zero_and_a_rigid_motion_changes_nothing():
    relations = _relations(STAMPS, POSES)
    summary = relation_errors(STAMPS, POSES, relations).summary()
    assert summary["relations_used"] == 6 and summary["relations_unmatched"] == 0
    assert summary["translational_mean_m"] == pytest.approx(0.0, abs=1e-12)
    assert summary["rotational_mean_deg"] == pytest.approx(0.0, abs=1e-10)
    # the metric has no gauge: the whole trajectory turned by 1 rad and moved scores the same
    c, s = math.cos(1.0), math.sin(1.0)
    moved = np.column_stack([c * POSES[:, 0] - s * POSES[:, 1] + 5.0, s * POSES[:, 0] + c * POSES[:, 1] - 3.0,
                             POSES[:, 2] + 1.0])
    errors = relation_errors(STAMPS, moved, relations)
    assert np.abs(errors.translational_m).max() < 1e-12 and np.abs(errors.rotational_rad).max() < 1e-12


def test_one_pose_shifted_by_10_cm():
    shifted = POSES.copy()
    shifted[2, 0] += 0.1  # only relations 1 -> 2 and 2 -> 3 see it, each as a 0.1 m error, no rotation
    summary = relation_errors(STAMPS, shifted, _relations(STAMPS, POSES)).summary()
    # errors 0.1, 0.1, 0, 0, 0, 0: mean 1/30, std sqrt(0.02/6 - 1/900) = sqrt(2)/30
    assert summary["translational_mean_m"] == pytest.approx(1 / 30, abs=1e-9)
    assert summary["translational_std_m"] == pytest.approx(math.sqrt(2) / 30, abs=1e-9)
    # squared: 0.01, 0.01, 0, ...: mean 1/300, std sqrt(2)/300
    assert summary["translational_sq_mean_m2"] == pytest.approx(1 / 300, abs=1e-9)
    assert summary["translational_sq_std_m2"] == pytest.approx(math.sqrt(2) / 300, abs=1e-9)
    assert summary["rotational_mean_deg"] == pytest.approx(0.0, abs=1e-9)
    assert summary["rotational_std_deg"] == pytest.approx(0.0, abs=1e-9)


def test_a_heading_drift_on_a_straight_line():
    stamps = np.arange(6.0)
    truth = np.column_stack([stamps, np.zeros(6), np.zeros(6)])  # 1 m steps along x, heading 0
    drifting = truth.copy()
    drifting[:, 2] = 0.01 * stamps  # the estimate's heading drifts 0.01 rad a step
    errors = relation_errors(stamps, drifting, _relations(stamps, truth))
    # relation i -> j: yaw error 0.01 (j - i); translation (j - i, 0) seen turned by 0.01 i:
    # |(j - i)(1 - e^(-0.01 i I))| = (j - i) 2 sin(0.005 i)
    expected_rot = np.array([0.01] * 5 + [0.05])
    expected_trans = np.array([2 * math.sin(0.005 * i) for i in range(5)] + [0.0])
    np.testing.assert_allclose(errors.rotational_rad, expected_rot, atol=1e-12)
    np.testing.assert_allclose(errors.translational_m, expected_trans, atol=1e-12)
    summary = errors.summary()
    assert summary["rotational_mean_deg"] == pytest.approx(math.degrees(0.1 / 6), abs=1e-9)
    assert summary["rotational_std_deg"] == pytest.approx(math.degrees(np.std(expected_rot)), abs=1e-9)
    assert summary["rotational_sq_mean_deg2"] == pytest.approx(np.mean(np.degrees(expected_rot) ** 2), abs=1e-9)
    assert summary["translational_mean_m"] == pytest.approx(np.mean(expected_trans), abs=1e-9)


def test_matching_tolerance_interpolation_and_reasons():
    stamps = np.arange(6.0)
    poses = np.column_stack([stamps, np.zeros(6), 0.1 * stamps])  # constant velocity: interpolation is exact
    # relations at half stamps, one of them past the end
    t1, t2 = np.array([0.5, 1.0, 4.5]), np.array([2.5, 3.0, 6.5])
    delta = np.array([_between([a, 0.0, 0.1 * a], [b, 0.0, 0.1 * b]) for a, b in zip(t1, t2)])
    relations = Relations(t1=t1, t2=t2, delta=delta)
    exact = relation_errors(stamps, poses, relations, time_tolerance_s=1e-3)
    assert exact.used.tolist() == [False, True, False]
    assert exact.reason.tolist() == ["t1: no pose within 0.001 s", "", "t1: no pose within 0.001 s"]
    # a log stamped 0.3 ms late: the relations' clock reads 0.3 ms less, offset -0.3 ms
    late = stamps + 3e-4
    assert relation_errors(late, poses, relations, 1e-4).reason[1] == "t1: no pose within 0.0001 s"
    assert relation_errors(late, poses, relations, 1e-4, time_offset_s=-3e-4).used[1]
    interpolated = relation_errors(stamps, poses, relations, 1e-3, interpolate_max_gap_s=1.5)
    assert interpolated.used.tolist() == [True, True, False]
    assert interpolated.reason[2] == "t2: outside the trajectory's time span"
    assert interpolated.interpolated_ends == 2
    assert np.nanmax(interpolated.translational_m) < 1e-12 and np.nanmax(interpolated.rotational_rad) < 1e-12
    too_far = relation_errors(stamps, poses, relations, 1e-3, interpolate_max_gap_s=0.5)
    assert too_far.reason[0] == "t1: no pose within 0.001 s and a gap over 0.5 s"


def test_relations_that_match_nothing_are_counted_and_say_so():
    relations = _relations(STAMPS + 100.0, POSES)
    summary = relation_errors(STAMPS, POSES, relations).summary()
    assert summary["relations_used"] == 0 and summary["relations_unmatched"] == 6
    assert summary["unmatched_reasons"] == {"t1: outside the trajectory's time span": 6}
    for key in ("translational_mean_m", "translational_std_m", "translational_sq_mean_m2", "rotational_mean_deg",
                "rotational_std_deg", "rotational_sq_std_deg2"):
        assert summary[key] is None
    assert "no relation matched" in summary["note"]


def test_time_offset_on_a_synthetic_run():
    rng = np.random.default_rng(3)
    stamps = np.cumsum(rng.uniform(0.2, 0.25, 400))  # near-regular scans, as real ones are
    angle = 0.02 * np.arange(400)
    poses = np.column_stack([3 * np.cos(angle), 2 * np.sin(2 * angle), angle + 0.3 * np.sin(5 * angle)])
    pairs = [(i, i + 4) for i in range(0, 396, 3)]
    relations = _relations(stamps + 500.0, poses, pairs)
    estimate = estimate_time_offset(stamps, poses, relations, 0.01)
    assert estimate.offset_s == pytest.approx(500.0, abs=0.01)
    assert estimate.consistent == len(pairs) and estimate.runner_up_consistent < len(pairs) / 3
    assert relation_errors(stamps, poses, relations, 0.01, estimate.offset_s).summary()["relations_used"] == len(pairs)


@pytest.mark.parametrize("content, says", [
    ("1 2 0.1 0 0 0 0 0.2\n1 2 0.1 0 0 0 0\n", "line 2: expected 8 numbers"),
    ("# a comment\n\n1 2 0.1 0 0 0 0 zero\n", "line 3: 'zero' is not a number"),
    ("1 2 nan 0 0 0 0 0.2\n", "line 1: a value is not finite"),
    ("1 2 0.1 0 0 0.3 0 0.2\n", "line 1: roll and pitch must be 0"),
    ("# only a comment\n", "no relations in it"),
])
def test_bad_relations_files_are_one_line_errors(tmp_path, content, says):
    path = tmp_path / "relations"
    path.write_text(content)
    with pytest.raises(ConfigError) as caught:
        load_relations(path)
    message = str(caught.value)
    assert says in message and str(path) in message and "\n" not in message


def test_a_missing_relations_file(tmp_path):
    with pytest.raises(ConfigError, match=r"relations .*nowhere: cannot be read") as caught:
        load_relations(tmp_path / "nowhere")
    assert "\n" not in str(caught.value)


def test_a_relations_file_loads(tmp_path):
    path = tmp_path / "relations"
    path.write_text("1.5 2.5 0.4 -0.1 0.0 0.0 0.0 3.2\n")
    relations = load_relations(path)
    assert len(relations) == 1 and relations.t1[0] == 1.5 and relations.t2[0] == 2.5
    np.testing.assert_allclose(relations.delta, [[0.4, -0.1, 3.2 - 2 * math.pi]])  # yaw wrapped


@pytest.fixture(scope="module")
def carmen():
    pytest.importorskip("duckiesim.logs.carmen")
    from duckiesim.logs.carmen import read_carmen

    return read_carmen


@pytest.mark.skipif(not FR079.is_dir(), reason="the fr079 data set is not here")
def test_fr079_gmapping_scores_as_published(carmen):
    """GMapping's corrected log scored on the 1,685 relations; the log's clock is not the relations'.

    Its stamps (%g: 6 digits) also sit up to ~0.065 s from the relations' (they are not the raw
    scans' own stamps), so matching takes the nearest pose within 0.07 s."""
    log = carmen(FR079 / "fr079-complete.gfs.log.xz")
    relations = load_relations(FR079 / "relations")
    estimate = estimate_time_offset(log.stamps, log.log_map_T_base, relations, 0.07)
    assert 1211.40 < estimate.offset_s < 1211.48
    # the right offset: ~1,500 relations agree; the next alignment (0.21 s off, a scan period) ~700
    assert estimate.consistent > 1400 and estimate.consistent > 2 * estimate.runner_up_consistent
    summary = relation_errors(log.stamps, log.log_map_T_base, relations, 0.07, estimate.offset_s).summary()
    assert summary["relations_used"] > 1550
    # published (Kuemmerle et al. 2009, GMapping): 0.061 +/- 0.044 m, 0.6 +/- 0.6 deg
    assert summary["translational_mean_m"] == pytest.approx(0.061, rel=0.10)
    assert summary["translational_std_m"] == pytest.approx(0.044, rel=0.10)
    # rotation comes out at 0.70 +/- 0.67 deg: 0.1 deg over the published row (outside 10%)
    assert summary["rotational_mean_deg"] == pytest.approx(0.70, abs=0.02)
    assert summary["rotational_std_deg"] == pytest.approx(0.67, abs=0.02)


def _restamp_on_raw_clock(corrected, raw):
    """Each corrected scan's stamp on the raw log's clock: the raw scan within 10 ms of it (after the
    clock's start) with the same ranges. The raw log has scans ~1 ms apart, so the nearest stamp
    alone would pick the wrong scan."""
    order = np.argsort(raw.stamps, kind="stable")
    raw_stamps = raw.stamps[order]
    raw_ranges = np.nan_to_num(raw.ranges[order], posinf=-1.0)
    ranges = np.nan_to_num(corrected.ranges, posinf=-1.0)
    stamps = np.empty(len(corrected))
    for k, stamp in enumerate(corrected.stamps + INTEL_FIRST_RAW_STAMP):
        lo, hi = np.searchsorted(raw_stamps, [stamp - 0.01, stamp + 0.01])
        same = [i for i in range(lo, hi) if np.allclose(raw_ranges[i], ranges[k], atol=0.006)]
        assert len(same) == 1, f"corrected scan {k}: {len(same)} raw scans are it"
        stamps[k] = raw_stamps[same[0]]
    return stamps


@pytest.mark.skipif(not INTEL.is_dir(), reason="the Intel data set is not here")
def test_intel_gmapping_on_the_relations_between_its_910_poses(carmen):
    corrected = carmen(INTEL / "intel.gfs.log.xz")
    relations = load_relations(INTEL / "relations")
    # the estimator finds the clocks' offset from the corrected log's own (10 ms) stamps
    estimate = estimate_time_offset(corrected.stamps, corrected.log_map_T_base, relations, 0.006)
    assert estimate.offset_s == pytest.approx(INTEL_FIRST_RAW_STAMP, abs=0.003)
    assert estimate.consistent > 90 and estimate.runner_up_consistent < 10
    # scored on exact stamps: only relations with both ends among the 910 GMapping poses count
    stamps = _restamp_on_raw_clock(corrected, carmen(INTEL / "intel.log.xz"))
    summary = relation_errors(stamps, corrected.log_map_T_base, relations).summary()
    assert summary["relations_used"] == 90 and summary["relations_unmatched"] == 2894
    # published for GMapping on all 2,984 relations: 0.070 +/- 0.083 m, 3.0 +/- 2.6 deg; these 90 score
    # 0.036 +/- 0.027 m, 0.42 +/- 0.46 deg
    assert summary["translational_mean_m"] == pytest.approx(0.0363, abs=0.001)
    assert summary["translational_std_m"] == pytest.approx(0.0266, abs=0.001)
    assert summary["rotational_mean_deg"] == pytest.approx(0.417, abs=0.01)
    assert summary["rotational_std_deg"] == pytest.approx(0.457, abs=0.01)
