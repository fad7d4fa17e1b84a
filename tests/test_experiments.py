"""Experiments: listing, validation of scenario files, summaries, and Ctrl-C between runs."""

import json

import numpy as np
import pytest
import yaml

from duckiesim import experiments
from duckiesim.cli import main

TINY = """description: two variants, two seeds, one second each
run:
  duration: 1.0
  localizer: ekf-icp
seeds: [0, 1]
variants:
  - name: plain
  - name: removed
    run:
      world_changes: {remove: [box_ne]}
"""


def test_list_names_every_shipped_scenario(capsys):
    assert main(["experiment", "--list"]) == 0
    listed = {line.split()[0] for line in capsys.readouterr().out.strip().splitlines()}
    assert {"nominal", "map-mismatch", "kidnapped", "noise-sweep", "original-vs-duckiesim", "corridor"} <= listed


def test_every_shipped_scenario_is_valid():
    for name in experiments.known_scenarios():
        scenario = experiments.load_scenario(name)
        assert scenario.runs and scenario.description


def test_unknown_scenario_lists_the_known_ones(capsys):
    assert main(["experiment", "no-such-thing"]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error.startswith("duckiesim: error: unknown scenario 'no-such-thing'") and "nominal" in error


@pytest.mark.parametrize("text, key", [
    (TINY.replace("seeds:", "seedz:"), "seedz"),
    (TINY.replace("  localizer: ekf-icp", "  localiser: ekf-icp"), "localiser"),
    (TINY.replace("remove: [box_ne]", "remove: [box_ne], paint: red"), "paint"),
    ("run: [1, 2\n", "not valid YAML"),
])
def test_malformed_scenario_exits_2_naming_file_and_key(tmp_path, capsys, text, key):
    path = tmp_path / "broken.yaml"
    path.write_text(text)
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(path) in error and key in error
    assert not (tmp_path / "out").exists()


def test_a_scenario_writes_every_run_and_a_summary(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "out" / "tiny" / "summary.json").read_text())
    assert [(row["variant"], row["seed"]) for row in summary["runs"]] == [
        ("plain", 0), ("plain", 1), ("removed", 0), ("removed", 1)]
    for row in summary["runs"]:
        assert 0 < row["ate_rmse_m"] < 0.03
        assert (tmp_path / "out" / "tiny" / row["variant"] / f"seed{row['seed']}" / "estimate.tum").is_file()
    markdown = (tmp_path / "out" / "tiny" / "summary.md").read_text()
    assert "| plain | 0 |" in markdown and "| removed | 2 |" in markdown


