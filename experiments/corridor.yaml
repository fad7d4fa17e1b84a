description: "The corridor: 80 m of blank walls, nothing fixes the pose along the axis; 60 s of driving up and down it."
run:
  world: corridor
  trajectory: explore
  duration: 60.0
  localizer: ekf-icp
seeds: [0, 1]
