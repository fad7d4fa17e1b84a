"""``duckiesim replay`` and ``duckiesim map --log`` on the Intel Research Lab data: a map from
GMapping's poses, the raw log's first 600 scans replayed with ekf-icp and scored against GMapping's
solution and the relations, the same seed giving the same bytes, the ROS 1 bag of the same run
replayed like its CARMEN log, and a user's mistakes as one-line errors that write nothing.

Data: ``data/intel/`` in the repository, else ``$DUCKIESIM_INTEL``, else
``/work/shared/datasets/intel`` (each file from the first folder that has it); the tests that need
a file skip where it is absent.
"""

from __future__ import annotations

import itertools
import json
import lzma
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml

from duckiesim.cli import main

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = [ROOT / "data" / "intel",
           *([Path(os.environ["DUCKIESIM_INTEL"])] if os.environ.get("DUCKIESIM_INTEL") else []),
           Path("/work/shared/datasets/intel")]
SCANS = 600
QUIET = ["--no-progress"]


def intel_file(name: str) -> Path:
    for folder in FOLDERS:
        if (folder / name).is_file():
            return folder / name
    pytest.skip(f"no Intel data set file {name} (looked in {', '.join(map(str, FOLDERS))})")


def one_error_line(capsys) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("duckiesim: error: "), lines
    return lines[0]


def tum_rows(path: Path) -> np.ndarray:
    return np.loadtxt(path, ndmin=2)


@pytest.fixture(scope="module")
def head_log(tmp_path_factory) -> Path:
    """The raw log's first 2,000 lines (671 scans) as a small plain file: quick to read."""
    path = tmp_path_factory.mktemp("intel") / "intel-head.log"
    with lzma.open(intel_file("intel.log.xz"), "rt", encoding="latin-1") as source, open(path, "w") as target:
        target.writelines(itertools.islice(source, 2000))
    return path


@pytest.fixture(scope="module")
def gfs_map(tmp_path_factory) -> Path:
    """A map from GMapping's even-numbered poses, with the scans they belong to (its own log)."""
    gfs = intel_file("intel.gfs.log.xz")
    prefix = tmp_path_factory.mktemp("maps") / "intel-even"
    assert main(["map", "--log", str(gfs), "--poses", str(gfs), "--scans", "even", "--out", str(prefix), *QUIET]) == 0
    return prefix


