"""The F1TENTH car's body, the one place for its size (plain floats; numpy-free).

`jaxrace.sim.params.VehicleParams` takes its defaults from here (a sweep or randomisation may
vary them there); numpy-only code (perception, the car runtime, plots) reads these.
"""

CAR_LENGTH = 0.58  # body length (m), f1tenth_gym
CAR_WIDTH = 0.31  # body width (m), f1tenth_gym
LF = 0.15875  # CoG to front axle (m)
LR = 0.17145  # CoG to rear axle (m)
WHEELBASE = LF + LR  # 0.3302 m
