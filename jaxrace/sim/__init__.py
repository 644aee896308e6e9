"""The simulator core in pure JAX: vehicle params, dynamics, LiDAR, collisions."""
