"""The racing env: API, determinism, auto-reset, observation layout, rewards, randomisation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_ring_track

from jaxrace.env.core import REWARD_TERMS, EnvConfig, RaceEnv
from jaxrace.env.wrappers import VecEnv
from jaxrace.observation import layout as OL
from jaxrace.sim.params import VehicleParams
from jaxrace.tracks.registry import load_trackset


@pytest.fixture(scope="module")
def ring(ring_yaml):
    ts, data = load_trackset(ring_yaml, num_points=512)
    return ts, data


@pytest.fixture(scope="module")
def env():
    return RaceEnv(EnvConfig(lidar_iterations=24))


@pytest.fixture(scope="module")
def jitted(env):
    return jax.jit(env.reset), jax.jit(env.step)


def _place(env, state, params, race_pos, lat=(0.0, 0.0), speed=0.0):
    """Put both cars on the ring's centre line at given race positions (m) and lateral offsets."""
    ts = params.tracks
    length = ts.length[0]
    race_pos = jnp.asarray(race_pos, jnp.float32)
    s = race_pos % length
    from jaxrace.observation.builder import line_heading_at, line_points_at, project

    xy = line_points_at(jnp, ts.line_xy[0], length, s)
    psi = line_heading_at(jnp, ts.line_xy[0], length, s)
    lat = jnp.asarray(lat, jnp.float32)
    xy = xy + lat[:, None] * jnp.stack([-jnp.sin(psi), jnp.cos(psi)], -1)
    x = state.cars.x.at[:, 0:2].set(xy).at[:, 4].set(psi).at[:, 3].set(speed).at[:, 2].set(0.0)
    x = x.at[:, 5:].set(0.0)
    sp, latp, idx = project(jnp, ts.line_xy[0], length, xy)
    return state.replace(cars=state.cars.replace(x=x), s=sp, lat=latp, idx=idx, race_pos=race_pos,
                         start_pos=race_pos, track_id=jnp.int32(0),
                         lead=env._gaps(race_pos) < 0)


def test_reset_shapes_and_bounds(env, jitted, ring):
    ts, _ = ring
    params = env.default_params(ts)
    obs, state = jitted[0](jax.random.PRNGKey(0), params)
    assert obs.shape == (2, OL.OBS_SIZE) and obs.dtype == jnp.float32
    assert np.all(np.isfinite(obs))
    scan = obs[:, OL.SCAN[0]:OL.SCAN[1]]
    assert np.all((scan >= 0) & (scan <= 1))
    # start gap within [1, 10] m along the race
    gap = abs(float(state.race_pos[1] - state.race_pos[0]))
    assert 1.0 <= gap <= 10.0
    # both cars near the raceline, facing along it
    assert np.all(np.abs(state.lat) < 0.25)
    assert np.all(np.abs(obs[:, OL.EGO_ERR[1] - 1]) < 0.1 / np.pi + 1e-3)
    # ego waypoints ahead of the car, 1 m apart, in the ego frame
    wp = np.asarray(obs[0, OL.EGO_WPTS[0]:OL.EGO_WPTS[1]]).reshape(10, 2) * OL.POS_SCALE
    assert np.all(wp[:, 0] > 0) and np.allclose(np.hypot(*np.diff(wp, axis=0).T), 1.0, atol=0.05)


def test_determinism(env, jitted, ring):
    ts, _ = ring
    params = env.default_params(ts)
    reset, step = jitted
    def run(seed):
        key = jax.random.PRNGKey(seed)
        obs, st = reset(key, params)
        out = []
        for _i in range(5):
            key, k = jax.random.split(key)
            obs, st, _r, _d, _info = step(k, st, jnp.array([[0.1, 0.5], [-0.1, 0.2]]), params)
            out.append(obs)
        return np.stack(out)
    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_nan_actions_are_safe(env, jitted, ring):
    ts, _ = ring
    params = env.default_params(ts)
    reset, step = jitted
    obs, st = reset(jax.random.PRNGKey(3), params)
    act = jnp.array([[jnp.nan, jnp.inf], [0.0, 5.0]])
    obs, st2, r, _d, info = step(jax.random.PRNGKey(4), st, act, params)
    assert int(info["bad_actions"][0]) == 1
    assert np.all(np.isfinite(st2.cars.x)) and np.all(np.isfinite(obs)) and np.all(np.isfinite(r))
    # NaN -> no steering, stop; 5.0 clipped to full speed
    assert np.allclose(st2.prev_action, [[0.0, 0.0], [0.0, 3.0]])


