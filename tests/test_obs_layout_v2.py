"""Observation layout 2 (the paper's 162 inputs + the room beside the raceline ahead): the layout,
the room itself, env / car parity, export and load, a tiny training, and v1 still loading."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import noisy_pursuit_rollout, ppo_after_updates

from jaxrace.car import Driver, ObservationBuilder, Policy
from jaxrace.car.policy import PolicyFormatError
from jaxrace.observation import layout as OL
from jaxrace.observation.builder import line_points_at

LIMITS = {"steer_max": 0.34, "speed_min": 0.0, "speed_max": 3.0}


def test_layout_versions():
    assert OL.obs_size(1) == 162 == OL.OBS_SIZE and OL.obs_size(2) == 182
    assert OL.slots(2)["room"] == (162, 182) and "room" not in OL.slots(1)
    assert OL.layout_dict(2)["obs_size"] == 182 and "room_clip" not in OL.layout_dict(1)
    for bad in (0, 3, "2", True):
        with pytest.raises(ValueError, match="layout version"):
            OL.obs_size(bad)
    from jaxrace.env.core import EnvConfig
    from jaxrace.train.config import Config, ConfigError

    with pytest.raises(ValueError, match="layout version"):
        EnvConfig(obs_version=3)
    with pytest.raises(ConfigError, match="obs_version"):
        Config(obs_version=3)


def test_room_is_the_free_distance_beside_the_line(ring):
    """On the 2.2 m ring the centre raceline has 1.1 m on either side (to the 0.05 m cells of
    the drawn map and the distance field: within 1.6 cells)."""
    _, (data,) = ring
    room = data.room
    assert room.shape == (len(data.line), 2)
    np.testing.assert_allclose(room, 1.1, atol=0.08)


@pytest.fixture(scope="module")
def ring(ring_yaml):
    from jaxrace.tracks.registry import load_trackset

    return load_trackset(ring_yaml)


@pytest.fixture(scope="module")
def rollout(ring):
    """60 steps of two noisy pure-pursuit cars, layout 2 and layout 1 observations of the same
    states (the full scan for the car's builder)."""
    from jaxrace.env.core import EnvConfig, RaceEnv

    ts, _ = ring
    env = RaceEnv(EnvConfig(scan_mode="full", obs_version=2))
    env1 = RaceEnv(EnvConfig(scan_mode="full"))
    params = env.default_params(ts, max_time=100.0)
    return noisy_pursuit_rollout(env, params, 60, 5,
                                 extra=lambda k, st: {"obs1": env1.observe(k, st, params)[0]})


def test_env_layout_2_appends_the_room_at_the_ego_waypoints(rollout, ring):
    ts, _ = ring
    r = rollout
    assert r["obs"].shape[-1] == 182 and np.isfinite(r["obs"]).all()
    np.testing.assert_allclose(r["obs"][..., :162], r["obs1"], atol=1e-6)
    room, length = np.asarray(ts.line_room[0]), float(ts.length[0])
    ks = np.arange(1, OL.NUM_WAYPOINTS + 1) * OL.WAYPOINT_SPACING
    for t in (3, 30, 59):
        for i in range(2):
            want = np.clip(line_points_at(np, room, length, r["s"][t, i] + ks), 0, OL.ROOM_CLIP)
            np.testing.assert_allclose(r["obs"][t, i, 162:], want.reshape(-1) / OL.ROOM_CLIP,
                                       atol=1e-5)


def _body_vel(x):
    return np.array([x[3] * np.cos(x[6]), x[3] * np.sin(x[6]), x[5]])


def test_car_builder_matches_the_env_on_layout_2(rollout, ring):
    ts, _ = ring
    r = rollout
    line, length, room = (np.asarray(ts.line_xy[0]), float(ts.length[0]),
                          np.asarray(ts.line_room[0]))
    bs = [ObservationBuilder(line, length, line_room=room) for _ in range(2)]
    assert bs[0].obs_version == 2
    err = 0.0
    for t in range(60):
        if not r["valid"][t]:
            for b in bs:
                b.reset()
        for i in range(2):
            o = bs[i].build(r["scan"][t, i], r["pose"][t, i], _body_vel(r["x"][t, i]),
                            r["prev"][t, i], r["pose"][t, 1 - i], _body_vel(r["x"][t, 1 - i]))
            assert o.shape == (182,) and o.dtype == np.float32
            d = np.abs(o - r["obs"][t, i])
            d[OL.EGO_ERR[0] + 1] = 0.0  # the heading slot's vertex tie (see test_car_module)
            err = max(err, float(d.max()))
    assert err <= 1e-5
    with pytest.raises(ValueError, match="line_room"):
        ObservationBuilder(line, length, line_room=room[:10])


@pytest.fixture(scope="module")
def v2_run(tmp_path_factory):
    """A checkpoint after two layout-2 PPO updates (the test preset, smaller)."""
    from jaxrace.train.checkpoint import save_checkpoint
    from jaxrace.train.config import Config

    cfg = Config.preset("test", obs_version=2, num_envs=8, num_steps=8, num_updates=2)
    ppo, state, _ = ppo_after_updates(cfg, 2)
    assert ppo.env.obs_size == 182
    out = tmp_path_factory.mktemp("v2") / "checkpoint"
    save_checkpoint(out, state, cfg)
    return out


def test_layout_2_trains_exports_and_drives(v2_run, tmp_path):
    from jaxrace.train.export import export_checkpoint
    from jaxrace.train.policy import load_policy

    pol = load_policy(v2_run)
    assert pol.config.obs_version == 2 and pol.obs_norm.mean.shape == (182,)
    path = export_checkpoint(v2_run, tmp_path / "p.npz")
    car = Policy.load(path)
    assert car.obs_version == 2 and car.obs_size == 182
    assert car.raceline_room.shape == car.raceline_xy.shape
    d = Driver(car)
    x0, y0 = (float(v) for v in car.raceline_xy[0])
    steer, speed = d.step(np.full(1080, 1.0), [x0, y0, 0.0], [0.0, 0.0, 0.0])
    assert d.last_obs.shape == (182,) and np.isfinite([steer, speed]).all()
    with pytest.raises(ValueError, match="layout 2"):
        Driver(car, ObservationBuilder(car.raceline_xy, float(car.raceline_length)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 182\)"):
        car.act_normalized(np.zeros(162, np.float32))
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "raceline_room"}
    np.savez(tmp_path / "no_room.npz", **arrays)
    with pytest.raises(PolicyFormatError, match="raceline_room"):
        Policy.load(tmp_path / "no_room.npz")


def test_layout_1_files_still_load(tmp_path):
    from car_helpers import write_policy

    pol = Policy.load(write_policy(tmp_path / "v1.npz"))
    assert pol.obs_version == 1 and pol.obs_size == 162 and pol.raceline_room is None
    assert Driver(pol).builder.obs_version == 1
