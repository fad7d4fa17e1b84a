description: "The original's method (ekf-icp-seed: cmd_vel prediction, Q = I, R = scale x fitness) against duckiesim's ekf-icp on the same runs: default world, shipped map, figure8, 120 s."
run:
  world: default
  trajectory: figure8
  duration: 120.0
seeds: [0, 1, 2, 3, 4]
variants:
  - {name: ekf-icp-seed, run: {localizer: ekf-icp-seed}}
  - {name: ekf-icp, run: {localizer: ekf-icp}}
