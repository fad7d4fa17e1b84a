description: "ekf-icp, the original's method and amcl (nav2_amcl's defaults) side by side in the default world: nominal (figure8 60 s), map mismatch (2 of 7 obstacles removed), a kidnapping at 10 s (60 s runs), a global start from a random point of the looping patrol route (--initial-pose unknown; the original told the map origin; 60 s), and amcl with a fixed particle count from 250 to 20,000 (nominal). Each run in a process of its own, so peak_rss_mb is that run's."
run:
  world: default
  trajectory: figure8
  duration: 60.0
seeds: [0, 1, 2]
isolate: true
columns: [ate_rmse_m, ate_max_m, yaw_rmse_deg, nees_mean, kidnap_recovered_after_s, localized_after_s,
          tracking_while_wrong_max_s, localizer_cpu_ms_median, localizer_cpu_ms_per_correction_median,
          localizer_cpu_ms_per_correction_p95, localizer_cpu_s_per_sim_s, particles_mean, peak_rss_mb]
variants:
  - {name: nominal/ekf-icp, run: {localizer: ekf-icp}}
  - {name: nominal/ekf-icp-original, run: {localizer: ekf-icp-original}}
  - {name: nominal/amcl, run: {localizer: amcl}}
  - {name: map-mismatch/ekf-icp, run: {localizer: ekf-icp, world_changes: {remove: [box_ne, cylinder_sw]}}}
  - {name: map-mismatch/ekf-icp-original, run: {localizer: ekf-icp-original, world_changes: {remove: [box_ne, cylinder_sw]}}}
  - {name: map-mismatch/amcl, run: {localizer: amcl, world_changes: {remove: [box_ne, cylinder_sw]}}}
  - {name: kidnapped/ekf-icp, run: {localizer: ekf-icp, duration: 60.0, kidnap: {at: 10.0}}}
  - {name: kidnapped/ekf-icp-original, run: {localizer: ekf-icp-original, duration: 60.0, kidnap: {at: 10.0}}}
  - {name: kidnapped/amcl, run: {localizer: amcl, duration: 60.0, kidnap: {at: 10.0}}}
  - {name: global-start/ekf-icp, run: {localizer: ekf-icp, trajectory: patrol, random_start: true, initial_pose: unknown}}
  - {name: global-start/ekf-icp-original, run: {localizer: ekf-icp-original, trajectory: patrol, random_start: true, initial_pose: [0.0, 0.0, 0.0]}}
  - {name: global-start/amcl, run: {localizer: amcl, trajectory: patrol, random_start: true, initial_pose: unknown}}
  - {name: particles-250/amcl, run: {localizer: amcl, amcl: {min_particles: 250, max_particles: 250}}}
  - {name: particles-1000/amcl, run: {localizer: amcl, amcl: {min_particles: 1000, max_particles: 1000}}}
  - {name: particles-5000/amcl, run: {localizer: amcl, amcl: {min_particles: 5000, max_particles: 5000}}}
  - {name: particles-20000/amcl, run: {localizer: amcl, amcl: {min_particles: 20000, max_particles: 20000}}}
