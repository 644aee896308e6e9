"""Gymnasium adapters: env_checker on the single env, the vector env's API and autoreset."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from jaxrace.env.gym import RaceGymEnv, RaceVectorEnv


def test_single_env_passes_check_env():
    from gymnasium.utils.env_checker import check_env

    env = RaceGymEnv(track="default", max_time=2.0)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (162,) and obs.dtype == np.float32
    done, n = False, 0
    while not done:
        obs, r, term, trunc, info = env.step(np.array([0.0, 1.0], np.float32))
        done, n = term or trunc, n + 1
    assert n <= 41 and isinstance(r, float) and "laps" in info
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))


def test_vector_env_api_and_next_step_autoreset():
    from gymnasium.vector import AutoresetMode

    envs = RaceVectorEnv(num_envs=3, track="default", opponent="pure_pursuit:1.5", max_time=1.0)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert envs.single_observation_space.shape == (162,)
    assert envs.single_action_space.shape == (2,)
    assert envs.observation_space.shape == (3, 162) and envs.action_space.shape == (3, 2)
    o1, _ = envs.reset(seed=7)
    o2, _ = envs.reset(seed=7)
    np.testing.assert_array_equal(o1, o2)
    assert o1 in envs.observation_space
    a = np.tile(np.array([0.0, 0.5], np.float32), (3, 1))
    saw_done = False
    for _ in range(25):
        obs, rew, term, trunc, info = envs.step(a)
        assert obs.shape == (3, 162) and rew.shape == (3,) and term.dtype == bool
        if saw_done:  # the step after the end: reset, reward 0, not done
            assert not info["valid"].any() and np.all(rew == 0)
            assert not (term | trunc).any()
            break
        saw_done = bool((term | trunc).all())
    assert saw_done
    with pytest.raises(ValueError, match="shape"):
        envs.step(np.zeros((2, 2)))
    envs.close()


def test_callable_opponent_and_bad_input():
    envs = RaceVectorEnv(num_envs=2, opponent=lambda o1: np.zeros((len(o1), 2)), max_time=1.0)
    with pytest.raises(RuntimeError, match="reset"):
        envs.step(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="callable"):
        RaceVectorEnv(num_envs=2, opponent="self")
    with pytest.raises(ValueError, match="num_envs"):
        RaceVectorEnv(num_envs=0)
