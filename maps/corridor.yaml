image: corridor.pgm
mode: trinary
resolution: 0.02
origin: [-18.08, -1.2399999999999984, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
