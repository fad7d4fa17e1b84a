# `duckiesim map --config examples/graph-slam/office-bad-odometry.yaml --out OUT`: the office world
# mapped over two laps of a figure eight with odometry far worse than a real robot's
# (duckiesim/drive.py's REAL_ROBOT_ENCODERS, every term raised: its yaw is 2-10 deg off between two
# scans) so that the front end alone loses its way now and then and drifts about a metre; OUT.json's
# back_end section gives the front end's chain alone (front_end_only_*) beside the map's poses after
# the back end (ate_rmse_m); add `back_end: {enabled: false}` under `mapping` for the front end
# alone. Paths are relative to where duckiesim runs.
world: office
duration: 260
trajectory: examples/graph-slam/office-laps.yaml
simulation:
  encoders: {noise_stddev_per_rad: 0.15, slip: 0.01, radius_scale_error: 0.08, track_error: -0.05, turn_slip_per_rad_s: 0.05}
mapping:
  front_end: {local_map_keyframes: 40}
