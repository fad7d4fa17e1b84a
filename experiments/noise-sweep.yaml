description: "Laser range noise from 0.005 to 0.05 m (the seed's is 0.01), and encoder noise with a slip bias."
run:
  world: default
  trajectory: figure8
  duration: 30.0
  localizer: ekf-icp
seeds: [0, 1]
variants:
  - {name: laser-0.005, run: {robot_args: {laser_stddev: "0.005"}}}
  - {name: laser-0.01, run: {robot_args: {laser_stddev: "0.01"}}}
  - {name: laser-0.02, run: {robot_args: {laser_stddev: "0.02"}}}
  - {name: laser-0.05, run: {robot_args: {laser_stddev: "0.05"}}}
  - name: encoders-noisy
    run:
      simulation:
        encoders: {noise_stddev_per_rad: 0.01, slip: 0.01}
