"""Scripted drivers: pure pursuit laps the Spielberg map (or a shipped track) without crashing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path

from jaxrace.env import drivers
from jaxrace.env.core import EnvConfig, RaceEnv
from jaxrace.observation import layout as OL
from jaxrace.tracks.registry import load_trackset


def _track():
    try:
        return str(shared_path("tracks", "Spielberg", "Spielberg_map.yaml"))
    except pytest.skip.Exception:
        return "default"


@pytest.fixture(scope="module")
def single():
    tracks, data = load_trackset(_track())
    env = RaceEnv(EnvConfig(num_agents=1))
    return env, tracks, data[0]


def _drive(env, params, key, steps, speed, lookahead=0.6):
    def body(c, k):
        st, dist, crashed, ended = c
        a = drivers.pure_pursuit(st, params, lookahead, speed)
        _, st2, _, done, info = env.step(k, st, a, params)
        live = ~ended
        dist = dist + jnp.where(live, st2.race_pos[0] - st.race_pos[0], 0.0)
        return (st2, dist, crashed | (live & info["crashed"][0]), ended | done), None

    _, st = env.reset(key, params)
    init = (st, jnp.zeros(()), jnp.zeros((), bool), jnp.zeros((), bool))
    (_, dist, crashed, _), _ = jax.lax.scan(body, init, jax.random.split(key, steps))
    return dist, crashed


def test_pure_pursuit_laps_without_crashing(single):
    env, tracks, data = single
    speed = 3.0
    lap_time = data.length / speed
    steps = int(1.05 * lap_time / 0.05) + 40  # a lap plus the start-up
    params = env.default_params(tracks, max_time=steps * 0.05 + 1.0)
    run = jax.jit(jax.vmap(lambda k: _drive(env, params, k, steps, speed)))
    dist, crashed = run(jax.random.split(jax.random.PRNGKey(0), 2))
    assert not np.asarray(crashed).any()
    assert np.all(np.asarray(dist) >= 0.95 * data.length), (np.asarray(dist), data.length)


def test_pure_pursuit_action_semantics(single):
    env, tracks, _ = single
    params = env.default_params(tracks, start_lateral=0.0, start_heading=0.0)
    _, st = jax.jit(env.reset)(jax.random.PRNGKey(3), params)
    a = np.asarray(drivers.pure_pursuit(st, params, 0.6, 1.5))
    assert a.shape == (1, 2) and np.all(np.abs(a) <= 1.0)
    assert a[0, 1] == pytest.approx(0.0, abs=1e-6)  # 1.5 m/s is the middle of [0, 3]
    # shift the car 0.3 m to the right of its heading: pure pursuit steers left (+)
    pose = st.cars.pose[0]
    right = jnp.array([jnp.sin(pose[2]), -jnp.cos(pose[2])]) * 0.3
    x = st.cars.x.at[0, 0:2].add(right)
    st2 = st.replace(cars=st.cars.replace(x=x))
    assert float(drivers.pure_pursuit(st2, params, 0.6, 1.5)[0, 0]) > 0.1
    assert float(drivers.speed_to_action(3.0, params)) == pytest.approx(1.0)


def test_follow_the_gap_steers_into_the_opening(single):
    env, tracks, _ = single
    params = env.default_params(tracks)
    nb = OL.NUM_SCAN
    ang = (np.arange(nb) * OL.BEAM_STRIDE - (OL.NUM_BEAMS_FULL - 1) / 2) * (
        OL.FOV / (OL.NUM_BEAMS_FULL - 1))
    scan = np.where(ang > 0.3, 8.0, 0.8)  # open to the left, a wall ahead and right
    obs = np.zeros((3, OL.OBS_SIZE), np.float32)
    obs[0, :nb] = scan / OL.RANGE_CLIP
    obs[1, :nb] = np.where(ang < -0.3, 8.0, 0.8) / OL.RANGE_CLIP  # mirrored
    obs[2, :nb] = 10.0 / OL.RANGE_CLIP  # open everywhere
    a = np.asarray(jax.jit(drivers.follow_the_gap)(jnp.asarray(obs), params))
    assert a.shape == (3, 2) and np.all(np.abs(a) <= 1.0)
    assert a[0, 0] > 0.2 and a[1, 0] < -0.2 and abs(a[2, 0]) < 0.1
    assert a[2, 1] > a[0, 1]  # faster in the open
