"""Simulated two-car opponent-pose study and the closed-loop opponent estimator.

The simulation half of the pose-estimation study: :class:`RaceEnv` (JAX, vmapped over
episodes, full 1080-beam scans) drives two cars on the raceline, and the raw sensor streams of
the ego (car 0) are produced at the rates and noise levels of the paper's car, in the ego
``base_link`` frame (x forward, y left) as on the real car:

* **LiDAR** at ``lidar_rate`` (1.5 Hz): the env's full scan (Gaussian range noise
  ``lidar_noise`` = 0.01 m, LiDAR ``lidar_offset`` forward of the base) through the real
  detector (:func:`~jaxrace.perception.lidar_detect.detect_cars`: adaptive-breakpoint clustering
  with breaks across > 2 no-return beams, L-shape fit, car-size gate). Walls give candidate
  clusters too; the tracker gates them. Each detection then gets an extra Gaussian error
  ``lidar_centre_sigma`` = 0.04 m per axis: the ray-cast scan alone gives ~0.01 m centres,
  while the real car's detector is off by ~0.05 m (REAL_CAR.lidar_sigma; motion during the
  scan, latency, real returns); set it to 0 for the ideal detector.
* **Camera** at ``camera_rate`` (2.5 Hz): :func:`~jaxrace.perception.camera.simulate_detection`
  (misses, false positives, depth dropout; camera ``SIM_CAMERA.mount`` 0.15 m forward) with the
  paper-like range model ``r = a / (h + b) + c`` fitted on simulated samples
  (:data:`SIM_RANGE_MODEL`); a car hidden behind a wall (checked on the LiDAR scan) is not seen.
* **Odometry** every control step (20 Hz): the ego's pose increments with white noise
  (``odom_noise``), used to move the track into the current ego frame (ego-motion compensation).

The opponent follows the raceline by pure pursuit at a speed drawn per episode from
``opp_speed``; the ego follows it on the same line with a gap controller whose target gap
oscillates within ``gap_band``, so the range changes and the opponent moves across the field of
view. Episodes that end in a crash are cut before it. The filter
(:mod:`jaxrace.perception.ukf`, numpy, :data:`SIM_SETTINGS`) is fed the events causally and
predicted to a 10 Hz output grid, which is scored against the truth.

Filter additions in :class:`OpponentEstimator` (on top of ``ukf.tracker_step``):

* ego motion (``SimConfig.ego_motion``): ``"world"`` (default) is
  ``ukf.ego_motion_compensate`` with the odometry increment: the velocity state is the
  opponent's own (world) velocity in the current ego frame, and with the coordinated-turn model
  of :data:`SIM_SETTINGS` the turn rate its own yaw rate; ``"corotating"`` moves the track but
  keeps the velocity's ego-frame components (assumes the opponent turns with the ego; constant
  velocity model only); ``"none"`` leaves ego motion to the process noise (the paper's). A new
  track starts at the ego's velocity.
* wall-lock guards: LiDAR never starts a track; a scan with two or more candidates inside the
  gate is not used; a gated-out detection widens the kinematic covariance (``reject_inflation``)
  so the camera / LiDAR can pull a manoeuvring track back instead of the track being lost.
* the chosen box's yaw updates the direction of the velocity (``heading_sigma``).

Study (``python scripts/estimate_pose.py --episodes 100 --json``), see :func:`run_study`.

Closed loop (the evaluate script's ``--opponent-state estimated``)::

    from jaxrace.perception.sim import OpponentEstimator
    est = OpponentEstimator(seed=0)              # SIM_SETTINGS, SimConfig() rates and noise
    est.reset()                                   # at every episode start
    # every control step, after env.step with EnvConfig(scan_mode="full"):
    pose_w, vel_b, ok = est.update(t, info["scan"][0], info["pose"][0], ego_vel_body,
                                   opp_pose=info["pose"][1])
    # pose_w (3,) opponent [x, y, yaw] world [m, m, rad]; vel_b (3,) opponent [vx, vy, yaw
    # rate] in its body frame [m/s, m/s, rad/s] -- the arguments build_observation takes for the
    # opponent; ok False: no trustworthy track (treat the opponent as absent or keep the truth).

``opp_pose`` (the true world pose) is used ONLY to simulate the camera detector (the env renders
no images); without it the estimator runs on the LiDAR alone. A whole recorded episode at once:
:func:`estimated_opponent_states`.

Units: m, rad, s throughout. Needs numpy; JAX only for the rollouts, scipy for the fits.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import camera as C
from . import lidar_detect as D
from . import logs as L
from . import ukf as U
from .settings import REAL_CAR, PoseSettings

__all__ = [
    "SIM_CAMERA",
    "SIM_RANGE_MODEL",
    "SIM_SETTINGS",
    "Episode",
    "EpisodeResult",
    "OpponentEstimator",
    "SimConfig",
    "calibrate_sim_settings",
    "default_track",
    "estimated_opponent_states",
    "fit_sim_range_model",
    "plot_episode",
    "process_episode",
    "relative_pose",
    "run_study",
    "sensor_ticks",
    "simulate_episodes",
    "summarize",
]

EGO_MOTION = ("none", "world", "corotating")
LIDAR_ANGLE_MIN = -2.35            # first beam of the 1080-beam scan [rad]
LIDAR_ANGLE_INC = 4.7 / 1079       # beam increment [rad]

# Camera on the simulated car: 0.15 m ahead of the base, 0.12 m up, looking forward; noise like
# the real car's calibration (settings.REAL_CAR): YOLO range std ~0.1-0.2 m at 2-3 m (box edges
# 3 px), bearing std ~0.012 rad (box centre jitter 5 px), depth std 0.045 + 0.004 d^2 m.
SIM_CAMERA = C.CameraParams(
    mount=(0.15, 0.0, 0.12, 0.0), pixel_sigma=3.0, center_sigma=5.0, miss_prob=0.05,
    false_positive_rate=0.02, depth_dropout=0.1, depth_sigma0=0.045, depth_sigma_r2=0.004)

# ``a / (h + b) + c`` [m from px] for SIM_CAMERA: fit_sim_range_model(SIM_CAMERA, seed=0).
SIM_RANGE_MODEL = (227.67041, 23.753362, -0.27493861)


@dataclass(frozen=True)
class SimConfig:
    """Scenario, sensor rates and noise of the simulated study (m, s, Hz, rad)."""

    duration: float = 25.0            # episode length [s]
    opp_speed: tuple = (1.5, 2.5)     # opponent raceline speed, drawn per episode [m/s]
    gap_band: tuple = (1.2, 3.8)      # ego's target along-track gap oscillates within [m]
    gap_period: tuple = (8.0, 16.0)   # period of that oscillation, drawn per episode [s]
    gap_gain: float = 0.8             # ego speed = v_opp + gain * (gap - target) [1/s]
    ego_speed: tuple = (0.3, 3.0)     # ego speed limits [m/s]
    start_gap: tuple = (1.5, 3.0)     # opponent's head start along the raceline [m]
    start_speed: float = 1.0          # both cars' initial speed [m/s]
    lookahead: float = 0.6            # pure-pursuit lookahead [m] (drivers.py's; 1.2 crashed
    #                                   14 of 20 runs on the shipped default track's hairpins)
    lidar_rate: float = 1.5           # detector output rate [Hz]
    lidar_noise: float = 0.01         # scan range noise std [m]
    lidar_offset: float = 0.05        # LiDAR forward of the base [m]
    lidar_centre_sigma: float = 0.04  # extra detection error per axis [m] (see module doc)
    camera_rate: float = 2.5          # camera detector rate [Hz]
    camera: C.CameraParams = SIM_CAMERA
    range_model: tuple = SIM_RANGE_MODEL
    output_rate: float = 10.0         # filter output / scoring rate [Hz]
    odom_noise: tuple = (0.02, 0.02)  # odometry noise std (speed [m/s], yaw rate [rad/s])
    ego_motion: str = "world"         # odometry use: "none" | "world" | "corotating" (below)
    occlusion: bool = True            # the camera does not see through walls
    detector: D.DetectorParams = D.DetectorParams(max_missing=2)
    control_dt: float = 0.05          # env control period (dt 0.01 x 5 substeps) [s]

    def __post_init__(self):
        for name in ("duration", "lidar_rate", "camera_rate", "output_rate", "control_dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ValueError(f"SimConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("lidar_rate", "camera_rate", "output_rate"):
            if getattr(self, name) > 1.0 / self.control_dt + 1e-9:
                raise ValueError(f"SimConfig.{name} = {getattr(self, name)} Hz exceeds the "
                                 f"control rate {1.0 / self.control_dt:g} Hz")
        for name in ("opp_speed", "gap_band", "gap_period", "ego_speed", "start_gap"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"SimConfig.{name} must be (lo, hi) with 0 <= lo <= hi, "
                                 f"got {getattr(self, name)!r}")
        if self.gap_band[0] < 0.8:
            raise ValueError("SimConfig.gap_band must stay >= 0.8 m (the cars would touch)")
        if self.ego_motion not in EGO_MOTION:
            raise ValueError(f"SimConfig.ego_motion must be one of {EGO_MOTION}, "
                             f"got {self.ego_motion!r}")
        if self.lidar_noise < 0 or min(self.odom_noise) < 0 or self.lidar_centre_sigma < 0:
            raise ValueError("noise levels must be >= 0")
        if len(self.range_model) != 3:
            raise ValueError("SimConfig.range_model must be (a, b, c)")

    @property
    def steps(self) -> int:
        """Control steps per episode."""
        return int(round(self.duration / self.control_dt))


# Simulation estimator settings (NOT the real car's calibration). Sensor models (lidar_*,
# camera_mount, bearing_sigma, depth_*, yolo_*) fitted by logs.sensor_fit on simulated
# calibration episodes: calibrate_sim_settings(20, seed=1000) on the shared Spielberg map
# (seeds disjoint from the study's; `scripts/estimate_pose.py --calibrate --episodes 20`).
# Motion model: coordinated turn ("ct") in the odometry-compensated frame (SimConfig.ego_motion
# "world"): the opponent's own speed and turn rate are nearly constant between detections,
# while the ego-frame picture (the ego accelerating and turning) is known from odometry. q_acc
# and q_omega from a grid q_acc 0.0003-0.1, q_omega 0.01-2, first on Spielberg seed-0 runs
# 0-19 (inside the study's 100), then checked on calibration runs (seed 1000, 20 on Spielberg
# and 20 on tracks/default); 10 Hz RMSE on the Spielberg calibration runs, x / y: q_acc 0.1 cv
# "corotating" (the previous default) 0.064 / 0.055; ct 0.001 / 0.03 0.034 / 0.038.
# bias_states off (no drifting biases in the simulation), v0_sigma (the opponent's speed
# differs from the ego's by up to ~1 m/s), lidar_can_init off (only the camera, which
# identifies the car, may start a track: a LiDAR cluster may be a wall).
SIM_SETTINGS = REAL_CAR.replace(
    motion_model="ct", q_acc=0.001, q_omega=0.03,
    q_pos=1e-4, v0_sigma=0.7, bias_states=False, lidar_can_init=False,
    lost_timeout=4.0,
    lidar_mount=(0.071444, 0.0042220, -0.0013569), lidar_sigma=0.040547,
    camera_mount=(0.15, 0.0, 0.0), bearing_sigma=0.012835, depth_offset=0.29066,
    depth_sigma0=0.039348, depth_sigma_r2=0.0040300, yolo_bias=0.0095658,
    yolo_sigma0=0.036229, yolo_sigma_r2=0.018627)


def default_track() -> str:
    """The shipped ``tracks/default`` map if present, else the shared Spielberg map."""
    from jaxrace.tracks.registry import TRACKS_DIR

    p = TRACKS_DIR / "default" / "default_map.yaml"
    if p.is_file():
        return str(p)
    from pathlib import Path

    alt = Path(__file__).resolve().parents[3] / "shared" / "tracks" / "Spielberg" / \
        "Spielberg_map.yaml"
    if alt.is_file():
        return str(alt)
    raise FileNotFoundError("no default track: neither tracks/default/default_map.yaml nor "
                            f"{alt} exists; pass a map yaml")


# --------------------------------------------------------------------------- geometry
def relative_pose(ref, pose):
    """``pose`` (..., 3) world [x, y, yaw] expressed in the frame of ``ref`` (..., 3)."""
    ref = np.asarray(ref, float)
    pose = np.asarray(pose, float)
    c, s = np.cos(ref[..., 2]), np.sin(ref[..., 2])
    dx, dy = pose[..., 0] - ref[..., 0], pose[..., 1] - ref[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy,
                     U.wrap_angle(pose[..., 2] - ref[..., 2])], axis=-1)


def compose(pose, delta):
    """World pose after moving by ``delta`` (..., 3) expressed in the frame of ``pose``."""
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return np.stack([pose[..., 0] + c * delta[..., 0] - s * delta[..., 1],
                     pose[..., 1] + s * delta[..., 0] + c * delta[..., 1],
                     U.wrap_angle(pose[..., 2] + delta[..., 2])], axis=-1)


def _box_ranges(origin, ang, box, length=0.58, width=0.31):
    """Ranges [m] along beams at angles ``ang`` from ``origin`` (2,) to a box (x, y, yaw);
    inf on a miss (numpy slab test, as jaxrace.lidar.box_ranges)."""
    c, s = math.cos(box[2]), math.sin(box[2])
    px, py = origin[0] - box[0], origin[1] - box[1]
    lx, ly = c * px + s * py, -s * px + c * py
    dx, dy = np.cos(ang), np.sin(ang)
    ux, uy = c * dx + s * dy, -s * dx + c * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        ix = 1.0 / np.where(np.abs(ux) < 1e-9, 1e-9, ux)
        iy = 1.0 / np.where(np.abs(uy) < 1e-9, 1e-9, uy)
    tx1, tx2 = (-length / 2 - lx) * ix, (length / 2 - lx) * ix
    ty1, ty2 = (-width / 2 - ly) * iy, (width / 2 - ly) * iy
    tn = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
    tf = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    return np.where((tn <= tf) & (tf >= 0), np.maximum(tn, 0.0), np.inf)


def visible_in_scan(scan, rel, lidar_offset: float = 0.0, tol: float = 0.1) -> bool:
    """Whether the opponent at ``rel`` (x, y, yaw in the base frame) is in line of sight: at
    least half of the beams that would hit its box return within ``tol`` [m] of the box."""
    scan = np.asarray(scan, float)
    ang = LIDAR_ANGLE_MIN + LIDAR_ANGLE_INC * np.arange(len(scan))
    rb = _box_ranges((lidar_offset, 0.0), ang, rel)
    hit = np.isfinite(rb)
    if not hit.any():
        return False
    return bool(np.mean(scan[hit] >= rb[hit] - tol) >= 0.5)


def sensor_ticks(t, rate: float, phase: float = 0.0):
    """Boolean (T,) marking the steps at times ``t`` [s] where a sensor running at ``rate``
    [Hz] with first reading at ``phase`` [s] produces one (the first step at or after each
    tick ``phase + k / rate``)."""
    t = np.asarray(t, float)
    k = np.floor((t - phase) * rate + 1e-6)
    prev = np.concatenate([[-1.0], k[:-1]]) if len(t) else k
    return (k > prev) & (t >= phase - 1e-6)


# --------------------------------------------------------------------------- camera model fit
def fit_sim_range_model(episodes: list, cfg: SimConfig = SimConfig(), seed: int = 0) -> tuple:
    """Fit the paper's ``r = a / (h + b) + c`` (box height h [px] -> range from the camera to
    the opponent centre [m]) on simulated samples: every camera frame of ``episodes`` where
    the opponent is visible, its true box with the camera's pixel noise, against the true
    range (a calibration drive with ground truth, as done on the real car)."""
    rng = np.random.default_rng(seed)
    cam = cfg.camera
    hs, ds = [], []
    for ep in episodes:
        gt = relative_pose(ep.ego, ep.opp)
        for k in np.flatnonzero(sensor_ticks(ep.t, cfg.camera_rate, 0.0)):
            box = C.true_bbox(tuple(gt[k]), cam)
            if box is None or (cfg.occlusion and not visible_in_scan(ep.scan[k], gt[k],
                                                                     cfg.lidar_offset)):
                continue
            nb = np.asarray(box) + cam.pixel_sigma * rng.standard_normal(4)
            hs.append(nb[3] - nb[1])
            ds.append(math.hypot(gt[k, 0] - cam.mount[0], gt[k, 1] - cam.mount[1]))
    return C.fit_range_model(hs, ds)


# --------------------------------------------------------------------------- JAX rollouts
@dataclass
class Episode:
    """One simulated run (trimmed before any crash): times ``t`` (T,) [s]; world poses
    ``ego``/``opp`` (T, 3); body velocities ``ego_vel``/``opp_vel`` (T, 3) [vx, vy, yaw rate];
    the ego's full scans ``scan`` (T, 1080) [m]; ``crashed`` if the run ended early."""

    t: np.ndarray
    ego: np.ndarray
    opp: np.ndarray
    ego_vel: np.ndarray
    opp_vel: np.ndarray
    scan: np.ndarray
    crashed: bool


