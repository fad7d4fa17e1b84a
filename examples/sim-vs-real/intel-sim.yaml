# The Intel Research Lab as a simulated world, driven along GMapping's corrected path, with the laser
# and odometry calibrated against the real log (README: Figures, Realism). Paths are relative to the
# repository; out/intel.yaml is the map of the real lab:
#   duckiesim map --log data/intel/intel.log.xz --poses data/intel/intel.gfs.log.xz --out out/intel
#   duckiesim run --config examples/sim-vs-real/intel-sim.yaml --localizer ekf-icp --duration 2700 --out out/sim
# The localizer gets the world's own map: the calibrated laser already carries that map's error
# against the real walls (a map the simulated laser builds would carry it twice: README).
world: out/intel.yaml
trajectory: data/intel/intel.gfs.log.xz
# a TurtleBot3-sized robot (the lab's passages are narrower than mybot's swing turning in place)
robot: tests/robots/burger_like_description/urdf/burger_like.urdf.xacro
packages: {burger_like_description: tests/robots/burger_like_description}
# the log's laser: a SICK LMS 291's fan with the effects `duckiesim calibrate` fitted on the whole
# log (the sick-lms-intel profile: duckiesim/laser_effects.py), its scans kept at the log's 5 Hz
sensor_profile: sick-lms-intel
laser_rate_hz: 5.0
on_collision: continue
# wheel odometry sized so that its errors over 30 s windows are the real log's (21.4% of the distance
# driven and 22.4% of the rotation against the log's 21.7% and 22.7%; over 3 s, 8.1% and 14.3% against
# 9.8% and 11.3%: `duckiesim calibrate ... --compare-run RUN`)
simulation:
  encoders: {noise_stddev_per_rad: 0.03, slip: 0.004, radius_scale_error: 0.07, track_error: -0.02,
             turn_slip_per_rad_s: 0.01}