def test_autoreset_next_step(env, ring):
    ts, _ = ring
    params = env.default_params(ts, max_time=0.5)  # 10 control steps
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    obs, st = reset(jax.random.PRNGKey(0), params)
    act = jnp.array([[0.0, 0.0], [0.0, 0.0]])
    dones, valids = [], []
    for i in range(12):
        obs, st, _r, d, info = step(jax.random.PRNGKey(10 + i), st, act, params)
        dones.append(bool(d))
        valids.append(bool(info["valid"].all()))
        if d:
            assert np.array_equal(info["final_obs"], obs)
            assert bool(info["truncated"].all()) and not bool(info["terminated"].any())
    assert dones[9] and not any(dones[:9]) and not dones[10]
    assert valids[:10] == [True] * 10 and valids[10] is False and valids[11] is True
    assert float(st.time) == pytest.approx(0.05)


def test_reward_terms(env, ring):
    ts, _ = ring
    params = env.default_params(ts)
    _, st = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    step = jax.jit(env.step)
    act = jnp.array([[0.0, 1.0], [0.0, 1.0]])
    # car 0 ahead by 2 m, car 1 behind: overtake term +2/3 and -2/3
    s1 = _place(env, st, params, [12.0, 10.0], speed=2.0)
    _, _, _r, _, info = step(jax.random.PRNGKey(1), s1, act, params)
    o = np.asarray(info["reward_terms"]["overtake"])
    assert o[0] > 0.5 and o[1] < -0.5 and o[0] == pytest.approx(-o[1], abs=0.05)
    assert np.all(np.asarray(info["reward_terms"]["progress"]) > 0)
    # far apart: +1 / -1
    s2 = _place(env, st, params, [20.0, 10.0], speed=2.0)
    _, _, _, _, info = step(jax.random.PRNGKey(1), s2, act, params)
    assert np.allclose(info["reward_terms"]["overtake"], [1.0, -1.0])
    # off the raceline: raceline penalty larger for the car 0.6 m off
    s3 = _place(env, st, params, [20.0, 10.0], lat=[0.6, 0.0], speed=2.0)
    _, _, _, _, info = step(jax.random.PRNGKey(1), s3, act, params)
    rl = np.asarray(info["reward_terms"]["raceline"])
    assert rl[0] > rl[1] + 0.2
    # heading error penalised; smoothness penalised when steering changes
    act2 = jnp.array([[1.0, 1.0], [0.0, 1.0]])
    _, _, _, _, info = step(jax.random.PRNGKey(1), s2, act2, params)
    sm = np.asarray(info["reward_terms"]["smooth"])
    assert sm[0] > 0.4 and sm[1] == 0.0
    # collision: car 0 placed into the outer wall -> terminated, collision term 1
    s4 = _place(env, st, params, [20.0, 10.0], lat=[-1.0, 0.0], speed=2.0)
    _, _st4, r4, d4, info = step(jax.random.PRNGKey(1), s4, act, params)
    assert bool(d4) and bool(info["terminated"][0]) and not bool(info["terminated"][1])
    assert bool(info["truncated"][1])
    assert float(info["reward_terms"]["collision"][0]) == 1.0
    assert float(r4[0]) < float(r4[1]) - 3.0
    assert set(info["reward_terms"]) == set(REWARD_TERMS)


