# Routes of the office world, in the map frame (see duckiesim/trajectories.py: Route).
# explore: through every room and door once, clockwise from the spawn point.
explore:
  speed: 0.35
  waypoints:
    - [0.0, -3.0]
    - [-2.67, -3.0]
    - [-5.3, -2.5]
    - [-5.3, -0.8]
    - [-5.3, 0.0]
    - [-5.3, 0.7]
    - [-4.4, 1.3]
    - [-4.4, 3.0]
    - [-2.67, 3.0]
    - [0.0, 3.9]
    - [2.67, 3.0]
    - [5.5, 3.0]
    - [5.3, 0.8]
    - [5.3, 0.0]
    - [5.3, -1.0]
    - [5.2, -3.0]
    - [4.5, -3.0]
    - [2.67, -3.0]
    - [0.0, -3.0]