_ROLLOUTS: dict = {}


def _rollout_fn(cfg: SimConfig):
    key = (cfg.steps, cfg.opp_speed, cfg.gap_band, cfg.gap_period, cfg.gap_gain,
           cfg.ego_speed, cfg.lookahead)
    if key in _ROLLOUTS:
        return _ROLLOUTS[key]
    import jax
    import jax.numpy as jnp

    from jaxrace.env import drivers
    from jaxrace.env.core import EnvConfig, RaceEnv
    from jaxrace.sim.dynamics import ISLIP, IV, IYAW_RATE

    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    extra = {"sensor_noise": True} if "sensor_noise" in fields else {}  # the scan range noise
    env = RaceEnv(EnvConfig(scan_mode="full", **extra))
    lo, hi = cfg.gap_band

    def episode(k, params):
        k_reset, k_draw, k_steps = jax.random.split(k, 3)
        _, st = env.reset(k_reset, params)
        kd = jax.random.split(k_draw, 3)
        v_opp = jax.random.uniform(kd[0], (), minval=cfg.opp_speed[0], maxval=cfg.opp_speed[1])
        period = jax.random.uniform(kd[1], (), minval=cfg.gap_period[0],
                                    maxval=cfg.gap_period[1])
        phase = jax.random.uniform(kd[2], (), maxval=2 * jnp.pi)

        def body(st, kk):
            gap = st.race_pos[1] - st.race_pos[0]
            target = 0.5 * (lo + hi) + 0.5 * (hi - lo) * jnp.sin(
                2 * jnp.pi * st.time / period + phase)
            v_ego = jnp.clip(v_opp + cfg.gap_gain * (gap - target), cfg.ego_speed[0],
                             cfg.ego_speed[1])
            act = drivers.pure_pursuit(st, params, cfg.lookahead, jnp.stack([v_ego, v_opp]))
            _, st2, _, done, info = env.step(kk, st, act, params)
            x = st2.cars.x
            vel = jnp.stack([x[:, IV] * jnp.cos(x[:, ISLIP]), x[:, IV] * jnp.sin(x[:, ISLIP]),
                             x[:, IYAW_RATE]], -1)
            return st2, (info["time"], info["pose"], vel, info["scan"][0], done)

        return jax.lax.scan(body, st, jax.random.split(k_steps, cfg.steps))[1]

    fn = jax.jit(jax.vmap(episode, in_axes=(0, None)))
    _ROLLOUTS[key] = (fn, env)
    return fn, env


