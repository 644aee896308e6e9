image: default_map.png
resolution: 0.05
origin: [-5.200000, -12.000000, 0.000000]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
