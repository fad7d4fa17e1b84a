description: "Bump: the robot drives straight into the default world's east wall at 0.2 m/s, pushes against it for 3 s while its wheels slip (the odometry runs on, about 9 cm ahead; the scans do not move), backs off for 2 s and stops. The collision is ground truth (MuJoCo's contacts, in metrics.json); the localizer must not lose itself while the odometry lies. With ideal and with real-robot encoders (duckiesim.drive.REAL_ROBOT_ENCODERS)."
run:
  world: default
  trajectory: bump
  start: [3.8, 0.0, 0.0]
  duration: 12.0
seeds: [0, 1, 2]
columns: [ate_rmse_m, ate_max_m, yaw_rmse_deg, nees_mean, collisions, collision_s, first_collision_s,
          odometry_drift_m, corrections_applied, corrections_rejected, health_lost_s]
variants:
  - {name: ideal/ekf-icp, run: {localizer: ekf-icp}}
  - {name: ideal/ekf-icp-original, run: {localizer: ekf-icp-original}}
  - {name: ideal/amcl, run: {localizer: amcl}}
  - name: real-odometry/ekf-icp
    run:
      localizer: ekf-icp
      simulation: &real_odometry
        encoders: {noise_stddev_per_rad: 0.05, slip: 0.002, radius_scale_error: 0.015, track_error: -0.02,
                   turn_slip_per_rad_s: 0.02}
  - {name: real-odometry/ekf-icp-original, run: {localizer: ekf-icp-original, simulation: *real_odometry}}
  - {name: real-odometry/amcl, run: {localizer: amcl, simulation: *real_odometry}}
