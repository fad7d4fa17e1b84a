description: "The original's second experiment: the world differs from its map. 'removed': 2 of the 7 obstacles (about 30%) taken out of the world, kept in the map; 'unexpected': 3 boxes the map does not have."
run:
  world: default
  trajectory: figure8
  duration: 60.0
  localizer: ekf-icp
seeds: [0, 1, 2]
variants:
  - name: removed
    run:
      world_changes:
        remove: [box_ne, cylinder_sw]
  - name: unexpected
    run:
      world_changes:
        add:
          - {name: crate_a, x: 2.2, y: 0.6, size: [0.25, 0.2]}
          - {name: crate_b, x: -2.0, y: -1.6, size: [0.3, 0.3], yaw: 0.4}
          - {name: bin_c, x: -1.9, y: 1.9, kind: cylinder, size: [0.2, 0.2]}
