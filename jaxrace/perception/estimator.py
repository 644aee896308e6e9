"""The closed-loop opponent estimator: raw LiDAR scans (and a simulated camera) in, the
opponent's world pose, body velocity and a trust flag out (numpy only, causal).

Used by the evaluation (``--opponent-state estimated``) and by the simulated study
(:mod:`jaxrace.perception.study`); it takes scans and poses as plain arrays, so it needs
neither the env nor JAX. Frames: ego ``base_link`` (x forward, y left) for the track, world
for the closed-loop outputs. Units: m, rad, s.

On top of :func:`jaxrace.perception.ukf.tracker_step`, :class:`OpponentEstimator` adds:

* ego motion (``SimSensors.ego_motion``): ``"world"`` (default) is
  :func:`~jaxrace.perception.ukf.ego_motion_compensate` with the odometry increment: the
  velocity state is the opponent's own (world) velocity in the current ego frame, and with the
  coordinated-turn model of :data:`~jaxrace.perception.settings.SIM_SETTINGS` the turn rate its
  own yaw rate; ``"corotating"`` moves the track but keeps the velocity's ego-frame components;
  ``"none"`` leaves ego motion to the process noise. A new track starts at the ego's velocity.
* wall-lock guards: a scan with two or more candidates inside the gate is not used; a gated-out
  detection widens the kinematic covariance (``reject_inflation``) so the camera / LiDAR can
  pull a manoeuvring track back instead of the track being lost.
* the chosen box's yaw updates the direction of the velocity (``heading_sigma``).
* a trust flag from the filter's own covariance (scaled by the calibrated
  :data:`TRUST_STD_SCALE`) and the time since the last accepted measurement.
* a track-aware prediction (``route``: the raceline or centreline, world frame; with
  ``settings.motion_model="rl"``, the default of SIM_SETTINGS): through blind spells the track is
  predicted along that line (:func:`~jaxrace.perception.ukf.rl_transition`), which needs the
  odometry pose in the line's (map) frame; without a route the model is the coordinated turn.

Closed loop::

    from jaxrace.perception.estimator import OpponentEstimator
    est = OpponentEstimator(seed=0, route=(raceline_xy, raceline_length))  # SIM_SETTINGS
    est.reset()                                   # at every episode start
    # every control step, with the ego's full scan (EnvConfig(scan_mode="full")):
    pose_w, vel_b, ok = est.update(t, scan, ego_pose, ego_vel_body, opp_pose=true_opp_pose)
    # pose_w (3,) opponent [x, y, yaw] world [m, m, rad]; vel_b (3,) opponent [vx, vy, yaw
    # rate] in its body frame [m/s, m/s, rad/s]; ok False: no trustworthy track.

``opp_pose`` (the true world pose) is used ONLY to simulate the camera detector (the env renders
no images); without it the estimator runs on the LiDAR alone. A whole recorded episode at once:
:func:`estimated_opponent_states`.
"""

from __future__ import annotations

import math

import numpy as np

from jaxrace.geometry import rotation, to_local, to_world, wrap_angle
from jaxrace.vehicle import CAR_LENGTH, CAR_WIDTH

from . import camera, events, lidar_detect, ukf
from .settings import (
    LIDAR_ANGLE_INC,
    LIDAR_ANGLE_MIN,
    SIM_SENSORS,
    SIM_SETTINGS,
    PoseSettings,
    SimSensors,
)

__all__ = [
    "TRUST_STD_SCALE",
    "OpponentEstimator",
    "box_ranges",
    "compose_pose",
    "estimated_opponent_states",
    "relative_pose",
    "visible_in_scan",
]


# Scale from the filter's position std to the reported one, so that 95 % of the outputs flagged
# trustworthy lie within 2 reported std per axis: study.calibrate_trust on calibration runs,
# the larger of the tracks' scales (`scripts/estimate_pose.py --calibrate-trust --episodes 40
# --seed 1000 --track default,<shared>/tracks/Spielberg/Spielberg_map.yaml`, with the
# track-aware "rl" prediction of SIM_SETTINGS: 1.207 and 1.078).
TRUST_STD_SCALE = 1.207


# --------------------------------------------------------------------------- geometry
def relative_pose(ref, pose):
    """``pose`` (..., 3) world [x, y, yaw] expressed in the frame of ``ref`` (..., 3)."""
    ref = np.asarray(ref, float)
    pose = np.asarray(pose, float)
    yaw = wrap_angle(pose[..., 2] - ref[..., 2])
    return np.concatenate([to_local(pose[..., :2], ref), yaw[..., None]], axis=-1)


