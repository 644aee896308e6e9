"""Pure-JAX self-play PPO for RaceEnv (PureJaxRL-style `make_train`, fully jittable).

    train = make_train(cfg)                     # cfg: jaxrace.config.Config
    state, metrics = jax.jit(train)(key)        # metrics: dict of (num_updates,) arrays
    # a sweep: one program over seeds x hyperparameters
    state, metrics = jax.jit(jax.vmap(train))(keys, hparams_batch)

    ppo = PPO(cfg)                               # the pieces, for a host loop with checkpoints
    state = jax.jit(ppo.init)(key)
    state, metrics = jax.jit(ppo.train_chunk, static_argnums=1)(state, 10)

One update = a rollout of `num_steps` control steps of every env (lax.scan over the vmapped env),
GAE, then `update_epochs` passes over `num_minibatches` shuffled minibatches with the clipped
PPO objective, a clipped value loss, an entropy bonus, global-norm gradient clipping and Adam
(learning rate traced, optionally annealed linearly to 0 per minibatch step over
`hparams.anneal_updates` updates, also traced).

Self-play batching. Each env's cars are split into learner rows and opponent rows. Envs are laid
out (per device) as [scripted | pool | self-play] (counts from Config.env_split). Car 0 of every
env is a learner; the other cars are learners only in self-play envs, where the same policy
drives them. In scripted envs they drive pure pursuit at a per-episode speed; in pool envs they
replay a past snapshot (ring buffer of params + normaliser in the train state, one slot drawn
per env and episode). The learner rows of a step are gathered (statically) into R rows
(car 0 of all N envs, then the other cars of the self-play envs), so both cars' transitions of
self-play envs train the policy and no opponent data is discarded or mixed up in GAE.

GAE and the env's next-step auto-reset. For a learner row at step t with next obs o_{t+1}:
    delta_t = r_t + gamma V(o_{t+1}) (1 - terminated_t) - V(o_t)
    A_t     = valid_t * (delta_t + gamma lambda (1 - done_t) A_{t+1})
terminated_t is this car's crash (no bootstrap). An episode ended by the time limit or by the
*other* car's crash has done=True but terminated=False, so it bootstraps from V of the final
obs -- which is exactly o_{t+1}: the done step returns the final obs and the next (invalid) step
acts on it. The invalid reset step (info["valid"]=False) gets A=0, weight 0 in every loss term,
and the (1 - done) factor cuts the recursion there.

Observation normalisation: running mean/var (Chan's parallel merge) of every car's raw obs,
kept in the train state (`obs_norm`, exported with the policy). A rollout uses the stats at its
start, stores the normalised obs it acted on (so the first epoch's ratio is exactly 1) and the
stats are updated after the PPO epochs.

Data parallelism (Config.num_devices = D > 1). The env batch is split over a 1-D
`jax.sharding.Mesh` axis "data" with `jax.shard_map`: env state and per-env opponent data are
sharded, params / optimizer state / normaliser / key replicated. Each device simulates its
N / D envs (keys folded with the device index), computes local gradients, and they are summed
with `lax.psum` (losses are normalised by the global weight count, so the result is the gradient
of the global-batch loss); advantage and observation statistics are also global (psum).
Multi-host: call `jax.distributed.initialize()` (coordinator address, process count and id, or
the cluster's auto-detection) in every process before anything touches JAX; `jax.devices()` then
lists all hosts' devices, `PPO` builds the mesh over the first `num_devices` of them, and the
train state is created directly sharded by `jax.jit(ppo.init)` (out specs from shard_map), so
no host ever holds the global env batch. Every process must run the same program.

Training over a track pool (Config.uses_track_pool). The trainer loads the training tracks
(Config.track plus Config.track_pool generated ones of `jaxrace.tracks.pool`, TRAIN_SEEDS only:
`load_training_tracks`) on the host; the env batch runs on `tracks_per_batch` of them at a time,
a TrackSet held in the train state (`TrainState.tracks`, replicated, its packed distance-field
buffer padded to a fixed capacity: the largest subset's cells) so that the compiled programs
take it as an input. `PPO.refresh_tracks(state)` (host side, between chunks) swaps in the subset
of the current refresh period -- drawn deterministically from (seed, update // every), so a
resumed run gets the same tracks -- with identical shapes (no recompilation) and restarts every
env's episode on it. Scripted opponents draw per episode: follow-the-gap or pure pursuit with a
lateral offset (Config.opp_ftg_prob, opp_offset, opp_offset_prob), pulled in where the offset
line nears a wall (`safe_offset`), at the drawn speed capped by the raceline's speed profile
(`jaxrace.env.drivers.profile_speed`).

Imitation of a privileged expert (Config.expert_coef > 0). Each rollout step also labels every
learner row with the action of the scripted passer (`jaxrace.env.drivers.passer`, which reads
the true states of both cars and the track's room) on the state the learner acted on, and the
loss adds expert_coef x the mean squared difference between the policy's mode action and that
label (weighted like every term; falling linearly to Config.expert_floor x expert_coef over
Config.expert_updates updates).
Labels on the learner's own states, not on the expert's, so the policy learns what to do from
wherever it drives (the DAgger idea), while PPO's reward keeps shaping it.
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxrace.env import drivers
from jaxrace.env.core import EnvParams, RaceEnv, Randomization
from jaxrace.env.wrappers import VecEnv
from jaxrace.train.config import Config, HyperParams
from jaxrace.train.networks import make_dist
from jaxrace.train.policy import (
    RunningStats,
    distribution,
    env_config,
    env_param_kwargs,
    make_network,
    normalize,
)

__all__ = [
    "AXIS",
    "PPO",
    "OpponentState",
    "TrainState",
    "Transition",
    "compute_gae",
    "expert_weight",
    "load_training_tracks",
    "make_train",
    "safe_offset",
    "training_track_paths",
]

AXIS = "data"


# ------------------------------------------------------------------------------------- state


@struct.dataclass
class OpponentState:
    """Opponent data: snapshot pool (replicated) and per-env choices (sharded with the envs)."""

    pool_params: Any  # params with a leading pool_size axis, or None
    pool_norm: Any  # RunningStats with a leading pool_size axis, or None
    pool_count: jax.Array  # () int32 snapshots written so far
    pool_idx: jax.Array  # (n_pool,) int32 slot each pool env replays this episode
    speed: jax.Array  # (n_scripted,) m/s target speed of each scripted env this episode
    offset: jax.Array  # (n_scripted,) m lateral offset of the pure-pursuit line this episode
    ftg: jax.Array  # (n_scripted,) bool: follow-the-gap drives this episode


@struct.dataclass
class TrainState:
    """Everything a run needs to continue bit-for-bit (what checkpoints store)."""

    params: Any
    opt_state: Any
    obs_norm: RunningStats
    env_state: Any  # batched EnvState (its last_obs is the current raw observation)
    opp: OpponentState
    key: jax.Array  # (2,) uint32
    update: jax.Array  # () int32 updates done
    hparams: HyperParams
    tracks: Any = None  # the active TrackSet in track-pool mode (else None: PPO.tracks)
    track_ids: Any = None  # (tracks_per_batch,) int32 pool indices of `tracks` (pool mode)


class Transition(NamedTuple):
    """Learner rows of a rollout, each (T, R, ...)."""

    obs: jax.Array  # normalised obs the policy acted on
    raw_action: jax.Array  # (.., 2) raw sample (pre-tanh for the tanh distribution)
    logp: jax.Array
    value: jax.Array
    reward: jax.Array  # scaled by Config.reward_scale
    done: jax.Array  # env episode ended at this step
    terminated: jax.Array  # this car crashed at this step (no bootstrap)
    valid: jax.Array  # False on the auto-reset step (dropped)
    expert: Any = None  # (.., 2) the passer's env action on the same state (Config.expert_coef)


# ------------------------------------------------------------------------------------- GAE


def expert_weight(cfg: Config, update):
    """The imitation term's weight at `update` (the number of updates done before this one):
    expert_coef, falling linearly to expert_floor x expert_coef over expert_updates updates
    (constant when expert_updates is 0)."""
    w = jnp.float32(cfg.expert_coef)
    if cfg.expert_updates > 0:
        left = jnp.clip(1.0 - jnp.asarray(update, jnp.float32) / cfg.expert_updates, 0.0, 1.0)
        w = w * (cfg.expert_floor + (1.0 - cfg.expert_floor) * left)
    return w


def compute_gae(reward, value, last_value, done, terminated, valid, gamma, lam):
    """Advantages and value targets (T, R) under the env's next-step auto-reset.

    reward, value, done, terminated, valid: (T, R); last_value: (R,) = V(obs after the last step).
    Bootstraps on truncation (done & ~terminated) from V(next obs), not on a crash, zeroes the
    invalid reset steps and cuts the recursion after done. See the module docstring.
    """
    f = jnp.float32
    next_value = jnp.concatenate([value[1:], last_value[None]], axis=0)
    delta = reward + gamma * next_value * (1.0 - terminated.astype(f)) - value
    notdone = 1.0 - done.astype(f)
    vmask = valid.astype(f)

    def body(acc, x):
        d, nd, vm = x
        acc = (d + gamma * lam * nd * acc) * vm
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(last_value), (delta, notdone, vmask),
                          reverse=True)
    return adv, adv + value


# ------------------------------------------------------------------------------------- tracks


def training_track_paths(cfg: Config, workers: int | None = None) -> list[str]:
    """Map yamls of every track a Config trains on: Config.track (resolved) then the generated
    pool tracks (made or reused from the cache by `jaxrace.tracks.pool.make_pool`)."""
    from jaxrace.tracks.pool import make_pool
    from jaxrace.tracks.registry import resolve_track

    paths = [str(resolve_track(t)) for t in cfg.track]
    if cfg.track_pool:
        from jaxrace.tracks.families import FAMILIES

        fams = tuple(cfg.track_pool_families) or FAMILIES
        w = workers if workers is not None else min(4, os.cpu_count() or 1)
        paths += [str(p) for p in make_pool(cfg.pool_seeds(), fams, workers=w, width=cfg.pool_width)]
    return paths


def load_training_tracks(cfg: Config) -> list:
    """Host TrackData of every training track (`training_track_paths`), in that order."""
    from jaxrace.tracks.registry import load_track

    return [load_track(p) for p in training_track_paths(cfg)]


OFFSET_CLEARANCE = 0.3  # m of wall distance below which an offset line is pulled in


def safe_offset(state, tracks, offset):
    """(A,) lateral offsets (m) of one env's cars that keep an offset pure-pursuit line off the
    walls: `offset` scaled by clip((d - c) / c, 0, 1), d the distance field (m) at the point
    `offset` m beside the raceline at each car's arc length, c = OFFSET_CLEARANCE (0 at the
    wall, the full offset from 2c of free room)."""
    from jaxrace.observation.builder import beside_line
    from jaxrace.tracks.registry import distance_at

    line = tracks.line_xy[state.track_id]
    length = tracks.length[state.track_id]
    off = jnp.broadcast_to(offset, state.s.shape)
    q, _ = beside_line(jnp, line, length, state.s, off)
    d = distance_at(tracks, state.track_id, q)
    c = OFFSET_CLEARANCE
    return off * jnp.clip((d - c) / c, 0.0, 1.0)


# ------------------------------------------------------------------------------------- PPO


class PPO:
    """The trainer's pure functions for one Config (see the module docstring).

    tracks: a TrackSet to train on (default: load Config.track); in track-pool mode
    (Config.uses_track_pool) instead None or the list of host TrackData of all training tracks
    (default: `load_training_tracks`). All public methods but `refresh_tracks` are pure and
    jittable; with num_devices > 1 they are shard_map-wrapped over `self.mesh`.

    Per-update metrics (`update` returns a dict of scalars; NaN where no episode ended):
    episode stats of car 0 over the episodes that ended in the rollout -- episodes (count),
    return (env reward units), length (steps), laps, lap_time (s, of the last completed lap),
    overtakes, crash (car 0 crashed), collisions (any car crashed), car_collisions, ahead (car 0
    leads at the end and did not crash); pp_ahead / pp_collisions: the same in scripted-opponent
    envs; reward: mean scaled reward per valid learner step; and the learner's loss, pg_loss,
    v_loss, entropy, approx_kl, clip_frac, grad_norm (before clipping), lr (the annealed step
    size), std (mean action std), explained_var. Episodes that a track refresh restarts end
    neither by a crash nor by the time limit and are not counted: with track_refresh_every x
    num_steps shorter than an episode, every counted episode is a crash (collisions reads 1.0).
    collisions_per_min does not depend on where episodes end: the episodes that ended in a
    collision of any car per minute of driving (the learner envs' live steps x the control
    period), the training figure to watch with refresh on. The evaluator's rates (jaxrace.eval)
    are the ones to compare policies by.
    """

    def __init__(self, config: Config, tracks=None):
        if not isinstance(config, Config):
            raise TypeError(f"config must be a jaxrace.config.Config, got {type(config)}")
        self.cfg = cfg = config
        self.pool = None  # host TrackData of all training tracks (pool mode)
        if cfg.uses_track_pool:
            tracks = self._setup_pool(tracks)
        elif tracks is None:
            from jaxrace.tracks.registry import load_trackset

            tracks, _ = load_trackset(list(cfg.track))
        self.tracks = tracks
        self.env = RaceEnv(env_config(cfg, sensor_noise=cfg.sensor_noise))
        self.n = cfg.envs_per_device
        self.n_pp, self.n_pool, self.n_self = cfg.env_split()
        self.A = cfg.num_agents
        self.R = cfg.learner_rows
        swap = np.full((self.n,), cfg.start_swap_prob, np.float32)
        swap[: self.n_pp] = cfg.pursuit_swap_prob
        per_env_swap = bool(np.any(swap != swap[0]))
        rnd = Randomization(mu_scale=tuple(cfg.dr_mu), mass_scale=tuple(cfg.dr_mass),
                            extra_delay_max=int(cfg.dr_delay),
                            lidar_noise_std=tuple(cfg.dr_lidar_noise),
                            lidar_dropout=tuple(cfg.dr_lidar_dropout),
                            odom_noise_std=float(cfg.dr_odom_noise))
        self.base_params = self.env.default_params(tracks, **dict(
            env_param_kwargs(cfg), randomization=rnd,
            start_alongside_prob=float(cfg.start_alongside_prob),
            start_alongside_gap=tuple(float(g) for g in cfg.start_alongside_gap),
            start_swap_prob=jnp.asarray(swap) if per_env_swap else float(swap[0])))
        axes = None
        if per_env_swap:
            axes = jax.tree.map(lambda _: None, self.base_params)
            axes = axes.replace(start_swap_prob=0)
        self._driver_params = self.base_params.replace(start_swap_prob=0.0)
        self.control_dt = float(self.base_params.dt) * self.env.config.substeps  # s per env step
        self.use_expert = cfg.expert_coef > 0
        self.venv = VecEnv(self.env, self.n, params_axes=axes)
        self.net = make_network(cfg)
        self.batch_rows = cfg.num_steps * self.R  # per device
        self.mb_size = self.batch_rows // cfg.num_minibatches
        if self.mb_size < 1:
            raise ValueError(f"minibatch size is 0: {self.batch_rows} learner rows per device "
                             f"for {cfg.num_minibatches} minibatches")
        # unit-LR Adam; the traced lr (and the anneal factor) multiply its output, so both can
        # be vmapped in a sweep and the anneal horizon can be set at run time (max_minutes)
        self.tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                              optax.scale_by_adam(eps=cfg.adam_eps))
        self.sharded = cfg.num_devices > 1
        self.mesh = None
        if self.sharded:
            devs = jax.devices()
            if len(devs) < cfg.num_devices:
                raise ValueError(f"num_devices={cfg.num_devices} but only {len(devs)} JAX "
                                 f"devices exist (on CPU set XLA_FLAGS="
                                 f"--xla_force_host_platform_device_count=N)")
            self.mesh = Mesh(np.asarray(devs[: cfg.num_devices]), (AXIS,))
        self._collective = self.sharded  # False while tracing per-device shapes
        self.specs = self._state_specs()
        if self.sharded:
            init = self._shard(self._init_local, (P(), P()), self.specs)
            self.update = self._shard(self._update_local, (self.specs,), (self.specs, P()))
        else:
            init = self._init_local
            self.update = self._update_local

        def _init(key, hparams: HyperParams | None = None) -> TrainState:
            """A fresh TrainState (sharded over the mesh when num_devices > 1)."""
            return init(key, HyperParams.from_config(cfg) if hparams is None else hparams)

        self.init = _init

    # ------------------------------------------------------------------ track pool
    def _setup_pool(self, tracks):
        """Host pool, active-set size and buffer capacity; returns the first active TrackSet."""
        from jaxrace.tracks.registry import TrackData, packed_cells, stack_tracks

        cfg = self.cfg
        if tracks is None:
            tracks = load_training_tracks(cfg)
        if not (isinstance(tracks, (list, tuple)) and tracks
                and all(isinstance(t, TrackData) for t in tracks)):
            raise TypeError("in track-pool mode (Config.track_pool / tracks_per_batch) PPO takes "
                            "the host TrackData list of all training tracks (or None to load "
                            f"them), got {type(tracks).__name__}")
        self.pool = list(tracks)
        self.num_active = cfg.tracks_per_batch or len(self.pool)
        if self.num_active > len(self.pool):
            raise ValueError(f"tracks_per_batch={self.num_active} exceeds the {len(self.pool)} "
                             "training tracks")
        cells = sorted((packed_cells(t) for t in self.pool), reverse=True)
        self.track_capacity = int(sum(cells[: self.num_active]))
        self._stack = lambda ids: stack_tracks([self.pool[i] for i in ids],
                                               capacity=self.track_capacity)
        self._active_ids = self.track_subset(0)
        return self._stack(self._active_ids)

    def track_subset(self, period: int) -> np.ndarray:
        """(tracks_per_batch,) sorted pool indices active in refresh period `period` (all the
        tracks when tracks_per_batch is 0 or the pool; deterministic in (seed, period))."""
        n = len(self.pool)
        if self.num_active >= n:
            return np.arange(n, dtype=np.int32)
        rng = np.random.default_rng([int(self.cfg.seed), int(period), 13])
        return np.sort(rng.choice(n, self.num_active, replace=False)).astype(np.int32)

    def refresh_tracks(self, state: TrainState) -> TrainState:
        """Host side, between chunks: the state on the track subset of its refresh period
        (update // track_refresh_every), every env restarting its episode there; the same
        state when that subset is already active or refreshing is off. Shapes never change."""
        cfg = self.cfg
        if self.pool is None or not cfg.track_refresh_every:
            return state
        from jaxrace.train.checkpoint import host_copy, put_global

        upd = np.asarray(host_copy(state.update))
        if upd.ndim:
            raise ValueError("refresh_tracks takes one TrainState, not a batch (a sweep)")
        ids = self.track_subset(int(upd) // cfg.track_refresh_every)
        if np.array_equal(ids, np.asarray(host_copy(state.track_ids))):
            return state
        new = (jax.tree.map(np.asarray, self._stack(ids)), ids,
               np.ones(state.env_state.done.shape, bool))
        old = (state.tracks, state.track_ids, state.env_state.done)
        if self.sharded:
            new = put_global(new, jax.tree.map(lambda x: x.sharding, old))
        else:  # uncommitted, as jitted outputs are: the same compiled program takes them
            new = jax.device_put(new)
        return state.replace(tracks=new[0], track_ids=new[1],
                             env_state=state.env_state.replace(done=new[2]))

    # ------------------------------------------------------------------ helpers
    def _shard(self, fn, in_specs, out_specs):
        return jax.shard_map(fn, mesh=self.mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)

    def _psum(self, x):
        return jax.lax.psum(x, AXIS) if self._collective else x

    def _local_key(self, key):
        if self._collective:
            return jax.random.fold_in(key, jax.lax.axis_index(AXIS))
        return key

    def env_params(self, hp: HyperParams, tracks=None) -> EnvParams:
        """The env params of a rollout: the Config's, with the traced reward weights and (pool
        mode) the state's active TrackSet."""
        p = self.base_params.replace(rewards=hp.rewards)
        return p if tracks is None else p.replace(tracks=tracks)

    def rows(self, x):
        """(N, A, ...) per-car data -> (R, ...) learner rows."""
        parts = [x[:, 0]]
        off = self.n_pp + self.n_pool
        if self.n_self:
            parts += [x[off:, j] for j in range(1, self.A)]
        return jnp.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]

    def normalize(self, stats: RunningStats, obs):
        return normalize(self.cfg, stats, obs)

    def policy(self, params, stats, obs):
        """(distribution, value) for raw obs (..., 162): `jaxrace.train.policy.distribution`."""
        return distribution(self.cfg, params, stats, obs, self.net)

    # ------------------------------------------------------------------ init
    def _init_local(self, key, hparams: HyperParams | None = None) -> TrainState:
        cfg = self.cfg
        hp = HyperParams.from_config(cfg) if hparams is None else hparams
        k_net, k_env, k_opp, k_state = jax.random.split(key, 4)
        params = self.net.init(k_net, jnp.zeros((1, self.env.obs_size), jnp.float32))
        opt_state = self.tx.init(params)
        # A zeroed env state flagged done: the first rollout step resets every env (an invalid,
        # masked transition), so no separate reset program has to be compiled.
        abstract = jax.eval_shape(self.venv.reset, k_env, self.env_params(hp, self.tracks))[1]
        env_state = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), abstract)
        env_state = env_state.replace(done=jnp.ones_like(env_state.done))
        k_speed = self._local_key(k_opp)
        pool_params = pool_norm = None
        if self.n_pool:
            stack = lambda t: jax.tree.map(
                lambda x: jnp.broadcast_to(x, (cfg.pool_size,) + x.shape), t)
            pool_params = stack(params)
            pool_norm = stack(RunningStats.create(self.env.obs_size))
        speed, offset, ftg = self._draw_scripted(k_speed)
        opp = OpponentState(
            pool_params=pool_params, pool_norm=pool_norm, pool_count=jnp.ones((), jnp.int32),
            pool_idx=jnp.zeros((self.n_pool,), jnp.int32), speed=speed, offset=offset, ftg=ftg)
        tracks = track_ids = None
        if self.pool is not None:
            tracks, track_ids = self.tracks, jnp.asarray(self._active_ids)
        return TrainState(params=params, opt_state=opt_state, obs_norm=RunningStats.create(self.env.obs_size),
                          env_state=env_state, opp=opp, key=k_state,
                          update=jnp.zeros((), jnp.int32), hparams=hp, tracks=tracks,
                          track_ids=track_ids)

    def _draw_scripted(self, key):
        """Per-episode draws of the scripted opponents: (speed m/s, offset m, follow-the-gap)."""
        cfg = self.cfg
        k1, k2, k3, k4 = jax.random.split(key, 4)
        n = (self.n_pp,)
        lo, hi = cfg.opp_speed
        speed = jax.random.uniform(k1, n, minval=lo, maxval=hi)
        offset = jax.random.uniform(k2, n, minval=-cfg.opp_offset, maxval=cfg.opp_offset)
        offset = jnp.where(jax.random.bernoulli(k3, cfg.opp_offset_prob, n), offset, 0.0)
        ftg = jax.random.bernoulli(k4, cfg.opp_ftg_prob, n)
        return speed, offset, ftg

    def _state_specs(self):
        self._collective = False  # per-device shapes, traced outside shard_map
        try:
            abstract = jax.eval_shape(lambda k: self._init_local(k), jax.random.PRNGKey(0))
        finally:
            self._collective = self.sharded
        rep = lambda t: jax.tree.map(lambda _: P(), t)
        shard = lambda t: jax.tree.map(lambda _: P(AXIS), t)
        o = abstract.opp
        return TrainState(
            params=rep(abstract.params), opt_state=rep(abstract.opt_state),
            obs_norm=rep(abstract.obs_norm), env_state=shard(abstract.env_state),
            opp=OpponentState(pool_params=rep(o.pool_params), pool_norm=rep(o.pool_norm),
                              pool_count=P(), pool_idx=P(AXIS), speed=P(AXIS), offset=P(AXIS),
                              ftg=P(AXIS)),
            key=P(), update=P(), hparams=rep(abstract.hparams), tracks=rep(abstract.tracks),
            track_ids=rep(abstract.track_ids))

    def state_shardings(self):
        """NamedShardings of a TrainState (None when not sharded), e.g. to device_put a loaded one."""
        if not self.sharded:
            return None
        return jax.tree.map(lambda s: NamedSharding(self.mesh, s), self.specs,
                            is_leaf=lambda x: isinstance(x, P))

    # ------------------------------------------------------------------ rollout
    def _opponent_actions(self, ts: TrainState, env_state, obs, opp: OpponentState, act, key):
        cfg = self.cfg
        if self.n_pp:
            dp = self._driver_params
            if ts.tracks is not None:
                dp = dp.replace(tracks=ts.tracks)
            st = jax.tree.map(lambda x: x[: self.n_pp], env_state)
            offset = opp.offset
            if cfg.opp_offset > 0:
                offset = jax.vmap(safe_offset, (0, None, 0))(st, dp.tracks, offset)
            # the drawn speed, capped by the raceline's profile (no skid off in tight corners)
            speed = jnp.minimum(opp.speed[:, None], jax.vmap(drivers.profile_speed, (0, None, None))(
                st, dp.tracks, cfg.opp_lookahead))
            pp = jax.vmap(drivers.pure_pursuit, (0, None, None, 0, 0))(
                st, dp, cfg.opp_lookahead, speed, offset)
            if cfg.opp_ftg_prob > 0:
                v = opp.speed[:, None]
                ftg = drivers.follow_the_gap(obs[: self.n_pp], dp, speed_max=v,
                                             speed_min=jnp.minimum(0.5, v))
                pp = jnp.where(opp.ftg[:, None, None], ftg, pp)
            act = act.at[: self.n_pp, 1:].set(pp[:, 1:])
        if self.n_pool:
            lo, hi = self.n_pp, self.n_pp + self.n_pool
            o = obs[lo:hi, 1:]  # (n_pool, A-1, 162)

            def slot(p, nm):
                d, _ = self.policy(p, nm, o)
                return d.mean, jnp.broadcast_to(d.std, d.mean.shape)

            means, stds = jax.vmap(slot)(opp.pool_params, opp.pool_norm)  # (S, n_pool, A-1, 2)
            j = jnp.arange(self.n_pool)
            mean, std = means[opp.pool_idx, j], stds[opp.pool_idx, j]
            raw = mean + std * jax.random.normal(key, mean.shape)
            a = jnp.tanh(raw) if cfg.action_dist == "tanh" else raw
            act = act.at[lo:hi, 1:].set(a)
        return act

    def _resample_opponents(self, opp: OpponentState, done, key):
        k1, k2 = jax.random.split(key)
        if self.n_pp:
            d = done[: self.n_pp]
            speed, offset, ftg = self._draw_scripted(k1)
            opp = opp.replace(speed=jnp.where(d, speed, opp.speed),
                              offset=jnp.where(d, offset, opp.offset),
                              ftg=jnp.where(d, ftg, opp.ftg))
        if self.n_pool:
            filled = jnp.minimum(opp.pool_count, self.cfg.pool_size)
            new = jax.random.randint(k2, (self.n_pool,), 0, filled)
            d = done[self.n_pp: self.n_pp + self.n_pool]
            opp = opp.replace(pool_idx=jnp.where(d, new, opp.pool_idx))
        return opp

    def _episode_sums(self, info, done, env_state):
        """Sums over the episodes of car 0 that ended at this step (metrics of one update)."""
        f = jnp.float32
        d = done.astype(f)
        term = info["terminated"]
        lap_t = info["lap_time"][:, 0]
        has_lap = (lap_t > 0).astype(f) * d
        ahead = (env_state.lead[:, 0] & ~term[:, 0]).astype(f) * d
        out = {
            "episodes": d.sum(),
            "return": (info["episode_return"][:, 0] * d).sum(),
            "length": (info["episode_length"].astype(f) * d).sum(),
            "laps": (info["laps"][:, 0].astype(f) * d).sum(),
            "overtakes": (info["overtakes"][:, 0].astype(f) * d).sum(),
            "crash": (term[:, 0].astype(f) * d).sum(),
            "collisions": (term.any(-1).astype(f) * d).sum(),
            "car_collisions": (info["car_collision"].any(-1).astype(f) * d).sum(),
            "ahead": ahead.sum(),
            "lap_time_sum": (lap_t * has_lap).sum(),
            "lap_time_n": has_lap.sum(),
            "drive_steps": info["valid"].astype(f).sum(),
        }
        if self.n_pp:
            dp = d[: self.n_pp]
            out["pp_episodes"] = dp.sum()
            out["pp_ahead"] = ahead[: self.n_pp].sum()
            out["pp_collisions"] = (term[: self.n_pp].any(-1).astype(f) * dp).sum()
        return out

    def _rollout(self, ts: TrainState, key):
        cfg = self.cfg
        hp = ts.hparams
        env_params = self.env_params(hp, ts.tracks)
        norm = ts.obs_norm

        def step(carry, k):
            env_state, opp, s1, s2, cnt = carry
            k_act, k_env, k_opp, k_res = jax.random.split(k, 4)
            obs = env_state.last_obs  # (N, A, 162) raw
            live = (~env_state.done).astype(jnp.float32)  # this step is a valid transition
            nobs = self.normalize(norm, obs)
            mean_pre, log_std, value = self.net.apply(ts.params, nobs)
            dist = make_dist(cfg.action_dist, mean_pre, log_std)
            raw = dist.sample(k_act)
            logp = dist.log_prob(raw)
            act = self._opponent_actions(ts, env_state, obs, opp, dist.to_env(raw), k_opp)
            _, env_state2, rew, done, info = self.venv.step(k_env, env_state, act, env_params)
            opp = self._resample_opponents(opp, done, k_res)
            per_car = lambda x: jnp.broadcast_to(x[:, None], (self.n, self.A))
            expert = None
            if self.use_expert:  # labelled on the state acted on, before the step
                dp = self._driver_params if ts.tracks is None else self._driver_params.replace(
                    tracks=ts.tracks)
                expert = self.rows(jax.vmap(drivers.passer, (0, None))(env_state, dp))
            tr = Transition(
                obs=self.rows(nobs), raw_action=self.rows(raw), logp=self.rows(logp),
                value=self.rows(value), reward=self.rows(rew) * cfg.reward_scale,
                done=self.rows(per_car(done)), terminated=self.rows(info["terminated"]),
                valid=self.rows(per_car(info["valid"])), expert=expert)
            dev = (obs - norm.mean) * live[:, None, None]
            s1 = s1 + dev.sum((0, 1))
            s2 = s2 + (dev * dev).sum((0, 1))
            cnt = cnt + live.sum() * self.A
            return (env_state2, opp, s1, s2, cnt), (tr, self._episode_sums(info, done, env_state2))

        z = jnp.zeros((self.env.obs_size,), jnp.float32)
        (env_state, opp, s1, s2, cnt), (traj, ep) = jax.lax.scan(
            step, (ts.env_state, ts.opp, z, z, jnp.zeros((), jnp.float32)),
            jax.random.split(key, cfg.num_steps))
        _, last_value = self.policy(ts.params, norm, env_state.last_obs)
        last_value = self.rows(last_value)
        # observation moments of this rollout's valid steps (global over devices)
        cnt, s1, s2 = self._psum(cnt), self._psum(s1), self._psum(s2)
        cnt_safe = jnp.maximum(cnt, 1.0)
        b_mean_dev = s1 / cnt_safe
        b_mean = norm.mean + b_mean_dev
        b_var = jnp.maximum(s2 / cnt_safe - b_mean_dev**2, 0.0)
        ep = jax.tree.map(lambda x: self._psum(x.sum()), ep)
        w = traj.valid.astype(jnp.float32)
        ep["reward"] = self._psum((traj.reward * w).sum()) / jnp.maximum(self._psum(w.sum()), 1.0)
        ts = ts.replace(env_state=env_state, opp=opp)
        return ts, traj, last_value, (b_mean, b_var, cnt), ep

    # ------------------------------------------------------------------ learn
    def _loss(self, params, mb, hp: HyperParams, denom, expert_w):
        cfg = self.cfg
        obs, raw, logp_old, v_old, adv, target, *expert, w = mb
        mean_pre, log_std, v = self.net.apply(params, obs)
        dist = make_dist(cfg.action_dist, mean_pre, log_std)
        logp = dist.log_prob(raw)
        ent = dist.entropy(raw)
        msum = lambda x: (x * w).sum() / denom
        if cfg.norm_adv:
            mu = self._psum((adv * w).sum()) / denom
            var = self._psum((((adv - mu) ** 2) * w).sum()) / denom
            adv = (adv - mu) / (jnp.sqrt(var) + 1e-8)
        log_ratio = logp - logp_old
        ratio = jnp.exp(log_ratio)
        eps = hp.clip_eps
        pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - eps, 1.0 + eps) * adv)
        vl = (v - target) ** 2
        if cfg.vf_clip > 0:
            vc = v_old + jnp.clip(v - v_old, -cfg.vf_clip, cfg.vf_clip)
            vl = jnp.maximum(vl, (vc - target) ** 2)
        pg_loss, v_loss, entropy = msum(pg), 0.5 * msum(vl), msum(ent)
        loss = pg_loss + hp.vf_coef * v_loss - hp.ent_coef * entropy
        aux = {"pg_loss": pg_loss, "v_loss": v_loss, "entropy": entropy,
               "approx_kl": msum((ratio - 1.0) - log_ratio),
               "clip_frac": msum((jnp.abs(ratio - 1.0) > eps).astype(jnp.float32))}
        if expert:  # imitation of the passer (Config.expert_coef)
            aux["expert_loss"] = msum(((dist.mode() - expert[0]) ** 2).sum(-1))
            loss = loss + expert_w * aux["expert_loss"]
        aux["loss"] = loss
        return loss, aux

    def _learn(self, ts: TrainState, traj: Transition, last_value, key):
        cfg = self.cfg
        hp = ts.hparams
        adv, target = compute_gae(traj.reward, traj.value, last_value, traj.done,
                                  traj.terminated, traj.valid, hp.gamma, hp.gae_lambda)
        w = traj.valid.astype(jnp.float32)
        flat = lambda x: x.reshape((self.batch_rows,) + x.shape[2:])
        cols = (traj.obs, traj.raw_action, traj.logp, traj.value, adv, target)
        if self.use_expert:
            cols += (traj.expert,)
        batch = tuple(flat(x) for x in cols + (w,))
        expert_w = expert_weight(cfg, ts.update)
        m, mb = cfg.num_minibatches, self.mb_size
        grad_fn = jax.value_and_grad(self._loss, has_aux=True)

        e_n = cfg.update_epochs
        horizon = jnp.maximum(hp.anneal_updates, 1.0) * (e_n * m)

        def minibatch(carry, data):
            params, opt_state = carry
            step, data = data
            denom = jnp.maximum(self._psum(data[-1].sum()), 1.0)
            (_, aux), grads = grad_fn(params, data, hp, denom, expert_w)
            grads = self._psum(grads)
            aux = {k: self._psum(v) for k, v in aux.items()}
            aux["grad_norm"] = jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(grads)))
            updates, opt_state = self.tx.update(grads, opt_state, params)
            lr = hp.lr
            if cfg.anneal_lr:  # linear to 0 over anneal_updates, per minibatch step
                lr = lr * jnp.clip(1.0 - step / horizon, 0.0, 1.0)
            params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
            aux["lr"] = lr
            return (params, opt_state), aux

        def epoch(carry, x):
            k, e = x
            perm = jax.random.permutation(k, self.batch_rows)[: m * mb]
            mbs = tuple(x[perm].reshape((m, mb) + x.shape[1:]) for x in batch)
            steps = (ts.update * e_n + e) * m + jnp.arange(m)
            return jax.lax.scan(minibatch, carry, (steps.astype(jnp.float32), mbs))

        (params, opt_state), aux = jax.lax.scan(
            epoch, (ts.params, ts.opt_state),
            (jax.random.split(key, e_n), jnp.arange(e_n)))
        stats = {k: v.mean() for k, v in aux.items()}
        if self.use_expert:
            stats["expert_weight"] = expert_w
        # explained variance of the rollout's value predictions (valid rows, global)
        n = jnp.maximum(self._psum(w.sum()), 1.0)
        t_mean = self._psum((target * w).sum()) / n
        t_var = self._psum((((target - t_mean) ** 2) * w).sum()) / n
        r = target - traj.value
        r_mean = self._psum((r * w).sum()) / n
        r_var = self._psum((((r - r_mean) ** 2) * w).sum()) / n
        stats["explained_var"] = 1.0 - r_var / jnp.maximum(t_var, 1e-8)
        stats["std"] = jnp.exp(jnp.clip(params["params"]["log_std"], -5.0, 2.0)).mean()
        return params, opt_state, stats

    # ------------------------------------------------------------------ update
    def _rollout_part(self, ts: TrainState):
        key, k_roll, k_learn = jax.random.split(ts.key, 3)
        ts = ts.replace(key=key)
        ts, traj, last_value, moments, ep = self._rollout(ts, self._local_key(k_roll))
        return ts, traj, last_value, moments, ep, k_learn

    def _learn_part(self, ts, traj, last_value, moments, ep, k_learn):
        cfg = self.cfg
        params, opt_state, stats = self._learn(ts, traj, last_value, self._local_key(k_learn))
        obs_norm = ts.obs_norm.merge(*moments) if cfg.norm_obs else ts.obs_norm
        opp = ts.opp
        update = ts.update + 1
        if self.n_pool:
            snap = (update % cfg.pool_every) == 0
            slot = opp.pool_count % cfg.pool_size
            put = lambda buf, x: buf.at[slot].set(jnp.where(snap, x, buf[slot]))
            opp = opp.replace(pool_params=jax.tree.map(put, opp.pool_params, params),
                              pool_norm=jax.tree.map(put, opp.pool_norm, obs_norm),
                              pool_count=opp.pool_count + snap.astype(jnp.int32))
        ts = ts.replace(params=params, opt_state=opt_state, obs_norm=obs_norm, opp=opp,
                        update=update)
        return ts, self._metrics(ep, stats)

    def _metrics(self, ep, stats):
        n = jnp.maximum(ep["episodes"], 1.0)
        has = ep["episodes"] > 0
        nan = jnp.float32(jnp.nan)
        per_ep = lambda x: jnp.where(has, x / n, nan)
        out = {
            "episodes": ep["episodes"], "reward": ep["reward"],
            "return": per_ep(ep["return"]), "length": per_ep(ep["length"]),
            "laps": per_ep(ep["laps"]), "overtakes": per_ep(ep["overtakes"]),
            "crash": per_ep(ep["crash"]), "collisions": per_ep(ep["collisions"]),
            "car_collisions": per_ep(ep["car_collisions"]), "ahead": per_ep(ep["ahead"]),
            "lap_time": jnp.where(ep["lap_time_n"] > 0,
                                  ep["lap_time_sum"] / jnp.maximum(ep["lap_time_n"], 1.0), nan),
            "collisions_per_min": jnp.where(
                ep["drive_steps"] > 0,
                ep["collisions"] / jnp.maximum(ep["drive_steps"] * self.control_dt / 60.0, 1e-9),
                nan),
        }
        if self.n_pp:
            npp = jnp.maximum(ep["pp_episodes"], 1.0)
            hpp = ep["pp_episodes"] > 0
            out["pp_ahead"] = jnp.where(hpp, ep["pp_ahead"] / npp, nan)
            out["pp_collisions"] = jnp.where(hpp, ep["pp_collisions"] / npp, nan)
        out.update(stats)
        return out

    def _update_local(self, ts: TrainState):
        return self._learn_part(*self._rollout_part(ts))

    def train_chunk(self, ts: TrainState, num_updates: int):
        """`num_updates` updates in one lax.scan: (state, metrics dict of (num_updates,))."""
        return jax.lax.scan(lambda s, _: self.update(s), ts, None, num_updates)

    def timing_fns(self):
        """(rollout, learn) as separately jittable functions, to time the two phases.

        rollout(state) -> intermediate tuple; learn(*intermediate) -> (state, metrics).
        """
        if not self.sharded:
            return self._rollout_part, self._learn_part
        tr = jax.tree.map(lambda _: P(None, AXIS),
                          Transition(*([0] * 8), expert=0 if self.use_expert else None))
        mid = (self.specs, tr, P(AXIS), (P(), P(), P()), P(), P())
        ro = self._shard(self._rollout_part, (self.specs,), mid)
        le = self._shard(self._learn_part, mid, (self.specs, P()))
        return ro, le


# ------------------------------------------------------------------------------------- API


def make_train(config: Config, tracks=None):
    """PureJaxRL-style: returns a pure, jittable `train(key, hparams=None) -> (state, metrics)`.

    hparams: a HyperParams (default from config); vmap train over keys and/or hparams for
    seeds / sweeps (num_devices must then be 1). metrics: dict of (num_updates,) arrays.
    """
    ppo = PPO(config, tracks)

    def train(key, hparams: HyperParams | None = None):
        hp = HyperParams.from_config(config) if hparams is None else hparams
        return ppo.train_chunk(ppo.init(key, hp), config.num_updates)

    train.ppo = ppo
    return train
