# `duckiesim map --config examples/graph-slam/office-bad-odometry.yaml --out OUT`: the office world
# mapped over two laps with odometry worse than a real robot's (duckiesim/drive.py's
# REAL_ROBOT_ENCODERS, with scale, track and noise raised) so that the front end alone drifts
# metres; OUT.json's back_end section gives the front end alone (front_end_only_*) beside the map's
# poses after the back end (ate_rmse_m). Paths are relative to where duckiesim runs.
world: office
duration: 200
trajectory: examples/graph-slam/office-laps.yaml
simulation:
  encoders: {noise_stddev_per_rad: 0.07, slip: 0.003, radius_scale_error: 0.05, track_error: -0.03, turn_slip_per_rad_s: 0.03}
mapping:
  front_end: {local_map_keyframes: 40}