def test_ctrl_c_keeps_finished_runs_whole_and_exits_nonzero(tmp_path, capsys, monkeypatch):
    import duckiesim.runner as run_module

    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    real_run, calls = run_module.run, []  # experiments call duckiesim.runner.run

    def run_then_interrupt(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_run(*args, **kwargs)

    monkeypatch.setattr(run_module, "run", run_then_interrupt)  # seen in this process only: --workers 1
    code = main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress", "--workers", "1"])
    assert code == 130
    assert "finished runs' files are whole in" in capsys.readouterr().err
    first = tmp_path / "out" / "tiny" / "plain" / "seed0"
    assert json.loads((first / "metrics.json").read_text())["scans"] == 40
    summary = json.loads((tmp_path / "out" / "tiny" / "summary.json").read_text())
    assert summary["interrupted"] and len(summary["runs"]) == 1


REPLAY = """description: the Intel log's first 600 scans, in a map from GMapping's poses and in the front end's
replay:
  source: data/intel/intel.log.xz
  reference: data/intel/intel.gfs.log.xz
  relations: data/intel/relations
  first_scans: 600
  map: {from_log: data/intel/intel.gfs.log.xz, poses: data/intel/intel.gfs.log.xz, scans: even}
variants:
  - {name: held-out/ekf-icp, replay: {localizer: ekf-icp, score_on: odd}}
  - {name: held-out/ekf-icp-original, replay: {localizer: ekf-icp-original, score_on: odd}}
  - name: front-end/ekf-icp
    replay:
      localizer: ekf-icp
      initial_pose: [0.0, 0.0, -0.002458]
      map: {from_log: data/intel/intel.log.xz, poses: null, first_scans: 600}
"""


@pytest.fixture
def intel_data():
    from duckiesim import resources

    root = resources.checkout_dir()
    if root is None or not (root / "data" / "intel" / "intel.gfs.log.xz").is_file():
        pytest.skip("no checkout with data/intel")
    return root / "data" / "intel"


def test_a_replay_scenario_builds_each_map_once_and_replays_every_variant(tmp_path, intel_data):
    import itertools
    import lzma

    path = tmp_path / "short-intel.yaml"
    path.write_text(REPLAY)
    scenario = experiments.load_scenario(str(path))
    assert scenario.kind == "replay" and [run.seed for run in scenario.runs] == [0, 0, 0]
    assert [log_map.name for log_map in scenario.log_maps] == ["intel.gfs-even", "intel-front-end-first600"]
    assert scenario.runs[2].log_map == "intel-front-end-first600"
    assert scenario.runs[0].replay.source == str(intel_data / "intel.log.xz")  # data/... in the checkout
    # run on the raw log's first 2,000 lines (671 scans) as a plain file: each replay reads its log whole
    head = tmp_path / "intel.log"
    with lzma.open(intel_data / "intel.log.xz", "rt", encoding="latin-1") as source, open(head, "w") as target:
        target.writelines(itertools.islice(source, 2000))
    path.write_text(REPLAY.replace("data/intel/intel.log.xz", str(head)))
    out = tmp_path / "out"
    assert main(["experiment", str(path), "--out", str(out), "--no-progress"]) == 0
    folder = out / "short-intel"
    summary = json.loads((folder / "summary.json").read_text())
    assert set(summary["maps"]) == {"intel.gfs-even", "intel-front-end-first600"}
    for name, entry in summary["maps"].items():
        assert (folder / "maps" / f"{name}.yaml").is_file() and entry["scans_used"] > 0
    rows = {row["variant"]: row for row in summary["runs"]}
    assert [rows[name]["map"] for name in rows] == ["intel.gfs-even", "intel.gfs-even", "intel-front-end-first600"]
    held_out = rows["held-out/ekf-icp"]
    assert 10 <= held_out["scored_poses"] <= 20  # GMapping's odd poses among the first 600 scans
    assert held_out["within_10cm_share"] >= 0.9 and held_out["ate_median_m"] < 0.05
    assert held_out["relations_translational_mean_m"] < 0.1 and held_out["relations_rotational_std_deg"] is not None
    assert "relocalizations" in held_out and held_out["wall_seconds"] > 0
    metrics = json.loads((folder / "held-out" / "ekf-icp" / "seed0" / "metrics.json").read_text())
    assert metrics["score_on"] == "odd" and metrics["scans"] == 600
    assert metrics["map"] == str(folder / "maps" / "intel.gfs-even.yaml")
    markdown = (folder / "summary.md").read_text()
    assert "| held-out/ekf-icp | 0 |" in markdown
    assert "| intel-front-end-first600 | intel.log | front end |" in markdown


@pytest.mark.parametrize("change, expected", [
    (("  first_scans: 600\n", "  first_scans: 600\n  duration: 5.0\n"), "replay: unknown key 'duration'"),
    (("scans: even}", "scans: even, cells: 2}"), "replay: map: unknown key 'cells'"),
    (("{name: held-out/ekf-icp-original, replay:", "{name: held-out/ekf-icp-original, run: {duration: 1.0}, replay:"),
     "a replay scenario's variant sets 'replay', not 'run'"),
    (("description:", "run: {duration: 1.0}\ndescription:"), "'run' is given but no variant sets 'run'"),
    (("{localizer: ekf-icp, score_on: odd}", "{localizer: ekf-icp, score_on: both}"), "score_on"),
    (("data/intel/relations", "data/intel/no-such-file"), "replay: relations: data/intel/no-such-file not found"),
])
def test_a_malformed_replay_scenario_is_one_line_naming_the_file(tmp_path, capsys, intel_data, change, expected):
    path = tmp_path / "broken.yaml"
    path.write_text(REPLAY.replace(*change))
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and str(path) in lines[0] and expected in lines[0], lines
    assert not (tmp_path / "out").exists()


def test_relative_data_paths_without_a_checkout_say_where_the_data_ship(tmp_path, capsys, monkeypatch):
    from duckiesim import resources

    monkeypatch.setattr(resources, "checkout_dir", lambda: None)
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "elsewhere.yaml"
    path.write_text(REPLAY)
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert "data/intel/intel.log.xz not found" in error and "checkout" in error and "installed package" in error


def test_a_file_where_the_maps_folder_goes_is_an_error_before_anything_runs(tmp_path, capsys, intel_data):
    path = tmp_path / "short-intel.yaml"
    path.write_text(REPLAY)
    (tmp_path / "out" / "short-intel").mkdir(parents=True)
    (tmp_path / "out" / "short-intel" / "maps").write_text("not a folder")
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "maps" in capsys.readouterr().err.strip().splitlines()[-1]


SIM_VS_REAL = """description: the Intel lab's first minute, real (a replay) and simulated (a run in the log's map as the world)
replay:
  source: data/intel/intel.log.xz
  reference: data/intel/intel.gfs.log.xz
  first_scans: 300
  map: &lab {from_log: data/intel/intel.log.xz, poses: data/intel/intel.gfs.log.xz, first_scans: 2000}
run:
  world: *lab
  trajectory: data/intel/intel.gfs.log.xz
  duration: 20.0
  robot: tests/robots/burger_like_description/urdf/burger_like.urdf.xacro
  packages: {burger_like_description: tests/robots/burger_like_description}
  sensor_profile: sick-lms
  laser_rate_hz: 5.0
  on_collision: continue
columns: [scored_poses, ate_median_m, within_10cm_share, path_scored_poses, path_ate_median_m,
          path_ate_median_with_reference_error_m, path_within_10cm_with_reference_error_share]
compare:
  real: real
  simulated: sim
  metrics: {ate_median_m: path_ate_median_with_reference_error_m,
            within_10cm_share: path_within_10cm_with_reference_error_share}
variants:
  - {name: real/ekf-icp, replay: {localizer: ekf-icp}}
  - {name: sim/ekf-icp, run: {localizer: ekf-icp}}
"""


def test_a_simulated_run_in_a_logs_map_is_set_beside_the_real_replay(tmp_path, intel_data):
    """One scenario with both a replay and a run: the map built from the log once, the run's world
    that map, the run scored at GMapping's instants within its 20 s, the comparison the two rows'."""
    from duckiesim.reference import load_reference
    from duckiesim.tum import read_tum

    path = tmp_path / "sim-vs-real-short.yaml"
    path.write_text(SIM_VS_REAL)
    scenario = experiments.load_scenario(str(path))
    assert scenario.kind == "mixed" and len(scenario.log_maps) == 1
    real, simulated = scenario.runs
    assert real.log_map == simulated.log_world == scenario.log_maps[0].name
    assert simulated.config.trajectory == str(intel_data / "intel.gfs.log.xz")  # data/... in the checkout
    out = tmp_path / "out"
    assert main(["experiment", str(path), "--out", str(out), "--no-progress", "--workers", "1"]) == 0
    folder = out / "sim-vs-real-short"
    summary = json.loads((folder / "summary.json").read_text())
    rows = {row["variant"]: row for row in summary["runs"]}
    run_metrics = json.loads((folder / "sim" / "ekf-icp" / "seed0" / "metrics.json").read_text())
    run_config = yaml.safe_load((folder / "sim" / "ekf-icp" / "seed0" / "config.yaml").read_text())
    assert run_config["world"] == str(folder / "maps" / f"{scenario.log_maps[0].name}.yaml")
    assert rows["sim/ekf-icp"]["world"] == scenario.log_maps[0].name
    reference = load_reference(intel_data / "intel.gfs.log.xz")
    instants = reference.stamps - reference.stamps[0]  # the run's scans are 0.2 s apart: each instant within
    stamps, _ = read_tum(folder / "sim" / "ekf-icp" / "seed0" / "estimate.tum")  # the run's span has one 0.1 s near
    within = np.sum((instants >= stamps[0] - 0.1) & (instants <= stamps[-1] + 0.1))
    assert rows["sim/ekf-icp"]["path_scored_poses"] == within > 3
    assert rows["sim/ekf-icp"]["path_ate_median_m"] < 0.05 and rows["real/ekf-icp"]["ate_median_m"] < 0.05
    comparison = {entry["real_column"]: entry for entry in summary["comparison"]}
    median = comparison["ate_median_m"]
    assert median["real"] == rows["real/ekf-icp"]["ate_median_m"]
    assert median["simulated"] == rows["sim/ekf-icp"]["path_ate_median_with_reference_error_m"]
    assert median["relative_difference"] == pytest.approx((median["simulated"] - median["real"]) / median["real"])
    assert median["within_tolerance"] == (abs(median["relative_difference"]) <= 0.3)
    assert "Simulated against real" in (folder / "summary.md").read_text()


@pytest.mark.parametrize("change, expected", [
    (("  - {name: sim/ekf-icp, run: {localizer: ekf-icp}}", "  - {name: sim/ekf-icp}"), "variant sets one of them"),
    (("  - {name: sim/ekf-icp, run: {localizer: ekf-icp}}", "  - {name: sim/ekf-icp, run: {world: {from_log: "
      "data/intel/intel.log.xz, cells: 3}}}"), "run: world: unknown key 'cells'"),
    (("simulated: sim", "simulated: simulation"), "no variant simulation/NAME has a real/NAME"),
    (("within_10cm_share: path", "health_lost_s: path"), "'health_lost_s' is not one of the scenario's columns"),
    (("  real: real\n", "  real: real\n  colour: red\n"), "compare: unknown key 'colour'"),
    (("trajectory: data/intel/intel.gfs.log.xz", "trajectory: data/intel/no-such.log.xz"),
     "run: trajectory: data/intel/no-such.log.xz not found"),
])
def test_a_malformed_sim_vs_real_scenario_is_one_line_naming_the_file(tmp_path, capsys, intel_data, change, expected):
    path = tmp_path / "broken.yaml"
    assert change[0] in SIM_VS_REAL
    path.write_text(SIM_VS_REAL.replace(*change))
    assert main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and str(path) in lines[0] and expected in lines[0], lines
    assert not (tmp_path / "out").exists()
