"""Latency and parity of the car module (jaxrace.car) against the JAX policy and env.

    python scripts/bench_inference.py policy.npz --json [--track NAME] [--envs 20 --steps 500]

1. Simulates `envs` x `steps` control steps of the two-car env (scan_mode="full"; both cars
   drive pure pursuit with action noise, so states cover the track and the cars' interaction).
2. Parity: rebuilds car 0's observation of every step with ObservationBuilder from the car
   state + the raw 1080-beam scan (windowed projection as on the car) -> max_abs_err_obs
   (observation units) and max_abs_err_s (m) against the env; the numpy mean action of every
   simulated observation (single-call path) and of `random` Gaussian observations against the
   trainer's JAX policy -> max_abs_err_act (simulated), max_abs_err_act_random ([-1, 1] units).
3. Latency, numpy pinned to one CPU core (BLAS threads 1): `act_us` per Policy.act call and
   `obs_act_us` per ObservationBuilder.build + Policy.act, medians over consecutive simulated
   steps (p99 alongside). Contended machines read high.

The last line printed is one JSON object with act_us, obs_act_us, max_abs_err_act,
max_abs_err_obs and extras. max_abs_err_obs seeds each episode's race gap with the env's (the
env starts race_pos at the nominal spawn arc lengths, mm off the spawn poses' projections) and
leaves out heading_vertex_flips (steps whose heading-error slot differs by one raceline
segment's heading change because s lies exactly on a vertex, see main); max_abs_err_obs_raw and
obs_err_by_slot_raw are the car module as it runs on the car, without either.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import sys
import time

import numpy as np

from jaxrace.car import ObservationBuilder, Policy
from jaxrace.observation import layout as OL


def simulate(policy: Policy, track: str, envs: int, steps: int, seed: int) -> dict:
    """(steps, envs, ...) numpy records of a two-car rollout with the full scan."""
    import jax
    import jax.numpy as jnp

    from jaxrace.env import drivers
    from jaxrace.env.core import EnvConfig, RaceEnv
    from jaxrace.env.wrappers import VecEnv
    from jaxrace.tracks.registry import load_trackset

    ts, _ = load_trackset([track])
    env_meta = policy.meta.get("env", {})
    kw = {k: env_meta[k] for k in ("substeps", "lidar_iterations", "lidar_refine_iterations")
          if k in env_meta}
    env = RaceEnv(EnvConfig(num_agents=2, scan_mode="full", **kw))
    params = env.default_params(ts, max_time=1e4, steer_max=policy.steer_max,
                                speed_min=policy.speed_min, speed_max=policy.speed_max)
    venv = VecEnv(env, envs)
    pp = jax.vmap(drivers.pure_pursuit, (0, None, None, None))

    @jax.jit
    def roll(key):
        _, st = venv.reset(key, params)

        def body(st, k):
            k1, k2 = jax.random.split(k)
            a = pp(st, params, 1.5, jnp.array([2.4, 1.5]))
            a = jnp.clip(a + 0.25 * jax.random.normal(k1, a.shape), -1.0, 1.0)
            obs, st2, _, _, info = venv.step(k2, st, a, params)
            return st2, dict(obs=obs[:, 0], scan=info["scan"][:, 0], pose=st2.cars.pose,
                             vel=st2.cars.body_velocity, s=st2.s[:, 0], prev=st2.prev_action[:, 0],
                             gap=st2.race_pos[:, 1] - st2.race_pos[:, 0],
                             valid=info["valid"])

        return jax.lax.scan(body, st, jax.random.split(key, steps))[1]

    return jax.tree.map(np.asarray, roll(jax.random.PRNGKey(seed)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("policy", help="exported policy file (.npz)")
    ap.add_argument("--track", default=None, help="track to simulate (default: the policy's)")
    ap.add_argument("--envs", type=int, default=20)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--random", type=int, default=10000, help="random observations for parity")
    ap.add_argument("--timed", type=int, default=2000, help="timed calls per measurement")
    ap.add_argument("--cpu", type=int, default=None, help="core to pin to (default: first)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="only the JSON line")
    args = ap.parse_args(argv)
    log = (lambda *a: None) if args.json else print

    pol = Policy.load(args.policy)
    track = args.track or pol.track
    if track is None:
        ap.error("the policy names no track; give --track")
    t0 = time.perf_counter()
    rec = simulate(pol, track, args.envs, args.steps, args.seed)
    log(f"simulated {args.envs} x {args.steps} steps in {time.perf_counter() - t0:.1f} s")

    # ---------------------------------------------------------------- parity: observations
    if pol.raceline_xy is None:
        ap.error("the policy file has no raceline")
    T, E = rec["obs"].shape[:2]
    v = rec["vel"]

    def rebuild(seed_gap: bool):
        """Car 0's obs rebuilt from state + scan; seed_gap: start each episode's race gap at the
        env's (the env starts race_pos at the nominal spawn arc lengths, not at the projections
        of the jittered spawn poses, an offset of up to a few mm the car cannot know)."""
        built = np.empty_like(rec["obs"])
        s_err = 0.0
        for e in range(E):
            b = ObservationBuilder.from_policy(pol)
            for t in range(T):
                if t == 0 or not rec["valid"][t, e]:
                    b.reset(float(rec["gap"][t, e]) if seed_gap else None)
                built[t, e] = b.build(rec["scan"][t, e], rec["pose"][t, e, 0], v[t, e, 0],
                                      rec["prev"][t, e], rec["pose"][t, e, 1], v[t, e, 1])
                s_err = max(s_err, abs(b.s_ego - float(rec["s"][t, e])))
        return np.abs(built - rec["obs"]), s_err

    diff_raw, s_err = rebuild(False)
    diff, _ = rebuild(True)
    by_slot = {k: float(diff_raw[..., lo:hi].max()) for k, (lo, hi) in OL.SLOTS.items()}
    # The heading error (slot 112) uses the heading of the raceline segment under s, which
    # jumps at vertices; when s lies exactly on one (the projection's t clipped to 0/1), the
    # env's fused float32 XLA arithmetic (x / (L / N) evaluated as x * (N / L)) and numpy's
    # may pick the two neighbouring segments.
    h = OL.EGO_ERR[0] + 1
    ds = float(pol.raceline_length) / len(pol.raceline_xy)
    frac = (rec["s"] / ds) % 1.0
    at_vertex = np.minimum(frac, 1.0 - frac) < 1e-3
    others = np.delete(diff, h, axis=-1).max(-1)
    flip = (diff[..., h] > 1e-5) & at_vertex & (others <= 1e-5)
    err_obs = float(np.where(flip[..., None], 0.0, diff).max())
    err_obs_raw = float(diff_raw.max())

    # ---------------------------------------------------------------- parity: actions
    from jaxrace.train.export import flax_params_from_policy, jax_reference_policy

    ref = jax_reference_policy(flax_params_from_policy(pol), pol.obs_mean, pol.obs_var,
                               pol.meta["config"])
    sim_obs = rec["obs"].reshape(-1, rec["obs"].shape[-1])
    want = np.asarray(ref(sim_obs))
    got = np.stack([pol.act_normalized(o) for o in sim_obs])
    err_act = float(np.abs(got - want).max())
    rng = np.random.default_rng(args.seed)
    rnd = (pol.obs_mean + 2.0 * np.sqrt(pol.obs_var) * rng.normal(
        size=(args.random, sim_obs.shape[-1]))).astype(np.float32)
    err_rand = float(np.abs(pol.act_normalized(rnd) - np.asarray(ref(rnd))).max())
    log(f"parity: obs {err_obs:.2e} (raw {err_obs_raw:.2e}; {int(flip.sum())} heading vertex "
        f"flips), s {s_err:.1e} m, act sim {err_act:.2e}, "
        f"act random {err_rand:.2e}")

    # ---------------------------------------------------------------- latency (one core)
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[0] if args.cpu is None else args.cpu
    os.sched_setaffinity(0, {cpu})
    pc = time.perf_counter_ns
    n = min(args.timed, T)

    def timed(fn, count):
        out = np.empty(count)
        for k in range(count):
            t = pc()
            fn(k)
            out[k] = pc() - t
        return out / 1e3

    for k in range(200):  # warm up
        pol.act(sim_obs[k % len(sim_obs)])
    t_act = timed(lambda k: pol.act(rec["obs"][k % T, 0]), args.timed)
    b = ObservationBuilder.from_policy(pol)
    b.build(rec["scan"][0, 0], rec["pose"][0, 0, 0], v[0, 0, 0], rec["prev"][0, 0],
            rec["pose"][0, 0, 1], v[0, 0, 1])

    def obs_act(k):
        t = k % n
        o = b.build(rec["scan"][t, 0], rec["pose"][t, 0, 0], v[t, 0, 0], rec["prev"][t, 0],
                    rec["pose"][t, 0, 1], v[t, 0, 1])
        pol.act(o)

    def obs_only(k):
        t = k % n
        b.build(rec["scan"][t, 0], rec["pose"][t, 0, 0], v[t, 0, 0], rec["prev"][t, 0],
                rec["pose"][t, 0, 1], v[t, 0, 1])

    t_oa = timed(obs_act, args.timed)
    t_o = timed(obs_only, args.timed)
    os.sched_setaffinity(0, set(cpus))
    load = os.getloadavg()[0]
    res = {
        "act_us": round(float(np.median(t_act)), 1),
        "obs_act_us": round(float(np.median(t_oa)), 1),
        "obs_us": round(float(np.median(t_o)), 1),
        "act_us_p99": round(float(np.percentile(t_act, 99)), 1),
        "obs_act_us_p99": round(float(np.percentile(t_oa, 99)), 1),
        "max_abs_err_act": err_act,
        "max_abs_err_act_random": err_rand,
        "max_abs_err_obs": err_obs,
        "max_abs_err_obs_raw": err_obs_raw,
        "heading_vertex_flips": int(flip.sum()),
        "obs_err_by_slot_raw": by_slot,
        "max_abs_err_s_m": s_err,
        "n_sim_obs": len(sim_obs),
        "n_random_obs": int(args.random),
        "hidden": pol.meta["hidden"],
        "cpu": cpu,
        "load_avg_1min": round(load, 2),
        "track": str(track),
    }
    log(f"latency (core {cpu}, load {load:.1f}): act {res['act_us']} us, obs+act "
        f"{res['obs_act_us']} us (p99 {res['act_us_p99']} / {res['obs_act_us_p99']})")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
