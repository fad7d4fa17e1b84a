description: "The original's third experiment: at 10 s the robot is carried to a random point of its path at least 2 m away, without telling the filter. 40 trials over the default and office worlds; duckiesim's ekf-icp (which notices and relocalizes) beside the original's method."
run:
  duration: 16.0
  kidnap: {at: 10.0}
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
columns: [kidnap_error_before_m, kidnap_error_peak_m, kidnap_noticed_after_s, kidnap_recovered_after_s,
          tracking_while_wrong_max_s, final_error_m, relocalizations, ate_rmse_m]
variants:
  - {name: default/ekf-icp, run: {world: default, trajectory: figure8, localizer: ekf-icp}}
  - {name: default/ekf-icp-original, run: {world: default, trajectory: figure8, localizer: ekf-icp-original}}
  - {name: office/ekf-icp, run: {world: office, trajectory: explore, localizer: ekf-icp}}
  - {name: office/ekf-icp-original, run: {world: office, trajectory: explore, localizer: ekf-icp-original}}
