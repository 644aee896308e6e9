image: varying_map.png
resolution: 0.05
origin: [-27.600000, -16.400000, 0.000000]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
