"""Actor-critic network and its action distributions (paper default: 162 -> 256 -> 256 -> 2).

Layers carry explicit names so an exporter can read them in order without flax:
``actor_0 .. actor_{k-1}, actor_out`` and ``critic_0 .. critic_{k-1}, critic_out`` (Dense, kernel
(in, out), bias (out,)), plus ``log_std`` (2,), a state-independent parameter. Init is orthogonal:
sqrt(2) for hidden layers, 0.01 for the actor head, 1.0 for the critic head; biases zero.

Action distribution (``Config.action_dist``):

- ``"gaussian"`` (default): a diagonal Gaussian whose *mean* is tanh-bounded to (-1, 1) and
  whose sample is unbounded; the env clips the sample to [-1, 1]. Log-prob and entropy are the
  exact analytic ones of the unclipped sample (what PPO's ratio needs), there is no arctanh of a
  saturated value (the float32 NaN source of squashed policies), and the deterministic action
  (the mean) is always a legal command: with a bounded mean the policy, not the env's clipping,
  chooses the action (docs/decisions.md).
- ``"tanh"``: a tanh-squashed Gaussian. The rollout stores the *pre-tanh* sample u; the env gets
  tanh(u); log pi(a) = log N(u) - sum log(1 - tanh(u)^2) with the stable form
  log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)). Its entropy has no closed form; it is
  estimated as H[N] + E[log(1 - tanh^2 u)] on the given pre-tanh samples.

log_std is clipped to [LOG_STD_MIN, LOG_STD_MAX] where used.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "ActorCritic",
    "DiagGaussian",
    "TanhGaussian",
    "layer_names",
    "make_dist",
]

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_LOG_2PI = math.log(2.0 * math.pi)

_ACT = {"relu": nn.relu, "tanh": jnp.tanh, "elu": nn.elu, "silu": nn.silu}


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs; returns (mean_pre (..., 2), log_std (2,), value (...)).

    ``mean_pre`` is the raw head output; `make_dist` turns it into a distribution (the gaussian
    bounds it with tanh). Only using the actor output lets XLA drop the critic (and vice versa).
    """

    action_dim: int = 2
    hidden: Sequence[int] = (256, 256)
    activation: str = "relu"
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs):
        act = _ACT[self.activation]
        ortho = nn.initializers.orthogonal
        zeros = nn.initializers.zeros
        x = obs
        for i, h in enumerate(self.hidden):
            x = act(nn.Dense(h, kernel_init=ortho(np.sqrt(2.0)), bias_init=zeros,
                             name=f"actor_{i}")(x))
        mean = nn.Dense(self.action_dim, kernel_init=ortho(0.01), bias_init=zeros,
                        name="actor_out")(x)
        v = obs
        for i, h in enumerate(self.hidden):
            v = act(nn.Dense(h, kernel_init=ortho(np.sqrt(2.0)), bias_init=zeros,
                             name=f"critic_{i}")(v))
        value = nn.Dense(1, kernel_init=ortho(1.0), bias_init=zeros, name="critic_out")(v)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                             (self.action_dim,))
        return mean, log_std, value[..., 0]


def layer_names(num_hidden: int, prefix: str) -> list[str]:
    """Dense layer names of one MLP in forward order (prefix "actor" or "critic")."""
    return [f"{prefix}_{i}" for i in range(num_hidden)] + [f"{prefix}_out"]


def _log_det_tanh(u):
    """log(1 - tanh(u)^2), stable for large |u|."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


class DiagGaussian:
    """Diagonal Gaussian over the last axis; `raw` actions are what the rollout stores."""

    def __init__(self, mean, log_std):
        self.mean = mean
        self.log_std = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        self.std = jnp.exp(self.log_std)

    def sample(self, key):
        """A raw sample (same shape as mean)."""
        return self.mean + self.std * jax.random.normal(key, self.mean.shape, self.mean.dtype)

    def log_prob(self, raw):
        z = (raw - self.mean) / self.std
        return jnp.sum(-0.5 * z * z - self.log_std - 0.5 * _LOG_2PI, axis=-1)

    def entropy(self, raw=None):
        h = jnp.sum(self.log_std + 0.5 * (1.0 + _LOG_2PI))
        return jnp.broadcast_to(h, self.mean.shape[:-1])

    def to_env(self, raw):
        """Raw sample -> the action given to the env (which clips it to [-1, 1])."""
        return raw

    def mode(self):
        """Deterministic action in [-1, 1]."""
        return self.mean


class TanhGaussian(DiagGaussian):
    """Gaussian on pre-tanh u, action tanh(u); raw actions are u."""

    def log_prob(self, raw):
        return super().log_prob(raw) - jnp.sum(_log_det_tanh(raw), axis=-1)

    def entropy(self, raw=None):
        """H[N] + E[log(1 - tanh^2 u)], one-sample estimate on `raw` (H[N] if raw is None)."""
        h = super().entropy()
        if raw is None:
            return h
        return h + jnp.sum(_log_det_tanh(raw), axis=-1)

    def to_env(self, raw):
        return jnp.tanh(raw)

    def mode(self):
        return jnp.tanh(self.mean)


def make_dist(kind: str, mean_pre, log_std) -> DiagGaussian:
    """The distribution of Config.action_dist `kind` from the network's raw head output."""
    if kind == "gaussian":
        return DiagGaussian(jnp.tanh(mean_pre), log_std)
    if kind == "tanh":
        return TanhGaussian(mean_pre, log_std)
    raise ValueError(f"unknown action_dist {kind!r}; expected 'gaussian' or 'tanh'")