@pytest.fixture(scope="module")
def replayed(head_log, gfs_map, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "out"
    assert main(["replay", str(head_log), "--first-scans", str(SCANS), "--map", f"{gfs_map}.yaml",
                 "--reference", str(intel_file("intel.gfs.log.xz")), "--relations", str(intel_file("relations")),
                 "--score-on", "odd", "--out", str(out), *QUIET]) == 0
    return out


def test_a_log_map_has_the_files_and_figures_a_map_has(gfs_map):
    for suffix in (".yaml", ".pgm", ".tum", ".json", ".config.yaml"):
        assert Path(f"{gfs_map}{suffix}").is_file(), suffix
    figures = json.loads(Path(f"{gfs_map}.json").read_text())
    assert figures["reference_match"] == "identical ranges" and figures["scans_in_log"] == 910
    assert figures["scans_used"] == 455 and figures["scans_left_out"] == 455 and figures["scans_without_pose"] == 0
    assert figures["max_mapping_range_m"] == 15.0 and figures["resolution"] == 0.05 and figures["interrupted"] is False
    assert figures["laser_noise_stddev_m"] == 0.0 and figures["log_laser_noise_stddev_m"] == 0.01 and 0.0 < figures["surface_points_stddev_m"] < 0.05
    assert len(tum_rows(Path(f"{gfs_map}.tum"))) == 455
    from duckiesim.map_source import load_localization_map

    loaded = load_localization_map(f"{gfs_map}.yaml", None)  # what a replay reads of it
    assert loaded.built_by_laser_stddev_m == 0.0 and loaded.surface_stddev_m == figures["surface_points_stddev_m"]
    assert loaded.grid.occupied.sum() > 5000  # the lab's walls, 0.05 m cells


def test_a_map_from_the_replayed_scans_places_the_28_that_gmapping_has_poses_for(head_log, tmp_path):
    prefix = tmp_path / "head"
    assert main(["map", "--log", str(head_log), "--first-scans", str(SCANS), "--poses",
                 str(intel_file("intel.gfs.log.xz")), "--out", str(prefix), *QUIET]) == 0
    figures = json.loads(prefix.with_suffix(".json").read_text())
    # the head of the raw log holds an unbroken run of GMapping's scans: matched by their ranges
    assert figures["reference_match"] == "identical ranges" and "unbroken run" in figures["reference_match_detail"]
    assert figures["scans_used"] == 28 and figures["scans_without_pose"] == SCANS - 28
    assert figures["reference_stamp_offset_s"] == pytest.approx(976052857.3375, abs=0.01)  # GMapping restamped them


def test_replay_writes_a_runs_files(replayed):
    for name in ("estimate.tum", "estimate.npz", "odometry.tum", "reference.tum", "metrics.json", "config.yaml",
                 "report.png"):
        assert (replayed / name).is_file(), name
    estimate = tum_rows(replayed / "estimate.tum")
    assert len(estimate) == SCANS and len(tum_rows(replayed / "odometry.tum")) == SCANS
    arrays = np.load(replayed / "estimate.npz")
    assert set(arrays.files) == {"stamps", "poses", "covariances", "corrected", "health", "log_index"}
    assert arrays["covariances"].shape == (SCANS, 3, 3) and arrays["log_index"].tolist() == list(range(SCANS))
    np.testing.assert_array_equal(arrays["stamps"], estimate[:, 0])  # the log's own stamps
    assert estimate[0, 0] == pytest.approx(976052857.33753, abs=1e-6)
    metrics = json.loads((replayed / "metrics.json").read_text())
    assert len(tum_rows(replayed / "reference.tum")) == metrics["reference_scans_covered"] == 28
    assert {"scored_poses", "within_10cm_share", "beyond_30cm", "ate_median_m", "ate_rmse_m", "ate_max_m",
            "yaw_rmse_deg", "nees_mean", "nees_frac_below_chi2_99", "health_tracking_share", "health_uncertain_share",
            "health_lost_share", "corrections_applied", "corrections_rejected", "localizer_faults",
            "localizer_cpu_ms_median", "localizer_cpu_ms_p95", "wall_seconds", "realtime_factor", "log_seconds",
            "reference_match", "reference_stddev_m", "reference_stddev_deg", "initial_pose_source",
            "relations_estimate", "relations_reference", "relations_estimate_at_reference_scans", "seed",
            "interrupted"} <= set(metrics)
    config = yaml.safe_load((replayed / "config.yaml").read_text())
    assert config["localizer"] == "ekf-icp" and config["replay"]["score_on"] == "odd"
    assert config["replay"]["first_scans"] == SCANS and "localization" in config


def test_ekf_icp_follows_gmapping_on_the_held_out_poses(replayed):
    metrics = json.loads((replayed / "metrics.json").read_text())
    assert metrics["reference_match"] == "identical ranges" and metrics["score_on"] == "odd"
    assert metrics["scored_poses"] == 14  # the odd-numbered of the 28 GMapping poses, none in the map
    assert "carried back" in metrics["initial_pose_source"]  # GMapping starts at scan 169
    # measured: median 2.4 cm, max 4.4 cm, NEES 1.1; a broken pipeline (a mirrored fan, a wrong frame, a lost
    # filter) is off by decimetres to metres
    assert metrics["ate_median_m"] < 0.05 and metrics["ate_max_m"] < 0.15 and metrics["beyond_30cm"] == 0
    assert metrics["within_10cm_share"] == 1.0 and metrics["yaw_rmse_deg"] < 2.0
    assert 0.0 < metrics["nees_mean"] < 20.0 and metrics["localizer_faults"] == 0
    assert metrics["health_tracking_share"] > 0.8 and metrics["interrupted"] is False
    relations = metrics["relations_estimate"]
    assert relations["relations_used"] > 30 and relations["translational_mean_m"] < 0.05
    assert relations["rotational_mean_deg"] < 2.0
    assert metrics["odometry_ate_rmse_m"] > 0.5  # odometry alone drifts: the filter is doing the work


def test_the_map_at_the_reference_places_gmappings_scans_near_gmappings_poses(replayed):
    # each of the 14 scored scans registered from GMapping's own pose: the map from GMapping's other
    # poses puts it within centimetres of that pose (a mirrored fan or a map in another frame would
    # move them by decimetres, or fail to register them)
    metrics = json.loads((replayed / "metrics.json").read_text())
    assert metrics["map_at_reference_scans"] == metrics["scored_poses"] == 14
    assert metrics["map_at_reference_failed"] == 0 and metrics["map_at_reference_beyond_10cm"] == 0
    assert metrics["map_at_reference_median_m"] < 0.04 and metrics["map_at_reference_within_10cm_share"] == 1.0
    assert metrics["beyond_10cm_where_map_at_reference_is_too"] == 0


def test_the_same_seed_gives_the_same_bytes_and_config_yaml_replays_it(replayed, tmp_path):
    again = tmp_path / "again"
    assert main(["replay", "--config", str(replayed / "config.yaml"), "--out", str(again), *QUIET]) == 0
    for name in ("estimate.tum", "estimate.npz", "odometry.tum", "reference.tum", "config.yaml"):
        assert (again / name).read_bytes() == (replayed / name).read_bytes(), name


def test_the_bag_replays_like_its_carmen_log(replayed, gfs_map, tmp_path):
    """The bag holds the log's FLASER lines in stamp order with ranges cut at 20 m: GMapping's scans
    are found in it by their ranges all the same, and the estimates agree with the log's."""
    bag = tmp_path / "intel.bag"
    with lzma.open(intel_file("intel-odom-original.bag.xz")) as source, open(bag, "wb") as target:
        while block := source.read(1 << 22):
            target.write(block)
    out = tmp_path / "bag"
    assert main(["replay", str(bag), "--first-scans", str(SCANS), "--map", f"{gfs_map}.yaml", "--reference",
                 str(intel_file("intel.gfs.log.xz")), "--score-on", "odd", "--out", str(out), *QUIET]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["reference_match"] == "identical ranges" and metrics["ate_median_m"] < 0.05
    bag_reference, log_reference = tum_rows(out / "reference.tum"), tum_rows(replayed / "reference.tum")
    assert len(bag_reference) == len(log_reference)  # the same GMapping scans among the first 600
    np.testing.assert_allclose(bag_reference, log_reference, atol=1e-6)  # at the same stamps (ns vs us)
    bag_estimate, log_estimate = tum_rows(out / "estimate.tum"), tum_rows(replayed / "estimate.tum")
    at = np.isin(np.round(log_estimate[:, 0], 5), np.round(log_reference[:, 0], 5))
    at_bag = np.isin(np.round(bag_estimate[:, 0], 5), np.round(log_reference[:, 0], 5))
    apart = np.hypot(*(bag_estimate[at_bag, 1:3] - log_estimate[at, 1:3]).T)
    # scans in another order, ranges cut at 20 m, and odometry interpolated from the ODOM stream where
    # the log carries each scan's own (they differ by up to 0.5 m at its backward stamps): close, not equal
    assert np.median(apart) < 0.01 and apart.max() < 0.1


@pytest.fixture
def inputs(head_log, gfs_map, tmp_path):
    foreign = tmp_path / "foreign.tum"
    foreign.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    not_a_map = tmp_path / "not-a-map.yaml"
    not_a_map.write_text("hello: world\n")
    bad_relations = tmp_path / "bad.relations"
    bad_relations.write_text("976052857.3 976052858.3 0.1 0 0\n")
    return {"log": str(head_log), "map": f"{gfs_map}.yaml", "foreign": str(foreign), "not_a_map": str(not_a_map),
            "bad_relations": str(bad_relations),
            "gfs": str(intel_file("intel.gfs.log.xz")), "tmp": str(tmp_path)}


@pytest.mark.parametrize("argv, expected", [
    (["replay", "{tmp}/absent.log", "--map", "{map}"], "no such file"),
    (["replay", "{log}"], "--map MAP.yaml is required"),
    (["replay", "{log}", "--map", "{not_a_map}"], "not-a-map.yaml"),
    (["replay", "{log}", "--map", "{tmp}/absent.yaml"], "absent.yaml"),
    (["replay", "{log}", "--map", "{map}", "--reference", "{foreign}"], "covers none of the"),
    (["replay", "{log}", "--map", "{map}", "--reference", "{tmp}/absent.tum"], "--reference {tmp}/absent.tum: no such"),
    (["replay", "{log}", "--map", "{map}", "--scan-topic", "/scan"], "apply to ROS bags only"),
    (["replay", "{log}", "--map", "{map}", "--every", "0"], "--every"),
    (["replay", "{log}", "--map", "{map}", "--localizer", "none"], "--localizer none has nothing to replay"),
    (["replay", "{log}", "--map", "{map}", "--localizer", "nonesuch"], "unknown localizer 'nonesuch'"),
    (["replay", "{log}", "--map", "{map}", "--reference-stddev", "2"], "expected M,DEG"),
    (["replay", "{log}", "--map", "{map}", "--relations", "{bad_relations}"], "bad.relations, line 1: expected 8 numbers"),
    (["map", "--log", "{log}", "--poses", "truth", "--out", "{tmp}/out/m"], "--poses truth applies to a world's map"),
    (["map", "--log", "{log}", "--poses", "{foreign}", "--out", "{tmp}/out/m"], "covers none of the"),
    (["map", "--poses", "{foreign}", "--out", "{tmp}/out/m"], "argument --poses: invalid choice"),
    (["map", "--scans", "even", "--out", "{tmp}/out/m"], "--scans applies to a log's map"),
])
def test_a_users_mistake_is_one_line_and_writes_nothing(capsys, inputs, argv, expected):
    out = Path(inputs["tmp"]) / "out"
    words = [word.format(**inputs) for word in argv]
    if words[0] == "replay":
        words += ["--out", str(out)]
    assert main([*words, *QUIET]) == 2
    assert expected.format(**inputs) in one_error_line(capsys)
    assert not out.exists() or not any(out.iterdir())


class InterruptingLocalizer:
    """Holds its initial pose and sends the process a Ctrl-C at its 50th scan."""

    def __init__(self, context):
        self.pose = np.zeros(3) if context.initial_map_T_base is None else context.initial_map_T_base
        self.steps = 0

    def reset(self, initial_map_T_base):
        pass

    def step(self, measurement):
        from duckiesim.localization.base import Estimate

        self.steps += 1
        if self.steps == 50:
            os.kill(os.getpid(), signal.SIGINT)
        return Estimate(self.pose.copy(), np.eye(3) * 0.01, False, "tracking")


def test_ctrl_c_mid_replay_leaves_whole_files_marked_interrupted(head_log, gfs_map, tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    out = tmp_path / "out"
    status = main(["replay", str(head_log), "--map", f"{gfs_map}.yaml", "--localizer",
                   "test_replay:InterruptingLocalizer", "--reference", str(intel_file("intel.gfs.log.xz")),
                   "--out", str(out), *QUIET])
    assert status == 130 and "interrupted after 50 scans" in capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and metrics["scans"] == 50
    assert len(tum_rows(out / "estimate.tum")) == 50 and np.load(out / "estimate.npz")["poses"].shape == (50, 3)


def test_rrd_draws_the_replay_with_the_reference_as_truth(head_log, gfs_map, tmp_path):
    rrd = tmp_path / "replay.rrd"
    assert main(["replay", str(head_log), "--first-scans", "250", "--map", f"{gfs_map}.yaml", "--reference",
                 str(intel_file("intel.gfs.log.xz")), "--rrd", str(rrd), *QUIET]) == 0
    from rerun.chunk import RrdReader

    paths = {str(chunk.entity_path) for chunk in RrdReader(str(rrd)).stream().to_chunks()}
    expected = {"/world/map", "/world/truth", "/world/estimate", "/world/estimate/footprint", "/world/paths/truth",
                "/world/paths/estimate", "/world/paths/odometry", "/world/scan", "/world/estimate_ellipse",
                "/errors/position/norm", "/errors/yaw/error", "/consistency/nees", "/localizer/tracking", "/health"}
    assert expected <= paths, expected - paths


def test_tum_references_match_by_the_logs_own_stamps_or_the_nearest(replayed, head_log):
    from duckiesim.logs import open_log
    from duckiesim.reference import load_reference, match_reference

    log = open_log(head_log)
    # a replay's own estimate.tum: the log's stamps (backward steps and all), scan by scan
    own = match_reference(load_reference(replayed / "estimate.tum"), log)
    assert own.method == "the log's own stamps" and own.index[:SCANS].tolist() == list(range(SCANS))
    assert (own.index[SCANS:] == -1).all()
    # reference.tum: GMapping's 28 poses at the log's stamps, found by the nearest stamp
    sparse = match_reference(load_reference(replayed / "reference.tum"), log)
    assert sparse.method == "stamps" and sparse.matched.sum() == 28


def test_a_log_map_without_poses_uses_the_front_end(head_log, tmp_path):
    prefix = tmp_path / "front-end"
    assert main(["map", "--log", str(head_log), "--first-scans", "400", "--relations", str(intel_file("relations")),
                 "--out", str(prefix), *QUIET]) == 0
    figures = json.loads(prefix.with_suffix(".json").read_text())
    assert figures["poses"].startswith("front end") and figures["scans_used"] == 400
    assert figures["front_end_failed_scans"] == 0
    relations = figures["relations"]  # the map's poses on the relations among its first 400 scans
    assert relations["relations_used"] > 5 and relations["translational_mean_m"] < 0.1


def test_far_poses_are_put_to_the_relations():
    # A trajectory that is right everywhere but where it wanders off for a second: relations of
    # the true motion agree with it near the poses a wrong reference puts far, not near its own slip.
    from duckiesim import se2
    from duckiesim.relations import Relations, relation_errors
    from duckiesim.replay import relations_at_far_poses

    stamps = np.arange(0.0, 60.0, 0.1)
    truth = np.column_stack([0.2 * stamps, np.sin(0.1 * stamps), 0.05 * stamps])
    estimate = truth.copy()
    slip = (stamps > 40.0) & (stamps < 41.0)
    estimate[slip, 0] += 0.3  # the estimate's own error, for a second
    starts = np.arange(0, len(stamps) - 10, 3)
    delta = np.array([se2.compose(se2.inverse(truth[i]), truth[i + 10]) for i in starts])
    relations = Relations(stamps[starts], stamps[starts + 10], delta)
    errors = relation_errors(stamps, estimate, relations)
    # the reference is off at 10 s and 20 s (the estimate right), the estimate at 40.5 s;
    # at 70 s no relation reaches
    far = relations_at_far_poses(np.array([10.0, 20.0, 40.5, 70.0]), errors)
    assert far == {"beyond_10cm": 4, "beyond_10cm_checked_by_relations": 3,
                   "beyond_10cm_relations_agree_with_estimate": 2}
