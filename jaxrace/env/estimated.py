"""The opponent estimator inside the env: jax.numpy bindings of the pure
:func:`jaxrace.perception.estimator.estimator_step`, the very code the car and the evaluation
run in numpy (one implementation; here its randomness comes from a PRNG key).

    cfg = EstimatorConfig()                      # static (SIM_SETTINGS, SIM_SENSORS)
    es = init(cfg)                               # one estimator; jax.vmap for a batch
    es, pose_w, vel_b, ok = step(es, t, scan, ego_pose, ego_vel, opp_pose, key, cfg, route)

``RaceEnv(EnvConfig(opponent_state="estimated"))`` runs it per (env, car) after every step and
builds the observation's opponent slots from it (:class:`OpponentTrack`). Units and frames as
in :func:`~jaxrace.perception.estimator.estimator_step`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxrace.perception import camera, ukf
from jaxrace.perception.estimator import (
    DEFAULT_CONFIG,
    EstimatorConfig,
    EstimatorNoise,
    EstimatorState,
    estimator_step,
    init_estimator,
)

__all__ = ["OpponentTrack", "draw_noise", "init", "init_track", "step", "track_route"]


class OpponentTrack(NamedTuple):
    """What the env carries per car for ``opponent_state="estimated"`` (leaves (A, ...)):
    the estimator ``est`` and the race gap as the car's observation builder tracks it from
    the estimate (``jaxrace.car.ObservationBuilder``): ``gap`` [m] (unwrapped over time from
    the estimated opponent's arc length ``s_opp`` and the ego's ``s_ego`` of the last step
    [m]; restarted when the opponent was not ``seen``, i.e. not trustworthy)."""

    est: EstimatorState
    gap: Any
    s_opp: Any
    s_ego: Any
    seen: Any


def init(cfg: EstimatorConfig = DEFAULT_CONFIG) -> EstimatorState:
    """A fresh estimator (jax arrays)."""
    return init_estimator(cfg, jnp)


def init_track(num_agents: int, cfg: EstimatorConfig = DEFAULT_CONFIG) -> OpponentTrack:
    """Fresh :class:`OpponentTrack` for ``num_agents`` cars."""
    est = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_agents,) + x.shape), init(cfg))
    z = jnp.zeros((num_agents,), jnp.float32)
    return OpponentTrack(est, z, z, z, jnp.zeros((num_agents,), bool))


def draw_noise(key, cfg: EstimatorConfig = DEFAULT_CONFIG) -> EstimatorNoise:
    """One step's randomness (the layout numpy draws in ``estimator.draw_noise``)."""
    k1, k2, k3 = jax.random.split(key, 3)
    return EstimatorNoise(jax.random.normal(k1, (cfg.max_candidates, 2)),
                          jax.random.uniform(k2, (camera.CAMERA_UNIFORMS,)),
                          jax.random.normal(k3, (camera.CAMERA_NORMALS,)))


def track_route(tracks, track_id) -> ukf.Route:
    """The "rl" prediction's route: the raceline of track ``track_id`` of a TrackSet."""
    return ukf.route_arrays(tracks.line_xy[track_id], tracks.length[track_id], jnp)


def step(es: EstimatorState, t, scan, ego_pose, ego_vel, opp_pose, key,
         cfg: EstimatorConfig = DEFAULT_CONFIG, route=None, opp_ok=True):
    """:func:`~jaxrace.perception.estimator.estimator_step` with xp = jax.numpy and the noise
    drawn from ``key``: ``(state, pose_w (3,), vel_b (3,), ok)``."""
    return estimator_step(es, t, scan, ego_pose, ego_vel, opp_pose, draw_noise(key, cfg), cfg,
                          route, jnp, True, opp_ok)
