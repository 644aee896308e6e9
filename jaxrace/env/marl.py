"""Multi-agent views of the race: a JaxMARL-style dict API (pure JAX) and a PettingZoo
`ParallelEnv` (host, numpy) over the same RaceEnv.

JaxMARL style (jittable, vmappable; same-step auto-reset as JaxMARL's environments):

    env = MultiAgentRace(RaceEnv(EnvConfig()))
    obs, state = env.reset(key, params)                       # {"car_0": (162,), "car_1": ...}
    obs, state, rewards, dones, info = env.step(key, state, {"car_0": a0, "car_1": a1}, params)
    dones["__all__"]                                          # the episode ended (then reset)

PettingZoo (`pip install 'jaxrace[pettingzoo]'`): `RaceParallelEnv(track="default")` follows the
Parallel API; the episode ends for both cars together (any crash or the time limit), so
`agents` empties at once.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.env.core import EnvParams, EnvState, RaceEnv

__all__ = ["MultiAgentRace", "agent_names"]  # and RaceParallelEnv (built on first use)


def agent_names(n: int) -> list[str]:
    return [f"car_{i}" for i in range(n)]


class MultiAgentRace:
    """Dict-keyed view of a RaceEnv: per-agent observations, actions, rewards and dones."""

    def __init__(self, race: RaceEnv):
        self.race = race
        self.agents = agent_names(race.num_agents)
        self.num_agents = race.num_agents

    def observation_space_shape(self, agent: str) -> tuple[int, ...]:
        return (self.race.obs_size,)

    def action_space_shape(self, agent: str) -> tuple[int, ...]:
        return (2,)

    def _split(self, x) -> dict[str, jax.Array]:
        return {a: x[i] for i, a in enumerate(self.agents)}

    def reset(self, key: jax.Array, params: EnvParams):
        obs, state = self.race.reset(key, params)
        return self._split(obs), state

    def step(self, key: jax.Array, state: EnvState, actions: dict[str, Any], params: EnvParams):
        """(obs, state, rewards, dones, info), dicts keyed by agent; resets in the same step."""
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions is missing agent(s) {missing}; expected keys {self.agents}")
        act = self.race.check_actions(jnp.stack([jnp.asarray(actions[a]) for a in self.agents]))
        k_obs, k_reset = jax.random.split(key)
        new, rewards, _terms, info = self.race.step_env(state, act, params)
        obs_st, _ = self.race.observe(k_obs, new, params)
        new = new.replace(last_obs=obs_st, ep_return=new.ep_return + rewards)
        done = new.done
        obs_re, state_re = self.race.reset(k_reset, params)
        state = jax.tree.map(lambda r, s: jnp.where(done, r, s), state_re, new)
        obs = jnp.where(done, obs_re, obs_st)
        dones = {a: done for a in self.agents}
        dones["__all__"] = done
        info = {"crashed": info["crashed"], "wall_collision": info["wall_collision"],
                "car_collision": info["car_collision"], "overtakes": new.overtakes,
                "laps": new.laps, "final_observation": self._split(obs_st)}
        return self._split(obs), state, self._split(rewards), dones, info


def _parallel_base():
    try:
        from pettingzoo import ParallelEnv
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise ImportError("RaceParallelEnv needs pettingzoo: pip install 'jaxrace[pettingzoo]'") from e
    return ParallelEnv


def _make_parallel_class():
    ParallelEnv = _parallel_base()
    from gymnasium import spaces

    class _RaceParallelEnv(ParallelEnv):
        """PettingZoo Parallel API over one RaceEnv (jitted); numpy in and out.

        track: name, map yaml or list; env_config: an EnvConfig; params: EnvParams overrides.
        """

        metadata = {"name": "jaxrace_race_v0", "render_modes": []}

        def __init__(self, track="default", env_config=None, **params):
            from jaxrace.env.core import EnvConfig
            from jaxrace.tracks.registry import load_trackset

            self.race = RaceEnv(env_config or EnvConfig())
            self.params = self.race.default_params(load_trackset(track)[0], **params)
            self.possible_agents = agent_names(self.race.num_agents)
            self.agents: list[str] = []
            self._obs_space = spaces.Box(-np.inf, np.inf, (self.race.obs_size,), np.float32)
            self._act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
            race, p = self.race, self.params

            def step(key, state, act):
                new, rewards, _terms, info = race.step_env(state, act, p)
                obs, _ = race.observe(key, new, p)
                return obs, new.replace(last_obs=obs), rewards, info

            self._reset = jax.jit(lambda k: race.reset(k, p))
            self._step = jax.jit(step)
            self._key = jax.random.PRNGKey(0)
            self._state = None

        def observation_space(self, agent):
            return self._obs_space

        def action_space(self, agent):
            return self._act_space

        def reset(self, seed=None, options=None):
            if seed is not None:
                self._key = jax.random.PRNGKey(int(seed))
            self._key, k = jax.random.split(self._key)
            obs, self._state = self._reset(k)
            self.agents = list(self.possible_agents)
            obs = np.asarray(obs)
            return ({a: obs[i] for i, a in enumerate(self.agents)},
                    {a: {} for a in self.agents})

        def step(self, actions):
            if not self.agents:
                raise RuntimeError("step() after the episode ended: call reset()")
            missing = [a for a in self.agents if a not in actions]
            if missing:
                raise ValueError(f"actions is missing agent(s) {missing}")
            act = np.stack([np.asarray(actions[a], np.float32).reshape(2)
                            for a in self.possible_agents])
            self._key, k = jax.random.split(self._key)
            obs, self._state, rew, info = self._step(k, self._state, act)
            obs, rew = np.asarray(obs), np.asarray(rew)
            crashed = np.asarray(info["crashed"])
            done = bool(np.asarray(self._state.done))
            agents = self.agents
            out = ({a: obs[i] for i, a in enumerate(agents)},
                   {a: float(rew[i]) for i, a in enumerate(agents)},
                   {a: bool(done and crashed.any()) for a in agents},
                   {a: bool(done and not crashed.any()) for a in agents},
                   {a: {"crashed": bool(crashed[i])} for i, a in enumerate(agents)})
            if done:
                self.agents = []
            return out

        def close(self):
            pass

    return _RaceParallelEnv


def __getattr__(name):  # RaceParallelEnv is built on first use, so pettingzoo stays optional
    if name == "RaceParallelEnv":
        cls = _make_parallel_class()
        globals()["RaceParallelEnv"] = cls
        return cls
    raise AttributeError(name)
