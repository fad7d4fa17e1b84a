# Routes of the default world, in the map frame (see duckiesim/trajectories.py: Route).
# explore: a counter-clockwise loop, a clockwise loop and a pass through the middle, keeping at
# least 0.5 m between the robot's centre and any surface.
explore:
  speed: 0.35
  waypoints:
    - [0.0, 0.0]
    - [3.6, -0.6]
    - [4.1, 0.8]
    - [3.7, 1.3]
    - [1.6, 1.3]
    - [0.0, 2.5]
    - [-1.8, 2.6]
    - [-2.6, 1.4]
    - [-3.3, 1.0]
    - [-3.4, -1.0]
    - [-3.2, -1.6]
    - [-1.8, -2.2]
    - [-1.2, -2.2]
    - [1.0, -2.9]
    - [2.4, -2.0]
    - [4.2, -1.8]
    - [4.3, -0.6]
    - [1.5, -0.8]
    - [-1.5, -1.0]
    - [-2.6, 0.2]
    - [-1.0, 1.0]
    - [1.0, 0.6]
    - [2.2, 0.0]
# patrol: the explore route driven round and round (for runs longer than one lap).
patrol:
  speed: 0.35
  loop: true
  waypoints:
    - [0.0, 0.0]
    - [3.6, -0.6]
    - [4.1, 0.8]
    - [3.7, 1.3]
    - [1.6, 1.3]
    - [0.0, 2.5]
    - [-1.8, 2.6]
    - [-2.6, 1.4]
    - [-3.3, 1.0]
    - [-3.4, -1.0]
    - [-3.2, -1.6]
    - [-1.8, -2.2]
    - [-1.2, -2.2]
    - [1.0, -2.9]
    - [2.4, -2.0]
    - [4.2, -1.8]
    - [4.3, -0.6]
    - [1.5, -0.8]
    - [-1.5, -1.0]
    - [-2.6, 0.2]
    - [-1.0, 1.0]
    - [1.0, 0.6]
    - [2.2, 0.0]
# fast: the patrol at 1 m/s with turns of up to 2 rad/s (a scan's sweep then moves the laser 1.25 cm
# and turns it 1.4 deg: the motion distortion a deskew must remove).
fast:
  speed: 1.0
  max_turn_rate: 2.0
  lookahead: 0.6
  loop: true
  waypoints:
    - [0.0, 0.0]
    - [3.6, -0.6]
    - [4.1, 0.8]
    - [3.7, 1.3]
    - [1.6, 1.3]
    - [0.0, 2.5]
    - [-1.8, 2.6]
    - [-2.6, 1.4]
    - [-3.3, 1.0]
    - [-3.4, -1.0]
    - [-3.2, -1.6]
    - [-1.8, -2.2]
    - [-1.2, -2.2]
    - [1.0, -2.9]
    - [2.4, -2.0]
    - [4.2, -1.8]
    - [4.3, -0.6]
    - [1.5, -0.8]
    - [-1.5, -1.0]
    - [-2.6, 0.2]
    - [-1.0, 1.0]
    - [1.0, 0.6]
    - [2.2, 0.0]