def test_car_car_collision_and_overtake_count(env, ring):
    ts, _ = ring
    params = env.default_params(ts)
    _, st = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    step = jax.jit(env.step)
    s = _place(env, st, params, [10.3, 10.0])
    _, _, _, d, info = step(jax.random.PRNGKey(1), s, jnp.zeros((2, 2)) - jnp.array([0, 1.0]), params)
    assert bool(d) and bool(info["car_collision"].all())
    # car 1 behind at 2 m/s passes car 0 standing on the side -> one overtake for car 1
    s = _place(env, st, params, [11.0, 10.0], lat=[0.6, -0.5], speed=0.0)
    s = s.replace(cars=s.cars.replace(x=s.cars.x.at[1, 3].set(3.0)))
    st0, st1 = np.arctan(0.3302 / 5.4) / 0.34, np.arctan(0.3302 / 6.5) / 0.34
    act = jnp.array([[st0, -1.0], [st1, 1.0]])
    key = jax.random.PRNGKey(2)
    for _i in range(30):
        key, k = jax.random.split(key)
        _, s, _, d, info = step(k, s, act, params)
        assert not bool(d)
    assert int(s.overtakes[1]) == 1 and int(s.overtakes[0]) == 0


def test_laps_counted_backwards_safe(env, ring):
    ts, _data = ring
    params = env.default_params(ts, max_time=60.0)
    _, st = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    step = jax.jit(env.step)
    s = _place(env, st, params, [0.0, 20.0], lat=[0.0, -0.75], speed=3.0)
    length = float(ts.length[0])
    # drive car 0 round the ring along the raceline at full speed: one lap in about length/3 s
    key = jax.random.PRNGKey(0)
    head = 0.0
    for i in range(int(length / 3.0 / 0.05) + 20):
        key, k = jax.random.split(key)
        steer = (np.arctan(0.3302 / 6.0) - 0.3 * float(s.lat[0]) - 0.6 * head) / 0.34
        act = jnp.array([[steer, 1.0], [0.0, -1.0]])  # car 1 stands aside
        obs, s, _, d, _info = step(k, s, act, params)
        head = float(obs[0, OL.EGO_ERR[0] + 1]) * np.pi
        assert not bool(d), i
    assert int(s.laps[0]) == 1 and int(s.laps[1]) == 0
    assert float(s.last_lap_time[0]) == pytest.approx(length / 3.0 + 1.0, rel=0.15)


def test_batch_two_tracks_and_vmap_params(tmp_path):
    y1 = make_ring_track(tmp_path / "a", radius=5.0, name="a")
    y2 = make_ring_track(tmp_path / "b", radius=8.0, width=1.5, name="b")
    ts, _data = load_trackset([y1, y2], num_points=256)
    assert ts.num_tracks == 2
    env = RaceEnv(EnvConfig(lidar_iterations=16))
    venv = VecEnv(env, 16)
    params = env.default_params(ts)
    obs, st = jax.jit(venv.reset)(jax.random.PRNGKey(0), params)
    assert obs.shape == (16, 2, 162)
    tids = np.asarray(st.track_id)
    assert set(tids) == {0, 1}
    radius = np.hypot(st.cars.x[:, 0, 0], st.cars.x[:, 0, 1])
    assert np.all(np.where(tids == 0, np.abs(radius - 5.0), np.abs(radius - 8.0)) < 0.3)
    obs, st, r, d, info = jax.jit(venv.step)(jax.random.PRNGKey(1), st, jnp.zeros((16, 2, 2)), params)
    assert not np.asarray(d).any()
    # vmap over params: two speed caps give two different speeds
    pb = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    pb = pb.replace(speed_max=jnp.array([1.0, 3.0]))
    axes = jax.tree.map(lambda _: None, params).replace(speed_max=0)
    v2 = VecEnv(env, 2, params_axes=axes)
    pb = params.replace(speed_max=jnp.array([1.0, 3.0]))
    obs, st = jax.jit(v2.reset)(jax.random.PRNGKey(0), pb)
    step2 = jax.jit(v2.step)  # once: a fresh jit wrapper per call compiles again
    for i in range(10):
        obs, st, _r, d, info = step2(jax.random.PRNGKey(i), st, jnp.ones((2, 2, 2)), pb)
    v = np.asarray(st.cars.x[:, 0, 3])
    assert v[0] < 1.2 and v[1] > 2.0


