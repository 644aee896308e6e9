"""Training: config, networks, policy, PPO, checkpoints, sweeps, export."""
