description: "The original's method (ekf-icp-original: cmd_vel prediction, Q = I, R = scale x fitness), duckiesim's ekf-icp and the amcl baseline (nav2_amcl's defaults) on the same runs: default world, shipped map, figure8, 120 s."
run:
  world: default
  trajectory: figure8
  duration: 120.0
seeds: [0, 1, 2, 3, 4]
columns: [ate_rmse_m, ate_max_m, yaw_rmse_deg, nees_mean, nees_frac_below_chi2_99, corrections_applied,
          corrections_rejected, localizer_cpu_ms_median, localizer_cpu_ms_per_correction_median,
          localizer_cpu_ms_per_correction_p95, localizer_cpu_s_per_sim_s, realtime_factor]
variants:
  - {name: ekf-icp-original, run: {localizer: ekf-icp-original}}
  - {name: ekf-icp, run: {localizer: ekf-icp}}
  - {name: amcl, run: {localizer: amcl}}
