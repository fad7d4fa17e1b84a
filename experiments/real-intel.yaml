description: "Every localizer on the whole Intel Research Lab log (13,631 scans, 45 min; data/intel), scored against GMapping's 910 poses and on the 2,984 relations of Kuemmerle et al. 2009, in three maps built once: 'reference-map' from all of GMapping's poses, 'held-out' from its even poses and scored on the odd ones only (poses the map never saw), 'front-end-map' by duckiesim's graph SLAM from the raw log (`map --log` without a reference: scan matching seeded by the odometry and the loop-closing back end; its frame is the odometry's start, not GMapping's, so the errors against GMapping's poses there are mostly the frames' offset, while the relations are free of any frame). The maps go to OUT/real-intel/maps/."
replay:
  source: data/intel/intel.log.xz
  reference: data/intel/intel.gfs.log.xz
  relations: data/intel/relations
  map: &reference_map
    {from_log: data/intel/intel.log.xz, poses: data/intel/intel.gfs.log.xz, scans: all, relations: data/intel/relations}
seeds: [0]
columns: [scored_poses, ate_median_m, ate_rmse_m, ate_max_m, within_10cm_share, beyond_30cm, yaw_rmse_deg, nees_mean,
          relocalizations, health_lost_share, relations_translational_mean_m, relations_translational_std_m,
          relations_rotational_mean_deg, relations_rotational_std_deg, localizer_cpu_ms_median, localizer_cpu_ms_p95,
          wall_seconds, beyond_10cm, map_at_reference_within_10cm_share, beyond_10cm_where_map_at_reference_is_too]
# The maps from GMapping's poses take the raw log's scans at them (the same ranges as its corrected
# log's, so the same map), stamped with the raw log's times: the relations score the map's own poses
# (the 90 relations between two of GMapping's 910 scans).
# held-out: the map from GMapping's even poses, scored on its odd ones. front-end-map: the front end
# starts at the odometry's pose at the first scan, so its map frame is the odometry's: the localizer
# is told that pose (the reference's first pose is GMapping's frame, 13 cm and 6 degrees away).
variants:
  - {name: reference-map/ekf-icp, replay: {localizer: ekf-icp}}
  - {name: reference-map/ekf-icp-original, replay: {localizer: ekf-icp-original}}
  - {name: reference-map/amcl, replay: {localizer: amcl}}
  - name: held-out/ekf-icp
    replay:
      localizer: ekf-icp
      score_on: odd
      map: &even_map
        {from_log: data/intel/intel.log.xz, poses: data/intel/intel.gfs.log.xz, scans: even, relations: data/intel/relations}
  - {name: held-out/ekf-icp-original, replay: {localizer: ekf-icp-original, score_on: odd, map: *even_map}}
  - {name: held-out/amcl, replay: {localizer: amcl, score_on: odd, map: *even_map}}
  - name: front-end-map/ekf-icp
    replay:
      localizer: ekf-icp
      initial_pose: &odometry_start [0.0, 0.0, -0.002458]
      map: &front_end_map {from_log: data/intel/intel.log.xz, poses: null, relations: data/intel/relations}
  - {name: front-end-map/ekf-icp-original, replay: {localizer: ekf-icp-original, initial_pose: *odometry_start, map: *front_end_map}}
  - {name: front-end-map/amcl, replay: {localizer: amcl, initial_pose: *odometry_start, map: *front_end_map}}
