"""Batched evaluation of an ego driver (car 0) against an opponent (car 1), and its metrics.

One episode per env, thousands of envs vmapped in one jitted program (`make_episodes`); the
per-episode record is reduced on the host by `summarize`. The closed loop with an estimated
opponent state (`run_estimated`) steps a small batch host-side, one control step per call,
rebuilding the ego's observation from `jaxrace.perception.sim.OpponentEstimator`.

Drivers (`Driver`): "policy" (deterministic mean action of a trained policy), "pure_pursuit"
(raceline pure pursuit at `speed` m/s) and "follow_the_gap" (LiDAR gap follower, `speed` m/s
maximum). The opponent spec "self" means the ego's own driver drives car 1 too.

    tracks, data = load_trackset(["default"])
    env, envp = eval_env(tracks)
    run = make_episodes(env, envp, Driver("pure_pursuit", 2.5), parse_opponent("pure_pursuit:1.5"))
    rec = run(None, jax.random.split(jax.random.PRNGKey(0), 1000))
    row = summarize(rec, data[0].lap_time_at_cap(3.0), control_dt(env, envp))

Units: m, s, rad throughout; rates are fractions of episodes in [0, 1].
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.env import drivers
from jaxrace.env.core import EnvConfig, EnvParams, RaceEnv
from jaxrace.observation import layout as OL
from jaxrace.sim import dynamics

__all__ = [
    "METRIC_KEYS",
    "Driver",
    "Policy",
    "control_dt",
    "eval_env",
    "load_policy",
    "make_episodes",
    "make_trace",
    "parse_opponent",
    "run_estimated",
    "summarize",
]

DRIVER_KINDS = ("policy", "pure_pursuit", "follow_the_gap")
METRIC_KEYS = ("episodes", "overtake_success", "overtake_rate", "collision_rate",
               "wall_collision_rate", "car_collision_rate", "opp_crash_rate", "timeout_rate",
               "time_to_overtake_s", "laps", "lap_rate", "lap_time_s", "best_lap_time_s",
               "lap_time_ref_s", "lap_time_ratio", "lateral_dev_m", "steer_rate_rad_s",
               "mean_speed_m_s")


@dataclasses.dataclass(frozen=True)
class Driver:
    """Who drives a car. kind: one of DRIVER_KINDS; speed: m/s (pure-pursuit target,
    follow-the-gap maximum); lookahead: m (pure pursuit)."""

    kind: str
    speed: float = 1.5
    lookahead: float = 0.6

    def __post_init__(self):
        if self.kind not in DRIVER_KINDS:
            raise ValueError(f"unknown driver kind {self.kind!r}; choose from {DRIVER_KINDS}")
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"driver speed must be a positive number (m/s), got {self.speed}")
        if not self.lookahead > 0:
            raise ValueError(f"lookahead must be > 0 m, got {self.lookahead}")

    @property
    def label(self) -> str:
        return "policy" if self.kind == "policy" else f"{self.kind}:{self.speed:g}"


def parse_opponent(spec: str) -> Driver | None:
    """"self" -> None (the ego's driver); "pure_pursuit[:SPEED]" / "follow_the_gap[:SPEED]"."""
    spec = spec.strip()
    if spec == "self":
        return None
    kind, _, sp = spec.partition(":")
    if kind not in ("pure_pursuit", "follow_the_gap"):
        raise ValueError(f"bad opponent {spec!r}: use 'self', 'pure_pursuit:SPEED' or "
                         "'follow_the_gap:SPEED' (SPEED in m/s)")
    try:
        speed = float(sp) if sp else 1.5
    except ValueError:
        raise ValueError(f"bad opponent speed in {spec!r} (expected m/s, e.g. 1.5)") from None
    return Driver(kind, speed)


@dataclasses.dataclass
class Policy:
    """A trained policy: `act(pparams, obs (..., 162)) -> actions (..., 2)` in [-1, 1]."""

    act: Callable
    pparams: Any
    config: Any = None  # the checkpoint's jaxrace.config.Config
    update: int | None = None


def load_policy(checkpoint, tracks) -> Policy:
    """Load the deterministic policy of a checkpoint (its directory or the run directory)."""
    from flax import serialization

    from jaxrace.train import checkpoint as ck
    from jaxrace.train.config import Config
    from jaxrace.train.ppo import PPO, RunningStats

    p = Path(checkpoint)
    if not (p / ck.META_FILE).is_file() and (p / "checkpoint" / ck.META_FILE).is_file():
        p = p / "checkpoint"
    sd, meta = ck.load_raw(p)
    cfg = Config.from_dict(meta["config"])
    cfg = cfg.replace(num_devices=1)
    ppo = PPO(cfg, tracks)
    target = ppo.net.init(jax.random.PRNGKey(0), jnp.zeros((1, OL.OBS_SIZE), jnp.float32))
    try:
        params = serialization.from_state_dict(target, sd["params"])
        norm = sd["obs_norm"]
        stats = RunningStats(jnp.asarray(norm["mean"]), jnp.asarray(norm["var"]),
                             jnp.asarray(norm["count"]))
    except (KeyError, ValueError, TypeError) as e:
        raise ck.CheckpointError(f"checkpoint {p} has no usable policy: {e}") from None
    params = jax.tree.map(jnp.asarray, params)

    def act(pp, obs):
        return ppo.act_deterministic(pp[0], pp[1], obs)

    return Policy(act, (params, stats), cfg, meta.get("update"))


def eval_env(tracks, policy: Policy | None = None, scan_mode: str = "obs",
             max_time: float | None = None, start_gap=(2.0, 8.0), sensor_noise: bool = False,
             **overrides) -> tuple[RaceEnv, EnvParams]:
    """(RaceEnv, EnvParams) for evaluation: car 1 starts start_gap m (uniform) ahead of car 0.

    With a policy, substeps / LiDAR budget / speed_max / max_time follow its training config.
    """
    g = tuple(float(x) for x in start_gap)
    if len(g) != 2 or not 0 < g[0] <= g[1]:
        raise ValueError(f"start_gap must be (min, max) m with 0 < min <= max, got {start_gap}")
    kw: dict = {}
    speed_max, mt = 3.0, 30.0
    if policy is not None and policy.config is not None:
        c = policy.config
        # the policy's own LiDAR budget in both modes: "full" then differs only in casting all
        # 1080 beams (the observed ones read the same ranges as in training)
        kw = {"substeps": c.substeps, "lidar_iterations": c.lidar_iterations,
              "lidar_refine_iterations": c.lidar_refine_iterations}
        speed_max, mt = float(c.speed_max), float(c.max_time)
    env = RaceEnv(EnvConfig(num_agents=2, scan_mode=scan_mode, sensor_noise=sensor_noise, **kw))
    mt = float(max_time) if max_time is not None else mt
    if not mt > 0:
        raise ValueError(f"max_time must be > 0 s, got {mt}")
    envp = env.default_params(tracks, max_time=mt, speed_max=speed_max, start_gap=g,
                              start_swap_prob=0.0, **overrides)
    return env, envp


def control_dt(env: RaceEnv, envp: EnvParams) -> float:
    """Seconds per control step."""
    return float(envp.dt) * env.config.substeps


def _num_steps(env, envp) -> int:
    return math.ceil(float(envp.max_time) / control_dt(env, envp)) + 1


def _action(driver: Driver, i: int, state, obs_i, envp, policy: Policy | None, pparams):
    if driver.kind == "policy":
        if policy is None:
            raise ValueError("a 'policy' driver needs a loaded Policy")
        return policy.act(pparams, obs_i)
    if driver.kind == "pure_pursuit":
        return drivers.pure_pursuit(state, envp, driver.lookahead, driver.speed)[i]
    return drivers.follow_the_gap(obs_i, envp, speed_max=driver.speed,
                                  speed_min=min(0.5, driver.speed))


def _actions(ego, opp, state, obs0, envp, policy, pparams):
    opp = ego if opp is None else opp
    a0 = _action(ego, 0, state, obs0, envp, policy, pparams)
    a1 = _action(opp, 1, state, state.last_obs[1], envp, policy, pparams)
    return jnp.stack([a0, a1])


def _speed(state):
    return state.cars.x[:, dynamics.IV]


def _init_rec():
    f = jnp.float32
    z = jnp.zeros((), f)
    return {"done": jnp.zeros((), bool), "crashed": z, "wall": z, "car": z, "opp_crashed": z, "timeout": z,
                "ahead": z, "overtakes": z, "laps": z, "lap_time": z, "best_lap_time": z, "t_overtake": -jnp.ones((), f),
                "distance": z, "time": z, "steps": z, "lat_sum": z, "dsteer_sum": z, "speed_sum": z}


def _update_rec(rec, st, st2, info, done):
    """Fold one env step (st -> st2 with its info / done) into an episode record."""
    f = jnp.float32
    live = ~rec["done"]
    end = live & done
    upd = lambda old, new: jnp.where(end, jnp.asarray(new, f), old)
    lt = info["lap_time"][0]
    lap_done = info["new_lap"][0] & (lt > 0)
    best = jnp.where(rec["best_lap_time"] > 0, jnp.minimum(rec["best_lap_time"], lt), lt)
    first_ot = live & (info["overtakes"][0] > 0) & (rec["t_overtake"] < 0)
    lf = live.astype(f)
    return {
        "done": rec["done"] | done,
        "crashed": upd(rec["crashed"], info["terminated"][0]),
        "wall": upd(rec["wall"], info["wall_collision"][0]),
        "car": upd(rec["car"], info["car_collision"].any()),
        "opp_crashed": upd(rec["opp_crashed"], info["terminated"][1]),
        "timeout": upd(rec["timeout"], info["timeout"][0] & ~info["crashed"].any()),
        "ahead": upd(rec["ahead"], st2.lead[0] & ~info["terminated"][0]),
        "overtakes": upd(rec["overtakes"], info["overtakes"][0]),
        "laps": upd(rec["laps"], info["laps"][0]),
        "lap_time": jnp.where(live & (rec["lap_time"] == 0) & (lt > 0), lt, rec["lap_time"]),
        "best_lap_time": jnp.where(live & lap_done, best, rec["best_lap_time"]),
        "t_overtake": jnp.where(first_ot, info["time"], rec["t_overtake"]),
        "distance": upd(rec["distance"], st2.race_pos[0] - st2.start_pos[0]),
        "time": upd(rec["time"], info["time"]),
        "steps": rec["steps"] + lf,
        "lat_sum": rec["lat_sum"] + lf * jnp.abs(info["lat"][0]),
        "dsteer_sum": rec["dsteer_sum"] + lf * jnp.abs(st2.prev_action[0, 0] - st.prev_action[0, 0]),
        "speed_sum": rec["speed_sum"] + lf * _speed(st2)[0],
    }


def _trace_step(st2, info, live):
    out = {"pose": info["pose"], "speed": _speed(st2), "crashed": info["crashed"],
               "overtakes": info["overtakes"][0], "live": live, "time": info["time"]}
    if "scan" in info:
        out["scan"] = info["scan"][0]
    return out


def _episode_fn(env: RaceEnv, envp: EnvParams, ego: Driver, opp: Driver | None,
                policy: Policy | None, trace: bool):
    steps = _num_steps(env, envp)

    def one(pparams, key):
        _, st = env.reset(key, envp)

        def body(c, k):
            st, rec = c
            act = _actions(ego, opp, st, st.last_obs[0], envp, policy, pparams)
            _, st2, _, done, info = env.step(k, st, act, envp)
            live = ~rec["done"]
            rec2 = _update_rec(rec, st, st2, info, done)
            return (st2, rec2), (_trace_step(st2, info, live) if trace else None)

        (_, rec), ys = jax.lax.scan(body, (st, _init_rec()), jax.random.split(key, steps))
        rec.pop("done")
        if trace:
            first = {"pose": st.cars.pose, "speed": _speed(st), "crashed": jnp.zeros((2,), bool),
                         "overtakes": jnp.zeros((), jnp.int32), "live": jnp.ones((), bool),
                         "time": jnp.zeros((), jnp.float32)}
            if "scan" in ys:
                first["scan"] = ys["scan"][0]
            ys = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, ys)
            return rec, ys
        return rec

    return one


