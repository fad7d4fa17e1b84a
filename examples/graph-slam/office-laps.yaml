# The office world driven as a figure eight through its six rooms: west along the south rooms,
# up the west side, east along the north rooms to the middle, south through the middle door, east
# along the south rooms, up the east side, west along the north rooms and south through the middle
# door again. The middle door is crossed twice a lap, so loops close within the first lap too.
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
  - [-1.0, 2.6]
  - [0.0, 1.2]
  - [0.0, 0.0]
  - [0.0, -1.2]
  - [1.0, -2.6]
  - [2.67, -3.0]
  - [4.5, -3.0]
  - [5.2, -3.0]
  - [5.3, -1.0]
  - [5.3, 0.0]
  - [5.3, 0.8]
  - [5.5, 3.0]
  - [2.67, 3.0]
  - [1.0, 2.6]
  - [0.0, 1.2]
  - [0.0, 0.0]
  - [0.0, -1.2]
  - [-1.0, -2.6]
  - [0.0, -3.0]