@lru_cache(maxsize=4)
def _trackset(track: str):
    from jaxrace.tracks.registry import load_trackset

    return load_trackset(track)[0]


def simulate_episodes(n: int, track: str | None = None, cfg: SimConfig = SimConfig(),
                      seed: int = 0, first: int = 0) -> list:
    """Run episodes ``first .. first+n-1`` of seed ``seed`` in JAX (vmapped); list of
    :class:`Episode`. Episode ``i``'s randomness depends only on ``(seed, i)``."""
    import jax

    if n < 1:
        raise ValueError(f"need n >= 1 episodes, got {n}")
    ts = _trackset(track or default_track())
    fn, env = _rollout_fn(cfg)
    params = env.default_params(
        ts, max_time=cfg.duration + 10.0, start_gap=cfg.start_gap, start_swap_prob=0.0,
        start_speed=cfg.start_speed, lidar_noise_std=cfg.lidar_noise,
        lidar_offset=cfg.lidar_offset, speed_max=max(3.0, cfg.ego_speed[1], cfg.opp_speed[1]))
    base = jax.random.PRNGKey(seed)
    keys = jax.numpy.stack([jax.random.fold_in(base, first + i) for i in range(n)])
    _, pose, vel, scan, done = (np.asarray(a) for a in fn(keys, params))
    out = []
    for i in range(n):
        d = np.flatnonzero(done[i])
        m = int(d[0]) if len(d) else cfg.steps  # drop the crash step and everything after
        # float64 step times (the env's float32 clock drifts by ~1e-5 s over an episode)
        out.append(Episode(t=cfg.control_dt * np.arange(1, m + 1), ego=pose[i, :m, 0].astype(float),
                           opp=pose[i, :m, 1].astype(float), ego_vel=vel[i, :m, 0].astype(float),
                           opp_vel=vel[i, :m, 1].astype(float), scan=scan[i, :m],
                           crashed=bool(len(d))))
    return out


