description: "Predictive validity (issue 12): every localizer on the real Intel Research Lab log (replay, scored against GMapping's 910 poses) and in the simulated lab (the same log's map from GMapping's poses as the world, a TurtleBot3-sized robot driven along GMapping's path in time, the laser and odometry calibrated against the log: examples/sim-vs-real/intel-sim.yaml), scored at the same 910 instants against the truth plus GMapping's own 2 cm of error (path_*_with_reference_error; against the bare truth: path_*). The comparison sets each simulated localizer beside its real self: the issue asks for the median error and the share within 10 cm within 30%."
replay:
  source: data/intel/intel.log.xz
  reference: data/intel/intel.gfs.log.xz
  map: &intel_map {from_log: data/intel/intel.log.xz, poses: data/intel/intel.gfs.log.xz, scans: all}
run:
  world: *intel_map
  trajectory: data/intel/intel.gfs.log.xz
  duration: 2700.0
  # the lab's passages are narrower than mybot's swing turning in place
  robot: tests/robots/burger_like_description/urdf/burger_like.urdf.xacro
  packages: {burger_like_description: tests/robots/burger_like_description}
  # the log's laser, a SICK LMS 291's fan with the effects `duckiesim calibrate` fitted on the whole
  # log (README: Realism), its scans kept at the log's 5 Hz
  sensor_profile: sick-lms-intel
  laser_rate_hz: 5.0
  on_collision: continue
  # wheel odometry sized so that its errors over 30 s windows are the real log's (21.4% of the distance
  # driven and 22.4% of the rotation against the log's 21.7% and 22.7%; over 3 s, 8.1% and 14.3% against
  # 9.8% and 11.3%: `duckiesim calibrate ... --compare-run RUN`)
  simulation:
    encoders: {noise_stddev_per_rad: 0.03, slip: 0.004, radius_scale_error: 0.07, track_error: -0.02,
               turn_slip_per_rad_s: 0.01}
seeds: [0]
columns: [scored_poses, ate_median_m, within_10cm_share, beyond_30cm, yaw_rmse_deg, health_lost_share,
          path_scored_poses, path_ate_median_m, path_within_10cm_share, path_ate_median_with_reference_error_m,
          path_within_10cm_with_reference_error_share, path_beyond_30cm, path_yaw_rmse_deg, health_lost_s,
          localizer_cpu_ms_median, wall_seconds]
compare:
  real: real
  simulated: sim
  metrics: {ate_median_m: path_ate_median_with_reference_error_m,
            within_10cm_share: path_within_10cm_with_reference_error_share}
  tolerance: 0.3
variants:
  - {name: real/ekf-icp, replay: {localizer: ekf-icp}}
  - {name: sim/ekf-icp, run: {localizer: ekf-icp}}
  - {name: real/amcl, replay: {localizer: amcl}}
  - {name: sim/amcl, run: {localizer: amcl}}
  - {name: real/ekf-icp-original, replay: {localizer: ekf-icp-original}}
  - {name: sim/ekf-icp-original, run: {localizer: ekf-icp-original}}
