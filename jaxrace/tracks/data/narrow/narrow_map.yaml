image: narrow_map.png
resolution: 0.05
origin: [-25.400000, -17.600000, 0.000000]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