# --------------------------------------------------------------------------- estimator
def _nearest(centres, target):
    if len(centres) == 0:
        return -1, math.inf
    d = np.hypot(*(np.asarray(centres) - target[:2]).T)
    k = int(np.argmin(d))
    return k, float(d[k])


class OpponentEstimator:
    """Causal opponent tracker over the raw simulated sensors (UKF of :mod:`ukf`).

    Low-level (ego frame; ``odom`` = the ego's odometry pose [x, y, yaw] in any fixed frame,
    used only through increments): :meth:`lidar_step`, :meth:`camera_step`, :meth:`predict`.
    Closed loop (world frame, every control step): :meth:`update`.
    """

    def __init__(self, settings: PoseSettings = SIM_SETTINGS, cfg: SimConfig = SimConfig(),
                 seed: int = 0, max_age: float = 2.0, max_pos_std: float = 0.5,
                 heading_sigma: float = 0.05, heading_min_speed: float = 0.5,
                 reject_inflation: float = 4.0):
        if max_age <= 0 or max_pos_std <= 0 or heading_sigma <= 0:
            raise ValueError("max_age, max_pos_std and heading_sigma must be > 0")
        if settings.motion_model == "ct" and cfg.ego_motion == "corotating":
            raise ValueError("motion_model 'ct' needs SimConfig.ego_motion 'world' or 'none' "
                             "(its turn rate is the opponent's own; 'corotating' turns the "
                             "velocity with the ego)")
        if reject_inflation < 1:
            raise ValueError(f"reject_inflation must be >= 1, got {reject_inflation}")
        self.reject_inflation = reject_inflation
        self.heading_sigma = heading_sigma
        self.heading_min_speed = heading_min_speed
        self.s = settings
        self.cfg = cfg
        self.seed = seed
        self.max_age = max_age
        self.max_pos_std = max_pos_std
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Forget the track (call at every episode start)."""
        self.state = U.init_state(self.s)
        self.n_ambiguous = 0
        self.odom = None        # odometry pose at the track's time
        self.rng = np.random.default_rng(self.seed if seed is None else seed)
        self._next = None       # closed loop: next LiDAR / camera times
        self._yaw = None
        self._yaw_rate = 0.0
        self._last = None
        self._prev = None       # closed loop: previous (t, ego pose)

    @property
    def initialized(self) -> bool:
        return bool(self.state.initialized)

    def _moved(self, odom):
        """``(state, ego)`` to hand to the tracker for the ego frame of odometry pose ``odom``
        (see :data:`EGO_MOTION`)."""
        mode = self.cfg.ego_motion
        if mode == "none" or self.odom is None or odom is None:
            return self.state, None
        d = relative_pose(self.odom, odom)
        if mode == "world":
            return self.state, d
        c, s = math.cos(d[2]), math.sin(d[2])
        R = np.array([[c, s], [-s, c]])
        x = np.array(self.state.x, float)
        x[:2] = R @ (x[:2] - d[:2])
        T = np.eye(len(x))
        T[:2, :2] = R
        return self.state._replace(x=x, P=T @ np.asarray(self.state.P) @ T.T), None

    def _step(self, ev: L.Event, odom, ego_vel):
        state, ego = self._moved(odom)
        self.state, _, _, info = U.tracker_step(state, ev.t, ev.sensor, ev.Z, ev.valid,
                                                ev.mask, self.s, ego)
        if odom is not None:
            self.odom = np.asarray(odom, float)
        if (bool(self.state.initialized) and not bool(info.accepted) and not bool(info.reinit)
                and bool(np.any(ev.valid)) and self.reject_inflation > 1):
            # a detection fell outside the gate: the opponent may be manoeuvring (the low
            # process noise fits steady driving only); widen the kinematic covariance so the
            # next detection can pull the track back (walls are kept out by the LiDAR
            # ambiguity check and lidar_can_init=False; inflating on camera rejections only
            # was tried: more tracks wandered off on the default track's hairpins)
            P = np.array(self.state.P, float)
            P[:4, :4] *= self.reject_inflation
            self.state = self.state._replace(P=P)
        if bool(info.reinit) and self.cfg.ego_motion != "none" and ego_vel is not None:
            # with ego-motion compensation the velocity state is the opponent's own velocity
            # (ego frame): start it at the ego's (a car ahead on the same line), not at rest
            x = np.array(self.state.x, float)
            x[2:4] = np.asarray(ego_vel, float)[:2]
            self.state = self.state._replace(x=x)
        return info

    def lidar_step(self, t: float, centres, odom=None, ego_vel=None, yaws=None):
        """Process one LiDAR detector output: candidate centres (K, 2) [m, LiDAR frame] at
        time ``t`` [s]; ``odom`` the odometry pose, ``ego_vel`` the ego body velocity (vx, vy)
        [m/s] (initialises the track's velocity), ``yaws`` (K,) the boxes' yaw (mod pi) [rad].

        Wall-lock guard: when two or more candidates fall inside the gate of an established
        track, the scan is ambiguous (the car beside a wall piece) and is not used
        (``self.n_ambiguous`` counts these). After an accepted update the chosen box's yaw
        (if given, and the track moves faster than ``heading_min_speed``) updates the direction
        of the velocity (:meth:`heading_update`). Returns the tracker's StepInfo.
        """
        centres = np.asarray(centres, float).reshape(-1, 2)
        if self.initialized and len(centres) > 1 and self._ambiguous(t, centres, odom):
            self.n_ambiguous += 1
            centres, yaws = centres[:0], None
        info = self._step(L.lidar_event(t, centres), odom, ego_vel)
        if yaws is not None and bool(info.accepted) and self.cfg.ego_motion != "none":
            yaw = float(np.asarray(yaws, float)[int(info.index)]) + self.s.lidar_mount[2]
            self.heading_update(yaw)
        return info

    def _ambiguous(self, t, centres, odom) -> bool:
        state, ego = self._moved(odom)
        x, P = U.tracker_predict(state, t, self.s, ego)
        m = self.s.lidar_mount
        c, s = math.cos(m[2]), math.sin(m[2])
        R = np.array([[c, s], [-s, c]])
        S = R @ P[:2, :2] @ R.T + self.s.lidar_sigma ** 2 * np.eye(2)
        y = centres - U.to_sensor_frame(x[:2], m)
        d2 = np.sum(y * np.linalg.solve(S, y.T).T, axis=1)
        return int(np.sum(d2 <= self.s.lidar_gate)) >= 2

    def heading_update(self, yaw: float) -> bool:
        """Kalman update of the velocity direction ``atan2(vy, vx)`` with a box yaw [rad, base
        frame, mod pi; the sign nearest the current velocity is taken], std
        ``heading_sigma``, gated at 1-dof 99 %. Only for moving tracks. Returns whether used."""
        x = np.asarray(self.state.x, float)
        if math.hypot(x[2], x[3]) < self.heading_min_speed:
            return False
        vdir = math.atan2(x[3], x[2])
        z = yaw + math.pi * round((vdir - yaw) / math.pi)
        am = np.array([True])
        hx = lambda sig: np.arctan2(sig[:, 3], sig[:, 2])[:, None]
        s = self.s
        xn, Pn, inf = U.ukf_update(x, np.asarray(self.state.P), np.array([z]), hx,
                                   np.array([[self.heading_sigma ** 2]]), s.alpha, s.beta,
                                   s.kappa, am)
        if not float(inf.d2) <= 6.63:
            return False
        self.state = self.state._replace(x=xn, P=0.5 * (Pn + Pn.T))
        return True

    def camera_step(self, t: float, det: C.CameraDetection | None, odom=None, ego_vel=None):
        """Process one camera frame (a detection or None) at ``t`` [s]; StepInfo."""
        return self._step(C.to_event(det, t, self.s), odom, ego_vel)

    def predict(self, t: float, odom=None):
        """Estimate ``(x, P)`` at ``t`` [s] in the ego frame of odometry pose ``odom``
        (state layout of :mod:`ukf`); NaN before the first initialisation."""
        if not self.initialized:
            n = U.state_dim(self.s)
            return np.full(n, np.nan), np.full((n, n), np.nan)
        state, ego = self._moved(odom)
        return U.tracker_predict(state, t, self.s, ego)

    def ok(self, t: float, P) -> bool:
        """Trustworthy: initialised, an accepted update within ``max_age`` s and position std
        below ``max_pos_std`` m."""
        return (self.initialized and (t - float(self.state.t_accept)) <= self.max_age
                and bool(np.sqrt(max(P[0, 0], P[1, 1])) <= self.max_pos_std))

    def detect(self, scan):
        """LiDAR detector on one full scan: candidate centres (K, 2) [m] and yaws (K,) [rad,
        mod pi], LiDAR frame."""
        dets = D.detect_cars(scan, LIDAR_ANGLE_MIN, LIDAR_ANGLE_INC, self.cfg.detector)
        return (np.array([d.centre for d in dets], float).reshape(-1, 2),
                np.array([d.yaw for d in dets], float))

    def sense_lidar(self, scan):
        """Simulated LiDAR detector output: :meth:`detect` plus the extra per-detection error
        ``cfg.lidar_centre_sigma`` (Gaussian, per axis). Returns (centres (K, 2), yaws (K,))."""
        cen, yaws = self.detect(scan)
        if self.cfg.lidar_centre_sigma > 0 and len(cen):
            cen = cen + self.cfg.lidar_centre_sigma * self.rng.standard_normal(cen.shape)
        return cen, yaws

    def simulate_camera(self, rel, scan=None):
        """One simulated camera frame of the opponent at ``rel`` (x, y, yaw, base frame);
        hidden when ``cfg.occlusion`` and the scan shows a wall in front of it."""
        vis = True
        if self.cfg.occlusion and scan is not None:
            vis = visible_in_scan(scan, rel, self.cfg.lidar_offset)
        return C.simulate_detection(tuple(float(v) for v in rel), self.cfg.camera, self.rng,
                                    self.cfg.range_model, visible=vis)

    def update(self, t: float, scan, ego_pose, ego_vel=None, opp_pose=None):
        """Closed-loop step at control time ``t`` [s].

        ``scan`` (1080,) the ego's full scan [m]; ``ego_pose`` (3,) world [x, y, yaw] (also the
        odometry); ``ego_vel`` (3,) ego body [vx, vy, yaw rate] (needed only with
        ``cfg.ego_motion="none"``); ``opp_pose`` (3,) the TRUE opponent world pose, used only to
        simulate the camera (None: LiDAR only). The LiDAR / camera fire at their configured
        rates from the first call on. Returns ``(opp_pose_world (3,), opp_vel_body (3,), ok)``:
        [x, y, yaw] [m, rad] and [vx, vy, yaw rate] in the opponent's body frame [m/s, rad/s];
        the yaw is the heading of the estimated velocity (held when slower than 0.3 m/s).
        Before the first detection a placeholder 10 m ahead of the ego is returned, ok False.
        """
        ego_pose = np.asarray(ego_pose, float).reshape(3)
        if ego_vel is None and self._prev is not None and t > self._prev[0]:
            ego_vel = relative_pose(self._prev[1], ego_pose)[:2] / (t - self._prev[0])
        self._prev = (float(t), ego_pose)
        if self._next is None:
            self._next = [float(t), float(t)]
        if t + 1e-9 >= self._next[0]:
            self._next[0] += 1.0 / self.cfg.lidar_rate * max(
                1, math.floor((t + 1e-9 - self._next[0]) * self.cfg.lidar_rate) + 1)
            cen, yaws = self.sense_lidar(scan)
            self.lidar_step(t, cen, ego_pose, ego_vel, yaws)
        if opp_pose is not None and t + 1e-9 >= self._next[1]:
            self._next[1] += 1.0 / self.cfg.camera_rate * max(
                1, math.floor((t + 1e-9 - self._next[1]) * self.cfg.camera_rate) + 1)
            rel = relative_pose(ego_pose, np.asarray(opp_pose, float))
            self.camera_step(t, self.simulate_camera(rel, scan), ego_pose, ego_vel)
        x, P = self.predict(t, ego_pose)
        if not self.initialized:
            c, s = math.cos(ego_pose[2]), math.sin(ego_pose[2])
            return (np.array([ego_pose[0] + 10 * c, ego_pose[1] + 10 * s, ego_pose[2]]),
                    np.zeros(3), False)
        c, s = math.cos(ego_pose[2]), math.sin(ego_pose[2])
        Rm = np.array([[c, -s], [s, c]])
        p_w = ego_pose[:2] + Rm @ x[:2]
        if self.cfg.ego_motion != "none":
            v_w = Rm @ x[2:4]
        else:
            ev = np.zeros(3) if ego_vel is None else np.asarray(ego_vel, float)
            w = ev[2]
            v_w = Rm @ (ev[:2] + x[2:4] + w * np.array([-x[1], x[0]]))
        speed = float(np.hypot(*v_w))
        yaw = math.atan2(v_w[1], v_w[0]) if speed > 0.3 else (
            self._yaw if self._yaw is not None else float(ego_pose[2]))
        if self._last is not None and t > self._last[0]:
            rate = U.wrap_angle(yaw - self._last[1]) / (t - self._last[0])
            self._yaw_rate += 0.3 * (float(np.clip(rate, -3.2, 3.2)) - self._yaw_rate)
        self._yaw, self._last = yaw, (float(t), yaw)
        cy, sy = math.cos(yaw), math.sin(yaw)
        w = (float(x[U.OMEGA]) if self.s.motion_model == "ct" and self.cfg.ego_motion == "world"
             else self._yaw_rate)  # the "ct" state carries the opponent's own yaw rate
        vb = np.array([cy * v_w[0] + sy * v_w[1], -sy * v_w[0] + cy * v_w[1], w])
        return np.array([p_w[0], p_w[1], yaw]), vb, self.ok(t, P)


def estimated_opponent_states(times, scans, ego_poses, ego_vels=None, opp_poses=None,
                              settings: PoseSettings = SIM_SETTINGS,
                              cfg: SimConfig = SimConfig(), seed: int = 0):
    """Estimator output for a whole recorded episode (one :meth:`OpponentEstimator.update`
    per control step): ``times`` (T,) [s], ``scans`` (T, 1080) [m], ``ego_poses`` (T, 3) world,
    ``ego_vels`` (T, 3) body or None, ``opp_poses`` (T, 3) true world poses for the simulated
    camera or None (LiDAR only). Returns ``(opp_pose_world (T, 3), opp_vel_body (T, 3),
    ok (T,))``, all finite."""
    times = np.asarray(times, float)
    n = len(times)
    scans = np.asarray(scans)
    ego_poses = np.asarray(ego_poses, float)
    if scans.ndim != 2 or len(scans) != n or ego_poses.shape != (n, 3):
        raise ValueError(f"need scans (T, B) and ego_poses (T, 3) for T = {n} times, got "
                         f"{scans.shape} and {ego_poses.shape}")
    for name, a in (("ego_vels", ego_vels), ("opp_poses", opp_poses)):
        if a is not None and np.shape(a) != (n, 3):
            raise ValueError(f"{name} must be (T, 3) = ({n}, 3), got {np.shape(a)}")
    est = OpponentEstimator(settings, cfg, seed)
    P, V, ok = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, bool)
    for k in range(n):
        P[k], V[k], ok[k] = est.update(times[k], scans[k], ego_poses[k],
                                       None if ego_vels is None else ego_vels[k],
                                       None if opp_poses is None else opp_poses[k])
    return P, V, ok


# --------------------------------------------------------------------------- study
@dataclass
class EpisodeResult:
    """Per-episode streams for scoring/plotting, all in the ego base frame [m]. ``out_*``:
    10 Hz outputs (``out_x`` NaN before the first initialisation; ``out_age`` [s] since the
    last used measurement; ``out_ok`` the estimator's own trust flag,
    :meth:`OpponentEstimator.ok`); ``lidar_*``: LiDAR updates the filter used (chosen
    candidate, base frame with the true mount); ``cam_*``: true camera detections (YOLO /
    depth points with the calibrated offsets, and raw ``r (cos, sin)``);
    ``event_*``: the estimate right after each sensor event (once initialised)."""

    out_t: np.ndarray
    out_age: np.ndarray
    out_ok: np.ndarray
    out_x: np.ndarray
    out_gt: np.ndarray
    lidar_t: np.ndarray
    lidar_p: np.ndarray
    lidar_gt: np.ndarray
    lidar_raw: np.ndarray
    yolo_t: np.ndarray
    yolo_p: np.ndarray
    yolo_raw: np.ndarray
    yolo_gt: np.ndarray
    depth_t: np.ndarray
    depth_p: np.ndarray
    depth_raw: np.ndarray
    depth_gt: np.ndarray
    event_t: np.ndarray
    event_x: np.ndarray
    event_gt: np.ndarray
    counts: dict
    crashed: bool


def _noisy_odometry(ego, noise, dt, rng):
    """Odometry poses (T, 3): the true pose increments plus white noise (std ``noise[0] * dt``
    on each translation component, ``noise[1] * dt`` on the yaw)."""
    if len(ego) == 0:
        return ego.copy()
    inc = relative_pose(ego[:-1], ego[1:])
    inc = inc + rng.standard_normal(inc.shape) * np.array([noise[0], noise[0], noise[1]]) * dt
    out = [ego[0]]
    for d in inc:
        out.append(compose(out[-1], d))
    return np.array(out)


def process_episode(ep: Episode, cfg: SimConfig = SimConfig(),
                    settings: PoseSettings = SIM_SETTINGS, seed: int = 0,
                    est_kw: dict | None = None) -> EpisodeResult:
    """Sensor streams of one episode through the detectors and the filter (numpy, causal);
    ``est_kw``: extra :class:`OpponentEstimator` options."""
    rng = np.random.default_rng(seed)
    est = OpponentEstimator(settings, cfg, seed=int(rng.integers(2 ** 31)), **(est_kw or {}))
    T = len(ep.t)
    gt = relative_pose(ep.ego, ep.opp) if T else np.zeros((0, 3))
    odom = _noisy_odometry(ep.ego, cfg.odom_noise, cfg.control_dt, rng)
    ovel = np.zeros((T, 2))
    if T > 1:
        ovel[1:] = relative_pose(odom[:-1], odom[1:])[:, :2] / np.diff(ep.t)[:, None]
        ovel[0] = ovel[1]
    lt = sensor_ticks(ep.t, cfg.lidar_rate, rng.uniform(0, 1 / cfg.lidar_rate))
    ct = sensor_ticks(ep.t, cfg.camera_rate, rng.uniform(0, 1 / cfg.camera_rate))
    ot = sensor_ticks(ep.t, cfg.output_rate, 1.0 / cfg.output_rate)  # t = 0.1, 0.2, ... s
    lm_true = (cfg.lidar_offset, 0.0, 0.0)
    cm = settings.camera_mount
    rec = {k: [] for k in ("ot", "ox", "og", "lt", "lp", "lg", "lr", "yt", "yp", "yr", "yg",
                           "dt", "dp", "dr", "dg", "et", "ex", "eg", "oa", "ok")}
    cnt = {"lidar_ambiguous": 0, "lidar_events": 0, "lidar_used": 0, "lidar_wrong": 0, "lidar_with_opponent": 0,
           "camera_events": 0, "camera_true": 0, "camera_fp": 0, "camera_used": 0}
    for k in range(T):
        t = float(ep.t[k])
        if lt[k]:
            cen, yaws = est.sense_lidar(ep.scan[k])
            info = est.lidar_step(t, cen, odom[k], ovel[k], yaws)
            cnt["lidar_events"] += 1
            base = U.from_sensor_frame(cen, lm_true) if len(cen) else cen
            if _nearest(base, gt[k])[1] <= 0.5:
                cnt["lidar_with_opponent"] += 1
            if bool(info.accepted) or bool(info.reinit):
                j = int(info.index)
                cnt["lidar_used"] += 1
                cnt["lidar_wrong"] += int(np.hypot(*(base[j] - gt[k, :2])) > 0.5)
                rec["lt"].append(t)
                rec["lp"].append(U.from_sensor_frame(cen[j], settings.lidar_mount))
                rec["lr"].append(cen[int(info.index)])
                rec["lg"].append(gt[k, :2])
        if ct[k]:
            det = est.simulate_camera(gt[k], ep.scan[k])
            info = est.camera_step(t, det, odom[k], ovel[k])
            cnt["camera_events"] += 1
            cnt["camera_used"] += int(bool(info.accepted) or bool(info.reinit))
            if det is not None and det.false_positive:
                cnt["camera_fp"] += 1
            elif det is not None:
                cnt["camera_true"] += 1
                u = np.array([math.cos(det.bearing), math.sin(det.bearing)])
                rec["yt"].append(t)
                rec["yp"].append(U.from_sensor_frame((det.r_yolo - settings.yolo_bias) * u, cm))
                rec["yr"].append(det.r_yolo * u)
                rec["yg"].append(gt[k, :2])
                if L.depth_is_valid(det.r_yolo, det.depth, settings):
                    rec["dt"].append(t)
                    rec["dp"].append(U.from_sensor_frame(
                        (det.depth + settings.depth_offset) * u, cm))
                    rec["dr"].append(det.depth * u)
                    rec["dg"].append(gt[k, :2])
        if (lt[k] or ct[k]) and est.initialized:
            x, _ = est.predict(t, odom[k])  # the estimate right after this step's update(s)
            rec["et"].append(t)
            rec["ex"].append(x[:2])
            rec["eg"].append(gt[k, :2])
        if ot[k]:
            x, P = est.predict(t, odom[k])
            rec["ok"].append(bool(est.ok(t, P)))
            rec["ot"].append(t)
            rec["oa"].append(t - float(est.state.t_accept) if est.initialized else math.inf)
            rec["ox"].append(x[:2])
            rec["og"].append(gt[k, :2])

    cnt["lidar_ambiguous"] = est.n_ambiguous

    def arr(key, w=2):
        return np.array(rec[key], float).reshape(-1, w) if w else np.array(rec[key], float)

    return EpisodeResult(
        out_t=arr("ot", 0), out_age=arr("oa", 0),
        out_ok=np.array(rec["ok"], bool), out_x=arr("ox"), out_gt=arr("og"), lidar_t=arr("lt", 0),
        lidar_p=arr("lp"), lidar_gt=arr("lg"), lidar_raw=arr("lr"), yolo_t=arr("yt", 0),
        yolo_p=arr("yp"), yolo_raw=arr("yr"), yolo_gt=arr("yg"), depth_t=arr("dt", 0),
        depth_p=arr("dp"), depth_raw=arr("dr"), depth_gt=arr("dg"), event_t=arr("et", 0),
        event_x=arr("ex"), event_gt=arr("eg"), counts=cnt,
        crashed=ep.crashed)


def _rmse(est, gt):
    e = np.asarray(est, float).reshape(-1, 2) - np.asarray(gt, float).reshape(-1, 2)
    if len(e) == 0:
        return [math.nan, math.nan]
    return [float(v) for v in np.sqrt(np.mean(e ** 2, axis=0))]


def summarize(results: list, loss_threshold: float = 0.5, cfg: SimConfig = SimConfig(),
              warmup_s: float = 1.0) -> dict:
    """Pooled scores over episodes.

    * ``rmse[sensor] = [x, y]`` [m], ego frame, each sensor on its own measurements: ``lidar``
      the candidates the filter used (accepted / re-initialising LiDAR updates, as the real log's
      LiDAR rows are the paper filter's updates); ``yolo`` every true camera detection and
      ``depth`` those with a valid depth reading, placed with the calibrated camera mount, YOLO
      bias and depth offset (``rmse_raw``: the log convention ``r (cos t, sin t)``, no offsets);
      ``ukf`` every 10 Hz output from ``warmup_s`` (1 s, as the real-log scoring skips its first
      second) after the track's first initialisation on: the continuous estimate, predicted
      between measurements. ``ukf_with_warmup``: the same including the warm-up.
    * ``ukf_when_ok``: the 10 Hz RMSE over the scored outputs the estimator itself flags as
      trustworthy (:meth:`OpponentEstimator.ok`: a recent update, position std <= 0.5 m), and
      ``ok_share`` their share: what a consumer that honours the flag sees.
    * ``paired[sensor]``: on that sensor's own samples after the warm-up, the sensor's RMSE
      and the filter's right after that step's update (``{"sensor", "ukf", "n"}``): the
      like-for-like comparison (the paper logged its filter at the measurement rows).
    * ``track_loss_rate``: share of the scored 10 Hz outputs more than ``loss_threshold``
      (0.5 m) from the true opponent centre; ``max_loss_s`` the longest such stretch [s].
    * ``wrong_cluster_share``: share of the used LiDAR updates whose chosen cluster centre lies
      more than 0.5 m from the true opponent centre (a wall or clutter, not the car).
    """
    if warmup_s < 0:
        raise ValueError(f"warmup_s must be >= 0, got {warmup_s}")
    cat = lambda a: np.concatenate([getattr(r, a) for r in results]) if results else np.zeros(0)
    cat2 = lambda a: np.concatenate([getattr(r, a).reshape(-1, 2) for r in results])
    ox, og = cat2("out_x"), cat2("out_gt")
    have = np.all(np.isfinite(ox), axis=1)
    t_init = []  # per episode: first initialised output time (inf if never)
    for r in results:
        h = np.all(np.isfinite(r.out_x), axis=1)
        t_init.append(r.out_t[h][0] if h.any() else math.inf)
    scored = have & np.concatenate([r.out_t >= ti + warmup_s for r, ti in zip(results, t_init)])
    okv = np.concatenate([r.out_ok for r in results]) if results else np.zeros(0, bool)
    err = np.hypot(*(ox[scored] - og[scored]).T)
    best = 0
    for r, ti in zip(results, t_init):
        h = np.all(np.isfinite(r.out_x), axis=1) & (r.out_t >= ti + warmup_s)
        e = np.hypot(*(r.out_x[h] - r.out_gt[h]).T) > loss_threshold
        run = 0
        for v in e:
            run = run + 1 if v else 0
            best = max(best, run)
    counts = {}
    for r in results:
        for k, v in r.counts.items():
            counts[k] = counts.get(k, 0) + v
    paired = {}
    for name, (tk, pk, gk) in {"lidar": ("lidar_t", "lidar_p", "lidar_gt"),
                               "depth": ("depth_t", "depth_p", "depth_gt"),
                               "yolo": ("yolo_t", "yolo_p", "yolo_gt")}.items():
        sp, up, gp = [], [], []
        for r, ti in zip(results, t_init):
            at = {round(float(t), 6): j for j, t in enumerate(r.event_t)}
            for t, p, g in zip(getattr(r, tk), getattr(r, pk), getattr(r, gk)):
                j = at.get(round(float(t), 6))
                if j is not None and t >= ti + warmup_s:
                    sp.append(p)
                    up.append(r.event_x[j])
                    gp.append(g)
        paired[name] = {"sensor": _rmse(sp, gp), "ukf": _rmse(up, gp), "n": len(sp)}
    out = {
        "rmse": {"lidar": _rmse(cat2("lidar_p"), cat2("lidar_gt")),
                 "depth": _rmse(cat2("depth_p"), cat2("depth_gt")),
                 "yolo": _rmse(cat2("yolo_p"), cat2("yolo_gt")),
                 "ukf": _rmse(ox[scored], og[scored])},
        "ukf_with_warmup": _rmse(ox[have], og[have]),
        "ukf_when_ok": _rmse(ox[scored & okv], og[scored & okv]),
        "ok_share": float(np.mean(okv[scored])) if scored.any() else 0.0,
        "rmse_raw": {"lidar": _rmse(cat2("lidar_raw"), cat2("lidar_gt")),
                     "depth": _rmse(cat2("depth_raw"), cat2("depth_gt")),
                     "yolo": _rmse(cat2("yolo_raw"), cat2("yolo_gt"))},
        "paired": paired,
        "track_loss_rate": float(np.mean(err > loss_threshold)) if len(err) else 1.0,
        "max_loss_s": best / cfg.output_rate,
        "wrong_cluster_share": (counts.get("lidar_wrong", 0) / counts["lidar_used"]
                                if counts.get("lidar_used") else 0.0),
        "episodes": len(results),
        "crashed": int(sum(r.crashed for r in results)),
        "n": {"lidar": len(cat("lidar_t")), "depth": len(cat("depth_t")),
              "yolo": len(cat("yolo_t")), "ukf": int(scored.sum()),
              "ukf_warmup": int((have & ~scored).sum()),
              "ukf_uninitialised": int((~have).sum())},
        "warmup_s": warmup_s,
        "acquisition_s": (float(np.mean([t for t in t_init if math.isfinite(t)]))
                          if any(math.isfinite(t) for t in t_init) else math.nan),
        "counts": counts,
    }
    return out


def _process_job(job):
    ep, cfg, settings, seed = job
    return process_episode(ep, cfg, settings, seed=seed)


def run_study(episodes: int = 100, track: str | None = None, cfg: SimConfig = SimConfig(),
              settings: PoseSettings = SIM_SETTINGS, seed: int = 0, chunk: int = 25,
              keep: int = 1, warmup_s: float = 1.0, workers: int = 1) -> tuple:
    """Simulate ``episodes`` runs (JAX, in chunks of ``chunk``), run each through the
    detectors and the filter (numpy; in ``workers`` processes), and score them
    (:func:`summarize`). Returns ``(summary, kept)`` with the first ``keep``
    :class:`EpisodeResult` for plotting. Results do not depend on ``workers``."""
    if episodes < 1 or chunk < 1 or workers < 1:
        raise ValueError(f"need episodes, chunk and workers >= 1, got {episodes}, {chunk}, "
                         f"{workers}")
    results = []
    pool = None
    if workers > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(workers)
    try:
        for first in range(0, episodes, chunk):
            n = min(chunk, episodes - first)
            eps = simulate_episodes(n, track, cfg, seed, first)
            jobs = [(ep, cfg, settings, (seed * 1_000_003 + first + i) % (2 ** 31))
                    for i, ep in enumerate(eps)]
            results.extend(pool.map(_process_job, jobs) if pool else map(_process_job, jobs))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return summarize(results, cfg=cfg, warmup_s=warmup_s), results[:keep]


# --------------------------------------------------------------------------- calibration
def calibrate_sim_settings(episodes=20, track: str | None = None,
                           cfg: SimConfig = SimConfig(), seed: int = 1000,
                           base: PoseSettings = SIM_SETTINGS) -> tuple:
    """Fit the sensor models of the simulated car as the real car was calibrated
    (:func:`logs.sensor_fit` against ground truth) on calibration episodes (``episodes``: a
    count simulated with ``seed`` -- use one not used for scoring -- or a list of
    :class:`Episode`). LiDAR rows: the candidate nearest the truth (if within 0.5 m); camera
    rows: true detections (with the range model first refitted on these episodes by
    :func:`fit_sim_range_model`). The mounts are the known ones of ``cfg``. Process noise
    (``q_acc``, ``q_pos``) is not fitted. Returns ``(settings, fit)``; ``fit["range_model"]``
    is the ``(a, b, c)`` to put in ``SimConfig.range_model``."""
    eps = simulate_episodes(episodes, track, cfg, seed) if isinstance(episodes, int) \
        else list(episodes)
    abc = fit_sim_range_model(eps, cfg, seed)
    cfg = dataclasses.replace(cfg, range_model=abc)
    rows = []
    for i, ep in enumerate(eps):
        rng = np.random.default_rng(seed + i)
        est = OpponentEstimator(base, cfg, seed=seed + i)
        gt = relative_pose(ep.ego, ep.opp)
        lt = sensor_ticks(ep.t, cfg.lidar_rate, rng.uniform(0, 1 / cfg.lidar_rate))
        ct = sensor_ticks(ep.t, cfg.camera_rate, rng.uniform(0, 1 / cfg.camera_rate))
        for k in range(len(ep.t)):
            t = ep.t[k] + 100.0 * i
            if lt[k]:
                cen, _ = est.sense_lidar(ep.scan[k])
                base_c = U.from_sensor_frame(cen, (cfg.lidar_offset, 0, 0)) if len(cen) else cen
                j, d = _nearest(base_c, gt[k])
                if d <= 0.5:
                    rows.append((1, t, cen[j][0], cen[j][1], 0, 0, 0, *gt[k]))
            if ct[k]:
                det = est.simulate_camera(gt[k], ep.scan[k])
                if det is not None and not det.false_positive:
                    rows.append((2, t, 0, 0, det.r_yolo, det.depth, det.bearing, *gt[k]))
    a = np.array(rows, float)
    a = a[np.argsort(a[:, 1], kind="stable")]
    log = L.PoseLog(path="sim", t=a[:, 1], flag=a[:, 0].astype(int), lidar=a[:, 2:4],
                    rgb=a[:, 4], depth=a[:, 5], theta=a[:, 6], cam_yaw=np.zeros(len(a)),
                    gt=a[:, 7:9], gt_yaw=a[:, 9], paper_ukf=np.zeros((len(a), 2)))
    # the camera mount is known by construction (bearings of a car mostly straight ahead do
    # not pin its x down); the LiDAR "mount" is fitted in full, as on the real car: it also
    # absorbs the detector's bias (the near edge of a cluster, a minimum over noisy returns,
    # lies ~2 sigma_r too close)
    fit = L.sensor_fit(log, base, lidar_mount="full",
                       camera_mount=(cfg.camera.mount[0], cfg.camera.mount[1],
                                     cfg.camera.mount[3]))
    fit["range_model"] = abc
    return base.replace(**{k: v for k, v in fit.items() if k != "range_model"}), fit


# --------------------------------------------------------------------------- plot
def plot_episode(r: EpisodeResult, path, title: str = "") -> None:
    """Estimate vs truth (x and y panels, ego frame) of one episode to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for a, ax in enumerate(axes):
        ax.plot(r.out_t, r.out_gt[:, a], "k-", lw=2, label="truth")
        ax.plot(r.lidar_t, r.lidar_p[:, a], "o", ms=4, color="tab:green", label="LiDAR (used)")
        ax.plot(r.depth_t, r.depth_p[:, a], ".", ms=5, color="tab:purple", label="depth")
        ax.plot(r.yolo_t, r.yolo_p[:, a], "x", ms=4, color="tab:orange", label="YOLO")
        ax.plot(r.out_t, r.out_x[:, a], "-", color="tab:red", lw=1.5, label="UKF 10 Hz")
        ax.set_ylabel(("x", "y")[a] + " (ego frame) [m]")
        ax.grid(alpha=0.3)
    axes[0].set_title(title or "simulated run: opponent position estimate vs truth")
    axes[0].legend(fontsize=7, ncol=5, loc="best")
    axes[1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