def make_episodes(env: RaceEnv, envp: EnvParams, ego: Driver, opp: Driver | None,
                  policy: Policy | None = None) -> Callable:
    """Jitted `run(pparams, keys (E, 2)) -> rec`: one episode per key, all vmapped.

    rec: dict of (E,) numpy arrays (see `summarize`). pparams: policy.pparams or None.
    """
    if (ego.kind == "policy" or (opp is not None and opp.kind == "policy")) and policy is None:
        raise ValueError("the 'policy' driver needs a policy (checkpoint)")
    one = _episode_fn(env, envp, ego, opp, policy, trace=False)
    fn = jax.jit(jax.vmap(one, (None, 0)))
    compiled = {}

    def compile(pparams, keys):
        """Ahead-of-time compile for this batch size (run() reuses it)."""
        keys = jnp.asarray(keys)
        if keys.ndim != 2:
            raise ValueError(f"keys must be (E, 2) PRNG keys, got shape {keys.shape}")
        if keys.shape not in compiled:
            compiled[keys.shape] = fn.lower(pparams, keys).compile()
        return compiled[keys.shape]

    def run(pparams, keys):
        keys = jnp.asarray(keys)
        return jax.tree.map(np.asarray, compile(pparams, keys)(pparams, keys))

    run.compile = compile
    return run


