"""Where the estimated env step's time goes: the env step with full scans and with each car's
opponent estimator, and the estimator's pieces (the whole step, its "rl" prediction with and
without the route, the LiDAR detector), each jitted and vmapped over every car's filter.

With `--compare-route` it first measures the previous route search (every route point, in a
process of its own) and then the current coarse-to-fine one (`ukf.ROUTE_COARSE_POINTS`), so
both come from the same run. Prints one JSON line per variant: milliseconds per call for N
envs (2N filters).

    python scripts/profile_estimator.py [--envs 256] [--backend jax|native] [--compare-route]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from jaxrace.env import estimated
from jaxrace.env.core import EnvConfig, RaceEnv
from jaxrace.env.wrappers import VecEnv
from jaxrace.perception import estimator as E
from jaxrace.perception import lidar_detect, ukf
from jaxrace.tracks.registry import load_trackset


def _ms(f, *a, min_time=2.0):
    jax.block_until_ready(f(*a))
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_time:
        jax.block_until_ready(f(*a))
        n += 1
    return round(1e3 * (time.perf_counter() - t0) / n, 3)


def profile(n: int, backend: str, ts) -> dict:
    out = {}
    state = None
    for mode, kw in (("full", {}), ("estimated", {"opponent_state": "estimated"})):
        env = RaceEnv(EnvConfig(scan_mode="full", lidar_backend=backend, **kw))
        venv = VecEnv(env, n)
        params = env.default_params(ts)
        _obs, st = jax.jit(venv.reset)(jax.random.PRNGKey(0), params)
        act = jnp.zeros((n, env.num_agents, 2)).at[..., 1].set(0.5)
        step = jax.jit(lambda k, s, venv=venv, params=params, act=act: venv.step(k, s, act, params)[1])
        for i in range(60):  # a running start: tracks initialised, sensors firing
            st = step(jax.random.PRNGKey(i), st)
        out[f"step_{mode}_ms"] = _ms(step, jax.random.PRNGKey(99), st)
        state = st
    ecfg = env.config.estimator_config
    es = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), state.opp_track.est)
    pose = state.cars.pose.reshape(-1, 3)
    m = pose.shape[0]
    scans = 5.0 + jax.random.uniform(jax.random.PRNGKey(3), (m, 1080))
    t = jnp.reshape(state.time, (-1,))[0]
    routes = jax.vmap(lambda i: estimated.track_route(params.tracks, i))(jnp.repeat(state.track_id, 2))
    keys = jax.random.split(jax.random.PRNGKey(5), m)
    vel = jnp.array([1.0, 0.0, 0.0])
    whole = jax.jit(jax.vmap(lambda e, s, p, k, r: estimated.step(
        e, t, s, p, vel, p + jnp.array([2.0, 0.0, 0.0]), k, ecfg, r)))
    out["estimator_step_ms"] = _ms(whole, es, scans, pose, keys, routes)
    pred = jax.jit(jax.vmap(lambda e, p, r: E.estimator_predict(e, t, p, True, p, ecfg, r, jnp)))
    out["predict_route_ms"] = _ms(pred, es, pose, routes)
    pred0 = jax.jit(jax.vmap(lambda e, p: E.estimator_predict(e, t, p, True, p, ecfg, None, jnp)))
    out["predict_no_route_ms"] = _ms(pred0, es, pose)
    sn = ecfg.sensors
    det = jax.jit(jax.vmap(lambda s, e: lidar_detect.detect(
        jnp, s, E.LIDAR_ANGLE_MIN, E.LIDAR_ANGLE_INC, sn.detector, e.track.x[:2], e.track.initialized)))
    out["detect_ms"] = _ms(det, scans, es)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", type=int, default=256)
    ap.add_argument("--backend", default="jax", choices=("jax", "native", "auto"))
    ap.add_argument("--track", default="default")
    ap.add_argument("--compare-route", action="store_true",
                    help="first the previous route search over every point (its own process)")
    ap.add_argument("--route-search", default="coarse", choices=("coarse", "all"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.compare_route:  # a process of its own, so no compiled program is shared
        import subprocess
        import sys

        cmd = [sys.executable, __file__, "--envs", str(args.envs), "--backend", args.backend,
               "--track", args.track, "--route-search", "all"]
        subprocess.run(cmd, check=True)
    if args.route_search == "all":
        ukf.ROUTE_COARSE_POINTS = 10**9  # read at trace time: one pass over every point
    res = profile(args.envs, args.backend, load_trackset(args.track)[0])
    print(json.dumps({"route_search": "all points" if args.route_search == "all" else "coarse to fine",
                      "envs": args.envs, "filters": 2 * args.envs, "backend": args.backend,
                      "device": jax.devices()[0].platform, **res}), flush=True)


if __name__ == "__main__":
    main()
