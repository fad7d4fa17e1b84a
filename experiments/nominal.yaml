description: "The original's first experiment: localization on the shipped map of the default world (figure8, 60 s)."
run:
  world: default
  trajectory: figure8
  duration: 60.0
  localizer: ekf-icp
seeds: [0, 1, 2]
