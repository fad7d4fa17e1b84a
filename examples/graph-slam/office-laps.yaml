# The office world's explore route (worlds/office.routes.yaml), driven in a loop: every room is
# seen again on the second lap, so loops close.
speed: 0.35
loop: true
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
