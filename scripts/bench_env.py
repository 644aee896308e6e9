"""Benchmark the two-car env: env steps/s (both cars' scans, physics, collisions, reward, reset).

Each timed call is one jitted lax.scan of `repeats` VecEnv steps with random actions drawn in
the scan; compile time is measured apart. The last line printed is one JSON object
{"device": str, "results": [{"mode", "num_envs", "env_steps_per_s", "compile_s"}, ...]}.
Modes: "obs" (the 108 observed beams), "full" (all 1080), both with the fixed-budget JAX
marcher; "obs_native", "full_native" the same with the native CPU LiDAR kernel; and the baseline
"obs_plain16" (16 plain steps per beam, the obs mode's budget
before it marched to convergence: faster, but reads long grazing beams short); "estimated" the
full mode with every car's opponent estimator stepped inside the env
(EnvConfig(opponent_state="estimated")), "estimated_native" the same on the native kernel.

    python scripts/bench_env.py --json [--track default] [--sizes 1,64,1024,4096]
        [--modes obs,full,obs_plain16,estimated]
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from jaxrace.env.core import EnvConfig, RaceEnv
from jaxrace.env.wrappers import VecEnv
from jaxrace.tracks.registry import load_trackset

BASELINES = {"obs_plain16": ("obs", {"lidar_iterations": 16, "lidar_refine_iterations": 0}),
             "obs_native": ("obs", {"lidar_backend": "native"}),
             "full_native": ("full", {"lidar_backend": "native"}),
             "estimated": ("full", {"opponent_state": "estimated"}),
             "estimated_native": ("full", {"opponent_state": "estimated", "lidar_backend": "native"})}


def bench(mode: str, n: int, ts, min_time: float, iterations: int | None):
    scan_mode, kw = BASELINES.get(mode, (mode, {}))
    if iterations is not None:
        kw = {**kw, "lidar_iterations": iterations}
    env = RaceEnv(EnvConfig(scan_mode=scan_mode, **kw))
    venv = VecEnv(env, n)
    params = env.default_params(ts)
    repeats = max(4, min(200, 8192 // n))
    _obs, state = jax.jit(venv.reset)(jax.random.PRNGKey(0), params)

    def body(carry, key):
        state, acc = carry
        k1, k2 = jax.random.split(key)
        act = jax.random.uniform(k1, (n, env.num_agents, 2), minval=-1.0, maxval=1.0)
        obs, state, rew, _done, _info = venv.step(k2, state, act, params)
        return (state, acc + rew.sum() + obs.sum() * 1e-9), None

    @jax.jit
    def run(state, key):
        (state, acc), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(key, repeats))
        return state, acc

    t0 = time.perf_counter()
    state, acc = jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    calls, t0 = 0, time.perf_counter()
    while True:
        state, _acc = jax.block_until_ready(run(state, jax.random.PRNGKey(calls + 2)))
        calls += 1
        el = time.perf_counter() - t0
        if el >= min_time:
            break
    return {"mode": mode, "num_envs": n, "env_steps_per_s": round(n * repeats * calls / el, 1),
            "compile_s": round(compile_s, 3)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--track", default="default")
    ap.add_argument("--sizes", default="1,64,1024,4096")
    ap.add_argument("--modes", default="obs,full,obs_native,full_native,obs_plain16")
    ap.add_argument("--min-time", type=float, default=3.0)
    ap.add_argument("--iterations", type=int, default=None, help="LiDAR marching budget")
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    args = ap.parse_args()
    ts, _ = load_trackset(args.track)
    results = []
    for mode in args.modes.split(","):
        for n in (int(s) for s in args.sizes.split(",")):
            r = bench(mode, n, ts, args.min_time, args.iterations)
            results.append(r)
            if not args.json:
                print(json.dumps(r), flush=True)
    print(json.dumps({"device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
                      "track": args.track, "results": results}))


if __name__ == "__main__":
    main()