def make_trace(env: RaceEnv, envp: EnvParams, ego: Driver, opp: Driver | None,
               policy: Policy | None = None) -> Callable:
    """Jitted `trace(pparams, key) -> (rec, trace)` of one episode, step by step.

    trace (numpy): pose (T, 2, 3), speed (T, 2) m/s, crashed (T, 2), overtakes (T,), live (T,)
    (False after the episode ended), time (T,) s, and scan (T, 1080) m of car 0 when the env is
    in full scan mode. Row 0 is the start.
    """
    fn = jax.jit(_episode_fn(env, envp, ego, opp, policy, trace=True))
    return lambda pparams, key: jax.tree.map(np.asarray, fn(pparams, key))


def run_estimated(env: RaceEnv, envp: EnvParams, ego: Driver, opp: Driver | None,
                  policy: Policy, keys, seed: int = 0, trace_first: bool = True):
    """Closed loop with the ego's opponent state from the OpponentEstimator (host-side).

    env must be in full scan mode. The E episodes (keys (E, 2)) step together, one jitted batch
    step per control step; each env has its own estimator. Returns (rec like make_episodes',
    trace of episode 0 with est_pose (T, 3) and est_ok (T,) added, or None).
    """
    from jaxrace.observation.builder import build_observation, project
    from jaxrace.perception.sim import OpponentEstimator

    if env.config.scan_mode != "full":
        raise ValueError("run_estimated needs EnvConfig(scan_mode='full')")
    if ego.kind != "policy" or policy is None:
        raise ValueError("run_estimated evaluates a policy ego (the baselines ignore the "
                         "opponent's state)")
    keys = jnp.asarray(keys)
    n = keys.shape[0]
    steps = _num_steps(env, envp)
    step_keys = jax.vmap(lambda k: jax.random.split(k, steps))(keys)  # (E, T, 2)

    reset = jax.jit(jax.vmap(env.reset, (0, None)))

    @jax.jit
    def step(pparams, st, obs0, rec, k):
        def one(st, o0, rec, k):
            act = _actions(ego, opp, st, o0, envp, policy, pparams)
            _, st2, _, done, info = env.step(k, st, act, envp)
            live = ~rec["done"]
            return st2, _update_rec(rec, st, st2, info, done), _trace_step(st2, info, live)
        return jax.vmap(one)(st, obs0, rec, k)

    _, st = reset(keys, envp)
    rec = jax.vmap(lambda _: _init_rec())(jnp.arange(n))
    ts = envp.tracks
    tid = np.asarray(st.track_id)
    line_all = np.asarray(ts.line_xy)
    length_all = np.asarray(ts.length)
    ests = [OpponentEstimator(seed=seed + i) for i in range(n)]
    for e in ests:
        e.reset()
    obs0 = np.asarray(st.last_obs[:, 0])
    tr = None
    if trace_first:
        p0 = np.asarray(st.cars.pose[0])
        tr = {"pose": [p0], "speed": [np.zeros(2)], "crashed": [np.zeros(2, bool)],
                  "overtakes": [0], "live": [True], "time": [0.0], "scan": [None],
                  "est_pose": [np.full(3, np.nan)], "est_ok": [False]}
    for t in range(steps):
        st, rec, ys = step(policy.pparams, st, jnp.asarray(obs0), rec, step_keys[:, t])
        done_h = np.asarray(rec["done"])
        live_h = np.asarray(ys["live"])
        if not live_h.any():
            break
        scan = np.asarray(ys["scan"])
        pose = np.asarray(ys["pose"])
        x = np.asarray(st.cars.x)
        vel = np.stack([x[:, 0, dynamics.IV] * np.cos(x[:, 0, dynamics.ISLIP]),
                        x[:, 0, dynamics.IV] * np.sin(x[:, 0, dynamics.ISLIP]),
                        x[:, 0, dynamics.IYAW_RATE]], -1)
        s_all, lat_all = np.asarray(st.s), np.asarray(st.lat)
        prev = np.asarray(st.prev_action)
        tnow = float(np.asarray(ys["time"])[0])
        obs0 = np.asarray(st.last_obs[:, 0]).copy()
        for i in range(n):
            if done_h[i]:
                continue
            pw, vb, ok = ests[i].update(tnow, scan[i], pose[i, 0], vel[i], opp_pose=pose[i, 1])
            line, length = line_all[tid[i]], float(length_all[tid[i]])
            if ok:
                s_opp, _, _ = project(np, line, length, pw[None, :2])
                s_opp = float(s_opp[0])
                gap = (s_opp - s_all[i, 0] + length / 2) % length - length / 2
            else:
                pw, vb, s_opp, gap = pose[i, 0], np.zeros(3), float(s_all[i, 0]), 0.0
            obs0[i] = build_observation(
                np, scan[i, ::OL.BEAM_STRIDE], pose[i, 0].astype(np.float64), vel[i],
                np.asarray(pw, float), np.asarray(vb, float), 1.0 if ok else 0.0, line, length,
                float(s_all[i, 0]), float(lat_all[i, 0]), s_opp, gap, prev[i, 0])
            if i == 0 and tr is not None:
                tr["est_pose"].append(np.asarray(pw, float) if ok else np.full(3, np.nan))
                tr["est_ok"].append(bool(ok))
        if tr is not None:
            if done_h[0] and len(tr["est_pose"]) < len(tr["pose"]) + 1:
                tr["est_pose"].append(np.full(3, np.nan))
                tr["est_ok"].append(False)
            tr["pose"].append(pose[0])
            tr["speed"].append(np.asarray(ys["speed"])[0])
            tr["crashed"].append(np.asarray(ys["crashed"])[0])
            tr["overtakes"].append(int(np.asarray(ys["overtakes"])[0]))
            tr["live"].append(bool(live_h[0]))
            tr["time"].append(tnow)
            tr["scan"].append(scan[0])
    rec = {k: np.asarray(v) for k, v in rec.items() if k != "done"}
    if tr is not None:
        tr["scan"][0] = tr["scan"][1] if len(tr["scan"]) > 1 else np.full(OL.NUM_BEAMS_FULL,
                                                                          np.inf)
        tr = {k: np.asarray(v) for k, v in tr.items()}
    return rec, tr


