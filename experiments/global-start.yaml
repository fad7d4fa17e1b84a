description: "Start anywhere: 40 random starts on the explore routes of the default and office worlds, the localizer told nothing (--initial-pose unknown); beside it the original's method, which had to assume the map origin."
run:
  duration: 5.0
  trajectory: explore
  random_start: true
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
columns: [localized_after_s, tracking_while_wrong_max_s, relocalizations, ate_rmse_m, ate_max_m]
variants:
  - {name: default/ekf-icp, run: {world: default, localizer: ekf-icp, initial_pose: unknown}}
  - {name: default/ekf-icp-original, run: {world: default, localizer: ekf-icp-original, initial_pose: [0.0, 0.0, 0.0]}}
  - {name: office/ekf-icp, run: {world: office, localizer: ekf-icp, initial_pose: unknown}}
  - {name: office/ekf-icp-original, run: {world: office, localizer: ekf-icp-original, initial_pose: [0.0, 0.0, 0.0]}}