def compose_pose(pose, delta):
    """World pose after moving by ``delta`` (..., 3) expressed in the frame of ``pose``."""
    pose = np.asarray(pose, float)
    delta = np.asarray(delta, float)
    yaw = wrap_angle(pose[..., 2] + delta[..., 2])
    return np.concatenate([to_world(delta[..., :2], pose), yaw[..., None]], axis=-1)


def box_ranges(origin, ang, box, length: float = CAR_LENGTH, width: float = CAR_WIDTH):
    """Ranges [m] along beams at angles ``ang`` from ``origin`` (2,) to a box (x, y, yaw) of
    ``length`` x ``width``; inf on a miss (slab test; numpy twin of the env's
    ``jaxrace.sim.lidar.box_ranges``, which this numpy-only module may not import)."""
    box = np.asarray(box, float)
    lx, ly = to_local(np.asarray(origin, float)[:2], box)
    ux, uy = to_local(np.stack([np.cos(ang), np.sin(ang)], axis=-1),
                      np.array([0.0, 0.0, box[2]])).T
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
    rb = box_ranges((lidar_offset, 0.0), ang, rel)
    hit = np.isfinite(rb)
    if not hit.any():
        return False
    return bool(np.mean(scan[hit] >= rb[hit] - tol) >= 0.5)


