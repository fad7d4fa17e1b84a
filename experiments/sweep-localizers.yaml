description: "A grid sweep: encoder noise x map mismatch x localizer (default world, figure8 30 s, seeds 0-1); mean and 95% CI per cell, summary.png."
run:
  world: default
  trajectory: figure8
  duration: 30.0
seeds: [0, 1]
variants:
  - {name: ekf-icp, run: {localizer: ekf-icp}}
  - {name: ekf-icp-original, run: {localizer: ekf-icp-original}}
  - {name: amcl, run: {localizer: amcl}}
sweep:
  grid:
    simulation.encoders.noise_stddev_per_rad: [0.0, 0.05]
    world_changes.remove: [[], [box_ne, cylinder_sw]]
  plot: [ate_rmse_m, nees_mean]
