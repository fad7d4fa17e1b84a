# Routes of the corridor world, in the map frame (see duckiesim/trajectories.py: Route).
# explore: 16 m down the middle of the corridor and back; no end wall is ever within 30 m.
explore:
  speed: 0.4
  waypoints:
    - [-6.0, 0.0]
    - [6.0, 0.0]
    - [7.0, 0.3]
    - [6.0, 0.0]
    - [-6.0, 0.0]