def test_randomization_and_full_scan(ring):
    ts, _ = ring
    env = RaceEnv(EnvConfig(scan_mode="full", lidar_iterations=16, sensor_noise=True))
    from jaxrace.env.core import Randomization

    params = env.default_params(ts, randomization=Randomization(
        mu_scale=(0.5, 0.6), mass_scale=(1.2, 1.3), extra_delay_max=3, lidar_dropout=(0.5, 0.5)))
    obs, st = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    assert np.all((st.vehicle.mu > 0.5 * 1.0489 - 1e-4) & (st.vehicle.mu < 0.6 * 1.0489 + 1e-4))
    assert np.all(st.cars.delay_steps >= 2) and np.all(st.cars.delay_steps <= 5)
    obs, st, _r, _d, info = jax.jit(env.step)(jax.random.PRNGKey(1), st, jnp.zeros((2, 2)), params)
    assert info["scan"].shape == (2, 1080)
    dropped = ~np.isfinite(np.asarray(info["scan"]))
    assert 0.4 < dropped.mean() < 0.6
    assert np.all(obs[:, :108] <= 1.0)  # dropped beams read as the range clip


def test_obs_and_full_modes_read_the_same_beams(ring):
    """The observed beams come out the same whether only they are cast ("obs") or all 1080
    ("full"): one marching budget, so a policy sees in evaluation what it saw in training."""
    ts, _ = ring
    obs = {}
    for mode in ("obs", "full"):
        e = RaceEnv(EnvConfig(scan_mode=mode))
        p = e.default_params(ts)
        o, _ = jax.jit(jax.vmap(e.reset, (0, None)))(jax.random.split(jax.random.PRNGKey(3), 8), p)
        obs[mode] = np.asarray(o)
    sl = slice(*OL.SCAN)
    assert np.abs(obs["obs"][..., sl] - obs["full"][..., sl]).max() < 1e-5


# ----------------------------------------------------------------- inputs checked at the door


def test_actions_shape_and_dtype_are_checked():
    env = RaceEnv(EnvConfig())
    params = env.default_params(load_trackset("default")[0])
    _, st = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 2\)"):
        env.step(jax.random.PRNGKey(0), st, jnp.zeros((2, 1)), params)  # was read as speed
    with pytest.raises(ValueError, match="actions must have shape"):
        env.step(jax.random.PRNGKey(0), st, jnp.zeros(4), params)
    with pytest.raises(ValueError, match="actions must be floating point"):
        env.step(jax.random.PRNGKey(0), st, jnp.zeros((2, 2), jnp.int32), params)


@pytest.mark.parametrize("override, field", [
    ({"vehicle": VehicleParams(mu=-1.0)}, "mu"),
    ({"vehicle": VehicleParams(m=0.0)}, "m"),
    ({"dt": float("nan")}, "dt"),
    ({"max_time": -1.0}, "max_time"),
    ({"speed_max": float("inf")}, "speed_max"),
    ({"start_gap": (5.0, 1.0)}, "start_gap"),
    ({"start_swap_prob": 1.5}, "start_swap_prob"),
])
def test_default_params_validates_every_field(override, field):
    env = RaceEnv(EnvConfig())
    with pytest.raises(ValueError, match=field):
        env.default_params(load_trackset("default")[0], **override)


def test_check_params_catches_user_made_params():
    env = RaceEnv(EnvConfig())
    params = env.default_params(load_trackset("default")[0])
    with pytest.raises(ValueError, match="VehicleParams.I"):
        env.check_params(params.replace(vehicle=params.vehicle.replace(I=-0.1)))


def test_body_size_comes_from_the_vehicle_params():
    """A wider car touches the wall where the default one does not (collisions use its size)."""
    env = RaceEnv(EnvConfig())
    tracks = load_trackset("default")[0]
    params = env.default_params(tracks, start_lateral=0.0, start_heading=0.0)
    _, st = jax.jit(env.reset)(jax.random.PRNGKey(3), params)
    # half the local width at car 0's position: a body wider than twice that hits the walls
    wide = st.vehicle.replace(width=jnp.full((2,), 6.0))
    wall_default, _ = env._contacts(st, st.cars, params)
    wall_wide, _ = env._contacts(st.replace(vehicle=wide), st.cars, params)
    assert not bool(wall_default.any()) and bool(wall_wide.all())