def _mean_or_none(x) -> float | None:
    x = np.asarray(x, float)
    return float(x.mean()) if x.size else None


def summarize(rec: dict, ref_lap_time: float | None, ctrl_dt: float) -> dict:
    """Metrics of per-episode records (host numpy); None where no episode qualifies.

    overtake_success: car 0 overtook, is ahead at the end and did not crash. collision_rate:
    car 0 crashed (wall or car); wall_ / car_collision_rate: car 0 hit a wall / any car-car
    contact. time_to_overtake_s: mean time of the first overtake (episodes with one). laps: mean
    completed laps; lap_time_s: mean first lap from the standing start (episodes with one);
    lap_time_ratio = lap_time_s / ref_lap_time. lateral_dev_m: mean |lateral error| to the
    raceline; steer_rate_rad_s: mean |change of the steering command| per second.
    """
    r = {k: np.asarray(v, float) for k, v in rec.items()}
    n = int(r["crashed"].size)
    if n == 0:
        raise ValueError("no episodes to summarize")
    steps = np.maximum(r["steps"].sum(), 1.0)
    ot = r["t_overtake"] >= 0
    lap = r["lap_time"] > 0
    best = r["best_lap_time"] > 0
    lt = _mean_or_none(r["lap_time"][lap])
    out = {
        "episodes": n,
        "overtake_success": float(np.mean((r["overtakes"] > 0) & (r["ahead"] > 0))),
        "overtake_rate": float(np.mean(ot)),
        "collision_rate": float(np.mean(r["crashed"])),
        "wall_collision_rate": float(np.mean(r["wall"])),
        "car_collision_rate": float(np.mean(r["car"])),
        "opp_crash_rate": float(np.mean(r["opp_crashed"])),
        "timeout_rate": float(np.mean(r["timeout"])),
        "time_to_overtake_s": _mean_or_none(r["t_overtake"][ot]),
        "laps": float(np.mean(r["laps"])),
        "lap_rate": float(np.mean(lap)),
        "lap_time_s": lt,
        "best_lap_time_s": _mean_or_none(r["best_lap_time"][best]),
        "lap_time_ref_s": float(ref_lap_time) if ref_lap_time else None,
        "lap_time_ratio": (lt / float(ref_lap_time)) if (lt and ref_lap_time) else None,
        "lateral_dev_m": float(r["lat_sum"].sum() / steps),
        "steer_rate_rad_s": float(r["dsteer_sum"].sum() / (steps * ctrl_dt)),
        "mean_speed_m_s": float(r["speed_sum"].sum() / steps),
    }
    return out
