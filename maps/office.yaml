image: office.pgm
mode: trinary
resolution: 0.02
origin: [-8.239999999999998, -6.239999999999998, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
