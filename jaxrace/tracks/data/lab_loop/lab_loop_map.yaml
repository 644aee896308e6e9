image: lab_loop_map.png
resolution: 0.05
origin: [-3.800000, -1.800000, 0.000000]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