# --------------------------------------------------------------------------- estimator
class OpponentEstimator:
    """Causal opponent tracker over the raw (simulated) sensors (UKF of :mod:`ukf`).

    Low-level (ego frame; ``odom`` = the ego's odometry pose [x, y, yaw] in any fixed frame,
    used only through increments): :meth:`lidar_step`, :meth:`camera_step`, :meth:`predict`.
    Closed loop (world frame, every control step): :meth:`update`.

    Trust: :meth:`std` is the reported position std per axis (the filter's, times
    ``std_scale``); :meth:`ok` flags an output trustworthy when a measurement was accepted
    within ``max_age`` s and both reported std are at most ``max_pos_std`` (0.25 m: then 2 std,
    the 95 % bound, stays within the 0.5 m that counts as a lost track).

    ``route``: the reference line for ``settings.motion_model="rl"`` (a
    :class:`~jaxrace.perception.ukf.Route`, an evenly spaced (M, 2) world line, or a tuple
    ``(xy, length)`` as the policy stores its raceline); ignored by the other models and by
    ``ego_motion`` other than "world".
    """

    def __init__(self, settings: PoseSettings = SIM_SETTINGS, sensors: SimSensors = SIM_SENSORS,
                 seed: int = 0, max_age: float = 2.0, max_pos_std: float = 0.25,
                 heading_sigma: float = 0.05, heading_min_speed: float = 0.5,
                 reject_inflation: float = 4.0, std_scale: float = TRUST_STD_SCALE,
                 route=None):
        if max_age <= 0 or max_pos_std <= 0 or heading_sigma <= 0 or std_scale <= 0:
            raise ValueError("max_age, max_pos_std, heading_sigma and std_scale must be > 0")
        if settings.motion_model != "cv" and sensors.ego_motion == "corotating":
            raise ValueError(f"motion_model {settings.motion_model!r} needs SimSensors.ego_motion 'world' or 'none' "
                             "(its turn rate is the opponent's own; 'corotating' turns the "
                             "velocity with the ego)")
        if reject_inflation < 1:
            raise ValueError(f"reject_inflation must be >= 1, got {reject_inflation}")
        if isinstance(route, tuple) and not isinstance(route, ukf.Route):
            route = ukf.make_route(*route)
        elif route is not None and not isinstance(route, ukf.Route):
            route = ukf.make_route(route)
        # the line is used by the "rl" model with world-velocity states only
        self.route = (route if settings.motion_model == "rl" and sensors.ego_motion == "world"
                      else None)
        self.reject_inflation = reject_inflation
        self.heading_sigma = heading_sigma
        self.heading_min_speed = heading_min_speed
        self.s = settings
        self.sensors = sensors
        self.seed = seed
        self.max_age = max_age
        self.max_pos_std = max_pos_std
        self.std_scale = std_scale
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Forget the track (call at every episode start)."""
        self.state = ukf.init_state(self.s)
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

    def _route(self, odom, pose=None):
        """The route in the current ego frame, placed with the ego's map-frame ``pose``
        (localisation; default the odometry pose ``odom``); None without a route or pose."""
        pose = odom if pose is None else pose
        if self.route is None or pose is None:
            return None
        return ukf.route_in_frame(self.route, np.asarray(pose, float))

    def _moved(self, odom):
        """``(state, ego)`` to hand to the tracker for the ego frame of odometry pose ``odom``
        (see ``SimSensors.ego_motion``)."""
        mode = self.sensors.ego_motion
        if mode == "none" or self.odom is None or odom is None:
            return self.state, None
        d = relative_pose(self.odom, odom)
        if mode == "world":
            return self.state, d
        x = np.array(self.state.x, float)
        x[:2] = to_local(x[:2], d)
        T = np.eye(len(x))
        T[:2, :2] = rotation(d[2]).T
        return self.state._replace(x=x, P=T @ np.asarray(self.state.P) @ T.T), None

    def _step(self, ev: events.Event, odom, ego_vel, pose=None):
        state, ego = self._moved(odom)
        self.state, _, _, info = ukf.tracker_step(state, ev.t, ev.sensor, ev.Z, ev.valid,
                                                  ev.mask, self.s, ego,
                                                  route=self._route(odom, pose))
        if odom is not None:
            self.odom = np.asarray(odom, float)
        if (bool(self.state.initialized) and not bool(info.accepted) and not bool(info.reinit)
                and bool(np.any(ev.valid)) and self.reject_inflation > 1):
            # a gated-out detection: the opponent may be manoeuvring (the low process noise
            # fits steady driving only), so let the next detection pull the track back
            P = np.array(self.state.P, float)
            P[:4, :4] *= self.reject_inflation
            self.state = self.state._replace(P=P)
        if bool(info.reinit) and self.sensors.ego_motion != "none" and ego_vel is not None:
            # the velocity state is the opponent's own (ego frame): start it at the ego's (a car
            # ahead on the same line), not at rest
            x = np.array(self.state.x, float)
            x[2:4] = np.asarray(ego_vel, float)[:2]
            self.state = self.state._replace(x=x)
        return info

    def lidar_step(self, t: float, centres, odom=None, ego_vel=None, yaws=None, pose=None):
        """Process one LiDAR detector output: candidate centres (K, 2) [m, LiDAR frame] at
        time ``t`` [s]; ``odom`` the odometry pose, ``ego_vel`` the ego body velocity (vx, vy)
        [m/s] (initialises the track's velocity), ``yaws`` (K,) the boxes' yaw (mod pi) [rad],
        ``pose`` the ego's map-frame pose that places the route (default ``odom``).

        Wall-lock guard: when two or more candidates fall inside the gate of an established
        track, the scan is ambiguous (the car beside a wall piece) and is not used
        (``self.n_ambiguous`` counts these). After an accepted update the chosen box's yaw
        (if given, and the track moves faster than ``heading_min_speed``) updates the direction
        of the velocity (:meth:`heading_update`). Returns the tracker's StepInfo.
        """
        centres = np.asarray(centres, float).reshape(-1, 2)
        if self.initialized and len(centres) > 1 and self._ambiguous(t, centres, odom,
                                                                        pose):
            self.n_ambiguous += 1
            centres, yaws = centres[:0], None
        info = self._step(events.lidar_event(t, centres), odom, ego_vel, pose)
        if yaws is not None and bool(info.accepted) and self.sensors.ego_motion != "none":
            yaw = float(np.asarray(yaws, float)[int(info.index)]) + self.s.lidar_mount[2]
            self.heading_update(yaw)
        return info

    def _ambiguous(self, t, centres, odom, pose=None) -> bool:
        state, ego = self._moved(odom)
        x, P = ukf.tracker_predict(state, t, self.s, ego, route=self._route(odom, pose))
        m = self.s.lidar_mount
        R = rotation(m[2]).T  # base -> LiDAR frame
        S = R @ P[:2, :2] @ R.T + self.s.lidar_sigma ** 2 * np.eye(2)
        y = centres - ukf.to_sensor_frame(x[:2], m)
        d2 = np.sum(y * np.linalg.solve(S, y.T).T, axis=1)
        return int(np.sum(d2 <= self.s.lidar_gate)) >= 2

    def heading_update(self, yaw: float) -> bool:
        """Kalman update of the velocity direction ``atan2(vy, vx)`` with a box yaw [rad, base
        frame, mod pi; the sign nearest the current velocity is taken], std
        ``heading_sigma``, gated at ``settings.component_gate`` (1 dof). Only for moving
        tracks. Returns whether used."""
        x = np.asarray(self.state.x, float)
        if math.hypot(x[2], x[3]) < self.heading_min_speed:
            return False
        vdir = math.atan2(x[3], x[2])
        z = yaw + math.pi * round((vdir - yaw) / math.pi)
        am = np.array([True])
        hx = lambda sig: np.arctan2(sig[:, 3], sig[:, 2])[:, None]
        s = self.s
        xn, Pn, inf = ukf.ukf_update(x, np.asarray(self.state.P), np.array([z]), hx,
                                     np.array([[self.heading_sigma ** 2]]), s.alpha, s.beta,
                                     s.kappa, am)
        if not float(inf.d2) <= s.component_gate:
            return False
        self.state = self.state._replace(x=xn, P=0.5 * (Pn + Pn.T))
        return True

    def camera_step(self, t: float, det: camera.CameraDetection | None, odom=None,
                    ego_vel=None, pose=None):
        """Process one camera frame (a detection or None) at ``t`` [s]; StepInfo."""
        return self._step(events.camera_detection_event(det, t, self.s), odom, ego_vel, pose)

    def predict(self, t: float, odom=None, pose=None):
        """Estimate ``(x, P)`` at ``t`` [s] in the ego frame of odometry pose ``odom``
        (state layout of :mod:`ukf`); NaN before the first initialisation."""
        if not self.initialized:
            n = ukf.state_dim(self.s)
            return np.full(n, np.nan), np.full((n, n), np.nan)
        state, ego = self._moved(odom)
        return ukf.tracker_predict(state, t, self.s, ego, route=self._route(odom, pose))

    def std(self, P) -> np.ndarray:
        """Reported position std (x, y) [m] of an estimate with covariance ``P``: the filter's
        times ``std_scale`` (calibrated, see :data:`TRUST_STD_SCALE`)."""
        P = np.asarray(P, float)
        return self.std_scale * np.sqrt(np.array([P[0, 0], P[1, 1]]))

    def ok(self, t: float, P) -> bool:
        """Trustworthy at ``t`` [s] with covariance ``P`` (from :meth:`predict`): initialised,
        a measurement accepted within ``max_age`` s and both :meth:`std` at most
        ``max_pos_std`` m."""
        return (self.initialized and (t - float(self.state.t_accept)) <= self.max_age
                and bool(np.max(self.std(P)) <= self.max_pos_std))

    def detect(self, scan):
        """LiDAR detector on one full scan: candidate centres (K, 2) [m] and yaws (K,) [rad,
        mod pi], LiDAR frame."""
        dets = lidar_detect.detect_cars(scan, LIDAR_ANGLE_MIN, LIDAR_ANGLE_INC,
                                        self.sensors.detector)
        return (np.array([d.centre for d in dets], float).reshape(-1, 2),
                np.array([d.yaw for d in dets], float))

    def sense_lidar(self, scan):
        """Simulated LiDAR detector output: :meth:`detect` plus the extra per-detection error
        ``sensors.lidar_centre_sigma`` (Gaussian, per axis). Returns (centres (K, 2), yaws
        (K,))."""
        cen, yaws = self.detect(scan)
        sigma = self.sensors.lidar_centre_sigma
        if sigma > 0 and len(cen):
            cen = cen + sigma * self.rng.standard_normal(cen.shape)
        return cen, yaws

    def simulate_camera(self, rel, scan=None):
        """One simulated camera frame of the opponent at ``rel`` (x, y, yaw, base frame);
        hidden when ``sensors.occlusion`` and the scan shows a wall in front of it."""
        sn = self.sensors
        vis = True
        if sn.occlusion and scan is not None:
            vis = visible_in_scan(scan, rel, sn.lidar_offset)
        return camera.simulate_detection(tuple(float(v) for v in rel), sn.camera, self.rng,
                                         sn.range_model, visible=vis)

    def update(self, t: float, scan, ego_pose, ego_vel=None, opp_pose=None):
        """Closed-loop step at control time ``t`` [s].

        ``scan`` (1080,) the ego's full scan [m]; ``ego_pose`` (3,) world [x, y, yaw] (also the
        odometry); ``ego_vel`` (3,) ego body [vx, vy, yaw rate] (needed only with
        ``sensors.ego_motion="none"``); ``opp_pose`` (3,) the TRUE opponent world pose, used
        only to simulate the camera (None: LiDAR only). The LiDAR / camera fire at their
        configured rates from the first call on. Returns ``(opp_pose_world (3,), opp_vel_body
        (3,), ok)``: [x, y, yaw] [m, rad] and [vx, vy, yaw rate] in the opponent's body frame
        [m/s, rad/s]; the yaw is the heading of the estimated velocity (held when slower than
        0.3 m/s). Before the first detection a placeholder 10 m ahead of the ego is returned,
        ok False.
        """
        sn = self.sensors
        ego_pose = np.asarray(ego_pose, float).reshape(3)
        if ego_vel is None and self._prev is not None and t > self._prev[0]:
            ego_vel = relative_pose(self._prev[1], ego_pose)[:2] / (t - self._prev[0])
        self._prev = (float(t), ego_pose)
        if self._next is None:
            self._next = [float(t), float(t)]
        if t + 1e-9 >= self._next[0]:
            self._next[0] += 1.0 / sn.lidar_rate * max(
                1, math.floor((t + 1e-9 - self._next[0]) * sn.lidar_rate) + 1)
            cen, yaws = self.sense_lidar(scan)
            self.lidar_step(t, cen, ego_pose, ego_vel, yaws)
        if opp_pose is not None and t + 1e-9 >= self._next[1]:
            self._next[1] += 1.0 / sn.camera_rate * max(
                1, math.floor((t + 1e-9 - self._next[1]) * sn.camera_rate) + 1)
            rel = relative_pose(ego_pose, np.asarray(opp_pose, float))
            self.camera_step(t, self.simulate_camera(rel, scan), ego_pose, ego_vel)
        x, P = self.predict(t, ego_pose)
        if not self.initialized:
            ahead = to_world(np.array([10.0, 0.0]), ego_pose)
            return np.array([ahead[0], ahead[1], ego_pose[2]]), np.zeros(3), False
        Rm = rotation(ego_pose[2])  # ego -> world
        p_w = to_world(x[:2], ego_pose)
        if sn.ego_motion != "none":
            v_w = Rm @ x[2:4]
        else:
            ev = np.zeros(3) if ego_vel is None else np.asarray(ego_vel, float)
            w = ev[2]
            v_w = Rm @ (ev[:2] + x[2:4] + w * np.array([-x[1], x[0]]))
        speed = float(np.hypot(*v_w))
        yaw = math.atan2(v_w[1], v_w[0]) if speed > 0.3 else (
            self._yaw if self._yaw is not None else float(ego_pose[2]))
        if self._last is not None and t > self._last[0]:
            rate = wrap_angle(yaw - self._last[1]) / (t - self._last[0])
            self._yaw_rate += 0.3 * (float(np.clip(rate, -3.2, 3.2)) - self._yaw_rate)
        self._yaw, self._last = yaw, (float(t), yaw)
        w = (float(x[ukf.OMEGA]) if ukf.kin_dim(self.s) > ukf.NX and sn.ego_motion == "world"
             else self._yaw_rate)  # the "ct"/"rl" state carries the opponent's own yaw rate
        vb = rotation(yaw).T @ v_w  # world -> opponent body
        return np.array([p_w[0], p_w[1], yaw]), np.array([vb[0], vb[1], w]), self.ok(t, P)


def estimated_opponent_states(times, scans, ego_poses, ego_vels=None, opp_poses=None,
                              settings: PoseSettings = SIM_SETTINGS,
                              sensors: SimSensors = SIM_SENSORS, seed: int = 0, route=None):
    """Estimator output for a whole recorded episode (one :meth:`OpponentEstimator.update`
    per control step): ``times`` (T,) [s], ``scans`` (T, 1080) [m], ``ego_poses`` (T, 3) world,
    ``ego_vels`` (T, 3) body or None, ``opp_poses`` (T, 3) true world poses for the simulated
    camera or None (LiDAR only); ``route`` the raceline (see :class:`OpponentEstimator`).
    Returns ``(opp_pose_world (T, 3), opp_vel_body (T, 3),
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
    est = OpponentEstimator(settings, sensors, seed, route=route)
    P, V, ok = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, bool)
    for k in range(n):
        P[k], V[k], ok[k] = est.update(times[k], scans[k], ego_poses[k],
                                       None if ego_vels is None else ego_vels[k],
                                       None if opp_poses is None else opp_poses[k])
    return P, V, ok
