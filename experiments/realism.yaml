description: "Scenarios that tell localizers apart (issue 12): every localizer on the same seeds in the default world, figure8 60 s (fast: the 'fast' route at 1 m/s), each scenario one effect or set of them. nominal: the ideal laser and odometry (the baseline). realistic: the 'realistic' sensor profile (sweep, 5 ms latency, noise growing with range and incidence, returns fading past 80 deg and beyond 12 m at 10% reflectivity, mixed pixels, short returns, 0.05 deg jitter) with a real robot's odometry (duckiesim.drive.REAL_ROBOT_ENCODERS). crowd-5 / crowd-20: that many people walking, in no map. glass: two glass panes in no map (the beam passes, returning near normal incidence). fast: 1 m/s, turns up to 2 rad/s, the laser swept (ekf-icp and the original's method deskew by the odometry; fast-no-deskew/ekf-icp does not). low-cost-lidar: a 360-beam, 5 Hz, 3.5 m unit (the 'low-cost-360' profile). doors: the office world's explore route (98 s) with its middle doorway's sliding door shutting and opening every 9 s, in no map."
run:
  world: default
  trajectory: figure8
  duration: 60.0
seeds: [0, 1, 2]
columns: [ate_rmse_m, ate_max_m, yaw_rmse_deg, nees_mean, health_uncertain_s, health_lost_s, collisions,
          corrections_applied, corrections_rejected, corrections_skipped, localizer_cpu_ms_median]
variants:
  - {name: nominal/ekf-icp, run: {localizer: ekf-icp}}
  - {name: nominal/ekf-icp-original, run: {localizer: ekf-icp-original}}
  - {name: nominal/amcl, run: {localizer: amcl}}
  - name: realistic/ekf-icp
    run:
      localizer: ekf-icp
      sensor_profile: realistic
      simulation: &real_odometry
        encoders: {noise_stddev_per_rad: 0.05, slip: 0.002, radius_scale_error: 0.015, track_error: -0.02,
                   turn_slip_per_rad_s: 0.02}
  - {name: realistic/ekf-icp-original, run: {localizer: ekf-icp-original, sensor_profile: realistic, simulation: *real_odometry}}
  - {name: realistic/amcl, run: {localizer: amcl, sensor_profile: realistic, simulation: *real_odometry}}
  - {name: crowd-5/ekf-icp, run: {localizer: ekf-icp, world_changes: {people: {count: 5}}}}
  - {name: crowd-5/ekf-icp-original, run: {localizer: ekf-icp-original, world_changes: {people: {count: 5}}}}
  - {name: crowd-5/amcl, run: {localizer: amcl, world_changes: {people: {count: 5}}}}
  - {name: crowd-20/ekf-icp, run: {localizer: ekf-icp, world_changes: {people: {count: 20}}}}
  - {name: crowd-20/ekf-icp-original, run: {localizer: ekf-icp-original, world_changes: {people: {count: 20}}}}
  - {name: crowd-20/amcl, run: {localizer: amcl, world_changes: {people: {count: 20}}}}
  - name: glass/ekf-icp
    run:
      localizer: ekf-icp
      world_changes: &glass_panes
        add:
          - {name: glass_east, x: 2.2, y: 0.0, kind: box, size: [0.01, 1.5]}
          - {name: glass_west, x: -2.2, y: 0.0, kind: box, size: [0.01, 1.5]}
      laser_effects: &glass
        materials: [{geoms: "glass*", reflectivity: 0.9, transparent: true}]
  - {name: glass/ekf-icp-original, run: {localizer: ekf-icp-original, world_changes: *glass_panes, laser_effects: *glass}}
  - {name: glass/amcl, run: {localizer: amcl, world_changes: *glass_panes, laser_effects: *glass}}
  - {name: fast/ekf-icp, run: {localizer: ekf-icp, trajectory: fast, laser_effects: {sweep: true}}}
  - {name: fast-no-deskew/ekf-icp, run: {localizer: ekf-icp, trajectory: fast, laser_effects: {sweep: true}, localization: {deskew: false}}}
  - {name: fast/ekf-icp-original, run: {localizer: ekf-icp-original, trajectory: fast, laser_effects: {sweep: true}}}
  - {name: fast/amcl, run: {localizer: amcl, trajectory: fast, laser_effects: {sweep: true}}}
  - {name: low-cost-lidar/ekf-icp, run: {localizer: ekf-icp, sensor_profile: low-cost-360}}
  - {name: low-cost-lidar/ekf-icp-original, run: {localizer: ekf-icp-original, sensor_profile: low-cost-360}}
  - {name: low-cost-lidar/amcl, run: {localizer: amcl, sensor_profile: low-cost-360}}
  - name: doors/ekf-icp
    run:
      localizer: ekf-icp
      world: office
      trajectory: explore
      duration: 98.0
      world_changes: &middle_door
        doors: [{name: middle, x: 0.0, y: 0.0, width_m: 1.0, closed_s: 4.0, open_s: 4.0, travel_s: 1.0}]
  - {name: doors/ekf-icp-original, run: {localizer: ekf-icp-original, world: office, trajectory: explore, duration: 98.0, world_changes: *middle_door}}
  - {name: doors/amcl, run: {localizer: amcl, world: office, trajectory: explore, duration: 98.0, world_changes: *middle_door}}
