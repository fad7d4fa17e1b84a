"""`duckiesim bench --quick` measures every figure it promises (no timing is asserted)."""

import json
import math

from duckiesim.bench import BENCH_LOCALIZERS, REPLAY_QUICK_SCANS
from duckiesim.cli import main

REPLAY_FIGURES = ("cpu_us_median", "cpu_us_p95", "cpu_ms_per_correction_median", "scans_per_cpu_s",
                  "over_sim_cpu_median", "over_sim_cpu_p95", "over_sim_cpu_per_correction", "wall_seconds",
                  "full_log_cpu_s", "full_log_wall_s")


def test_bench_writes_all_figures(tmp_path, capsys):
    assert main(["bench", "--quick", "--json", str(tmp_path / "bench.json")]) == 0
    figures = json.loads((tmp_path / "bench.json").read_text())
    for key in ("laser_vs_raw_ratio", "python_loop_vs_raw_ratio", "physics_step_us", "run_none_realtime_factor",
                "localize_us_median", "localize_us_p95", "run_ekf_icp_realtime_factor", "map_default_wall_seconds",
                "localize_amcl_us_median", "localize_ekf_icp_original_us_p95", "run_amcl_realtime_factor",
                "amcl_over_ekf_icp_us_median", "amcl_over_ekf_icp_cpu_per_sim_s", "localize_amcl_cpu_s_per_sim_s",
                "amcl_update_over_ekf_icp_update", "localize_amcl_cpu_ms_per_correction_median",
                "map_grid_update_us_per_scan", "map_front_end_us_per_scan", "map_default_scan_matching_us_per_scan",
                "map_default_ms_per_closure_search", "map_default_nodes",
                "global_search_office_s_median", "global_search_office_s_max"):
        assert figures[key] > 0, key
    assert figures["beams"] == 720
    if "map_intel" not in figures:  # the Intel log's graph SLAM, when the data is there
        assert figures["map_intel_scans"] > 0 and figures["map_intel_over_realtime"] > 0
        for part in ("scan_matching", "closure_search"):
            assert figures[f"map_intel_{part}_us_per_scan"] > 0, part
        # optimized as closures arrive: the log's first scans may close none
        assert (figures["map_intel_optimization_us_per_scan"] > 0) == (figures["map_intel_closures_accepted"] > 0)
    out = capsys.readouterr().out
    assert "laser_vs_raw_ratio" in out
    assert figures["global_search_50x30m_s_median"] > 0 and figures["global_search_50x30m_found_share"] > 0
    # the table of scan time against geoms: every building's scans exact, each costlier than the default's
    assert "| geoms (as boxes) |" in out and "| 2,800 |" in out
    for geoms in (250, 2800):
        assert figures[f"scan_cost_{geoms}_geoms_boxes_max_range_error_m"] < 1e-3
        assert figures[f"scan_cost_{geoms}_geoms_boxes_us"] > figures["scan_cost_default_us"] > 0
    # a real building as the world (the Intel lab's map): driven without a collision, localized on
    # the map it was made from as exactly as the issue asks (5 mm)
    if "building_intel" not in figures:
        assert figures["building_intel_geoms"] > 3000 and figures["building_intel_collisions"] == 0
        for key in ("building_intel_run_none_realtime_factor", "building_intel_run_ekf_icp_realtime_factor",
                    "building_intel_localize_ekf_icp_us_median", "building_intel_localize_ekf_icp_us_p95"):
            assert math.isfinite(figures[key]) and figures[key] > 0, key
        assert figures["building_intel_ekf_icp_ate_rmse_m"] < 0.005
        assert 0.5 < figures["building_intel_ekf_icp_nees_mean"] < 6.0

    # the per-scan budget of ekf-icp, stage by stage, adding up to its total; every scan corrected
    # (the nearest-surface lookups are inside the compiled refinement, hence in gauss_newton, with numba)
    assert figures["stage_nearest_surface_lookup_us_per_scan"] >= 0.0
    stages = [f"stage_{stage}_us_per_scan" for stage in
              ("scan_to_points", "prediction", "registration_setup", "gauss_newton",
               "covariance_and_judging", "ekf_update", "health_and_see_through", "localizer_glue")]
    for key in stages + ["stage_laser_us_per_scan", "stage_physics_us_per_scan", "stage_logging_us_per_scan",
                         "stage_driver_us_per_scan", "localize_ekf_icp_over_multiray_raw_median"]:
        assert math.isfinite(figures[key]) and figures[key] > 0, key
        assert key in out
    localizer_stages = [key for key in figures if key.startswith("stage_") and key.endswith("_us_per_scan")
                        and key.split("stage_")[1].split("_us_per_scan")[0] in
                        {"scan_to_points", "prediction", "registration_setup", "coarse_alignment",
                         "nearest_surface_lookup", "gauss_newton", "covariance_and_judging", "ekf_update",
                         "health_and_see_through", "localizer_glue", "recovery"}]
    assert math.isclose(sum(figures[key] for key in localizer_stages), figures["stage_localizer_total_us_per_scan"])
    assert figures["stage_run_corrections_applied"] == figures["stage_run_scans"] == 400
    # the office world and a world made from a 0.05 m map
    for world, resolution in (("office", 0.02), ("map005", 0.05)):
        assert figures[f"world_{world}_map_resolution_m"] == resolution
        assert figures[f"world_{world}_surface_lookup"] == "table"
        for figure in ("localize_ekf_icp_us_median", "localize_ekf_icp_us_p95", "run_ekf_icp_realtime_factor"):
            assert math.isfinite(figures[f"world_{world}_{figure}"]) and figures[f"world_{world}_{figure}"] > 0
        assert figures[f"world_{world}_scans"] == 400 and figures[f"world_{world}_ekf_icp_corrections_applied"] > 300

    # the real log (in the repository: data/intel/): its first 2,000 scans with each localizer
    assert figures["replay_intel_scans"] == REPLAY_QUICK_SCANS
    assert figures["replay_intel_scans_in_log"] == 13631 and figures["replay_intel_beams"] == 180
    assert math.isfinite(figures["replay_intel_map_wall_seconds"]) and figures["replay_intel_map_wall_seconds"] > 0
    for name in BENCH_LOCALIZERS:
        key = name.replace("-", "_")
        for figure in ("cpu_us_median", "cpu_us_p95"):
            assert math.isfinite(figures[f"localize_{key}_{figure}"]) and figures[f"localize_{key}_{figure}"] > 0
        replay = {figure: figures[f"replay_intel_{key}_{figure}"] for figure in REPLAY_FIGURES}
        for figure, value in replay.items():
            assert math.isfinite(value) and value > 0, (name, figure, value)
            assert f"replay_intel_{key}_{figure}" in out
        assert replay["cpu_us_p95"] >= replay["cpu_us_median"]
        # consistent with each other, whatever the machine's speed
        assert math.isclose(replay["over_sim_cpu_median"],
                            replay["cpu_us_median"] / figures[f"localize_{key}_cpu_us_median"])
        assert math.isclose(replay["full_log_cpu_s"], 13631 / replay["scans_per_cpu_s"])
        assert math.isclose(replay["full_log_wall_s"], replay["wall_seconds"] * 13631 / REPLAY_QUICK_SCANS)
        assert 0.0 <= figures[f"replay_intel_{key}_within_10cm_share"] <= 1.0
