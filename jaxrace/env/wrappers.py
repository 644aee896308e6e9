"""Batched env for the trainer (fixed num_envs, one vmap) and in-jit episode statistics."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxrace.env.core import EnvParams, RaceEnv

__all__ = ["VecEnv", "episode_stats"]


class VecEnv:
    """`num_envs` copies of a RaceEnv under one vmap.

    params: one EnvParams shared by all envs (params_axes=None), or a batch whose leaves carry a
    leading num_envs axis where `params_axes` (a pytree of 0/None like EnvParams) says 0.
    Shapes: obs (N, A, 162), actions (N, A, 2), rewards (N, A), done (N,).
    """

    def __init__(self, env: RaceEnv, num_envs: int, params_axes=None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env = env
        self.num_envs = num_envs
        self.params_axes = params_axes
        self._reset = jax.vmap(env.reset, in_axes=(0, params_axes))
        self._step = jax.vmap(env.step, in_axes=(0, 0, 0, params_axes))

    @property
    def num_agents(self) -> int:
        return self.env.num_agents

    def reset(self, key: jax.Array, params: EnvParams):
        return self._reset(jax.random.split(key, self.num_envs), params)

    def step(self, key: jax.Array, state, actions: jax.Array, params: EnvParams):
        if actions.shape != (self.num_envs, self.num_agents, 2):
            raise ValueError(
                f"actions must have shape {(self.num_envs, self.num_agents, 2)}, got {actions.shape}"
            )
        return self._step(jax.random.split(key, self.num_envs), state, actions, params)


def episode_stats(info: dict, done: jax.Array) -> dict:
    """Means over the episodes that ended in this (batched) step, with their count.

    info/done as returned by VecEnv.step (leading axes (..., N) and per-car (..., N, A)).
    Computed without leaving jit; `count` is 0 when no episode ended (means are then 0).
    """
    d = done.astype(jnp.float32)
    n = d.sum()
    denom = jnp.maximum(n, 1.0)

    def mean_env(x):  # per-env quantity
        return (x * d).sum() / denom

    def mean_car(x):  # per-car quantity, averaged over cars
        return (x.mean(-1) * d).sum() / denom

    crashed = info["terminated"].astype(jnp.float32)
    return {
        "count": n,
        "return": mean_car(info["episode_return"]),
        "length": mean_env(info["episode_length"].astype(jnp.float32)),
        "laps": mean_car(info["laps"].astype(jnp.float32)),
        "lap_time": mean_car(info["lap_time"]),
        "overtakes": mean_car(info["overtakes"].astype(jnp.float32)),
        "collisions": mean_env(crashed.max(-1)),
        "wall_collisions": mean_env(info["wall_collision"].astype(jnp.float32).max(-1)),
        "car_collisions": mean_env(info["car_collision"].astype(jnp.float32).max(-1)),
        "timeouts": mean_env(info["timeout"].astype(jnp.float32).max(-1)),
    }
