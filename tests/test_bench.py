"""`duckiesim bench --quick` measures every figure it promises (no timing is asserted)."""

import json

from duckiesim.cli import main


def test_bench_writes_all_figures(tmp_path, capsys):
    assert main(["bench", "--quick", "--json", str(tmp_path / "bench.json")]) == 0
    figures = json.loads((tmp_path / "bench.json").read_text())
    for key in ("laser_vs_raw_ratio", "python_loop_vs_raw_ratio", "physics_step_us", "run_none_realtime_factor",
                "localize_us_median", "localize_us_p95", "run_ekf_icp_realtime_factor", "map_default_wall_seconds",
                "localize_amcl_us_median", "localize_ekf_icp_original_us_p95", "run_amcl_realtime_factor",
                "amcl_over_ekf_icp_us_median", "amcl_over_ekf_icp_cpu_per_sim_s", "localize_amcl_cpu_s_per_sim_s",
                "amcl_update_over_ekf_icp_update", "localize_amcl_cpu_ms_per_correction_median",
                "map_grid_update_us_per_scan", "map_front_end_us_per_scan",
                "global_search_office_s_median", "global_search_office_s_max"):
        assert figures[key] > 0, key
    assert figures["beams"] == 720
    assert "laser_vs_raw_ratio" in capsys.readouterr().out
