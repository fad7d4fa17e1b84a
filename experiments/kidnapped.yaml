description: "The original's third experiment: at 20 s the robot is moved 2.6 m away and turned, without telling the filter; the table says whether and when the error came back under 5 cm."
run:
  world: default
  trajectory: figure8
  duration: 40.0
  localizer: ekf-icp
  kidnap: {at: 20.0, to: [2.0, -1.5, 1.5]}
seeds: [0, 1, 2]
variants:
  - name: ekf-icp
  - name: ekf-icp-seed
    run: {localizer: ekf-icp-seed}
