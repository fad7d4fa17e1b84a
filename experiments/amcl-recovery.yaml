description: "amcl (nav2_amcl's defaults, random-particle recovery on) finding itself: figure8 for 120 s in the default world, kidnapped at 10 s to a random point of the path 2 m away or more, or started with no initial pose at all (particles over the whole free space)."
run:
  world: default
  trajectory: figure8
  duration: 120.0
  localizer: amcl
seeds: [0, 1, 2, 3, 4]
columns: [kidnap_recovered_after_s, localized_after_s, tracking_while_wrong_max_s, final_error_m, ate_rmse_m, ate_max_m]
variants:
  - {name: kidnapped, run: {kidnap: {at: 10.0}}}
  - {name: global-start, run: {initial_pose: unknown}}
