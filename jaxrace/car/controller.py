"""The car's safety controller: the whole node logic as a plain class, with no ROS import.

    ctl = CarController(Policy.load("policy.npz"), ControllerConfig())
    ctl.on_pose(Odometry(x, y, yaw, vx, vy, yaw_rate, stamp))      # localiser, map frame
    ctl.on_detection(Detection(bearing, box_height, depth, stamp))  # camera pipeline
    cmd = ctl.on_scan(LaserScan(ranges, angle_min, angle_increment, stamp), now)   # one cycle
    ctl.after_command()                # publish cmd first: the estimator's share of the cycle
    stop = ctl.watchdog(now)           # from a timer: a zero-speed Command when a sensor is stale
    last = ctl.shutdown(now)           # the final zero-speed command

The ROS node (``ros/jaxrace_ros``) only converts messages into these plain records and
publishes the returned `Command` s. Every cycle (one scan in, one command out):

1. Watchdogs: no scan / pose yet, a scan older than ``scan_timeout`` (0.1 s) or a pose older
   than ``pose_timeout`` (0.2 s) at ``now`` -> speed 0. A dead LiDAR publishes nothing, so the
   node also calls `watchdog` from a timer; it returns the stop command within one period.
2. The opponent: the numpy estimator (`jaxrace.perception.estimator.OpponentEstimator`) on the
   scan's LiDAR detections and the queued camera detections; while its track is not
   trustworthy the policy sees the "no opponent" observation it was trained with (zeros). In
   simulation the true opponent odometry may stand in (``opponent="truth"``). By default
   (``defer_estimator``) the estimator runs in `after_command`, once the command is out, and
   the command uses the previous scan's estimate moved to this scan's time.
3. `jaxrace.car.Driver`: observation and policy. A `SensorFault` (dead scan, non-finite pose),
   any other bad input or a non-finite action -> speed 0 with the reason.
4. The command clipped to the policy file's limits.

A stop command has steering 0 and speed 0 and carries its reason (`Command.reason`); each new
reason is logged once (warning), and the return to driving is logged too. Times are seconds on
one clock (ROS time: header stamps and the node clock). Units: m, rad, s, px.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional

import numpy as np

from jaxrace.car.driver import Driver
from jaxrace.car.observation import (
    MAX_BAD_BEAM_FRACTION,
    ObservationBuilder,
    SensorFault,
    check_scan,
)
from jaxrace.car.policy import Policy

__all__ = [
    "OPPONENT_SOURCES",
    "CameraDetection",
    "CarController",
    "Command",
    "ControllerConfig",
    "LaserScan",
    "Odometry",
    "make_estimator",
]

OPPONENT_SOURCES = ("estimator", "truth", "none")
ESTIMATOR_SETTINGS = ("real", "sim")


class LaserScan(NamedTuple):
    """sensor_msgs/LaserScan fields: ranges (1080,) m, angle_min / angle_increment rad, stamp s."""

    ranges: Any
    angle_min: float
    angle_increment: float
    stamp: float


class Odometry(NamedTuple):
    """nav_msgs/Odometry fields: map-frame pose x, y m, yaw rad; body-frame twist vx, vy m/s,
    yaw_rate rad/s; stamp s."""

    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    yaw_rate: float
    stamp: float


class CameraDetection(NamedTuple):
    """One opponent box of the camera pipeline: bearing rad (camera frame, left +), box height
    px (range by ``a / (h + b) + c``), depth m at the box centre (NaN: none), stamp s."""

    bearing: float
    box_height: float
    depth: float
    stamp: float


class Command(NamedTuple):
    """ackermann_msgs/AckermannDriveStamped content: steering rad, speed m/s, stamp s; reason
    None for a policy command, else why the car is stopped."""

    steer: float
    speed: float
    stamp: float
    reason: Optional[str] = None


@dataclass(frozen=True)
class ControllerConfig:
    """Watchdog timeouts (s), the opponent source and estimator settings.

    opponent: "estimator" (LiDAR + camera detections, the car), "truth" (`on_opponent`
    odometry as the opponent state, simulation only) or "none" (single-car observation).
    estimator_settings: "real" (the real car's calibration, `REAL_CAR`) or "sim" (the
    simulation's, `SIM_SETTINGS`). lidar_rate: Hz at which the LiDAR detector runs on the scans
    (the estimator's validated 1.5 Hz by default; each run costs milliseconds). range_model:
    (a, b, c) of the box-height range ``a / (h + b) + c`` (m from px; default the simulated
    camera's `SIM_RANGE_MODEL`: fit the real camera's). simulate_camera: with the estimator and
    `on_opponent` truth, also feed the estimator simulated camera frames (simulation only).
    defer_estimator: run the estimator after the command is out (`after_command`); the
    command then uses the previous scan's estimate moved to this scan's time at its own
    velocity and yaw rate (the LiDAR detector takes milliseconds, the estimate ages 1 scan).
    opponent_timeout: truth older than this is treated as lost (s).
    """

    scan_timeout: float = 0.1
    pose_timeout: float = 0.2
    opponent: str = "estimator"
    estimator_settings: str = "real"
    lidar_rate: float = 1.5
    range_model: tuple = (227.67041, 23.753362, -0.27493861)
    simulate_camera: bool = False
    defer_estimator: bool = True
    opponent_timeout: float = 0.5
    max_bad_fraction: float = MAX_BAD_BEAM_FRACTION
    seed: int = 0

    def __post_init__(self):
        for name in ("scan_timeout", "pose_timeout", "lidar_rate", "opponent_timeout"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ControllerConfig.{name} must be a finite number > 0, "
                                 f"got {v!r}")
        if self.opponent not in OPPONENT_SOURCES:
            raise ValueError(f"ControllerConfig.opponent must be one of {OPPONENT_SOURCES}, "
                             f"got {self.opponent!r}")
        if self.estimator_settings not in ESTIMATOR_SETTINGS:
            raise ValueError(f"ControllerConfig.estimator_settings must be one of "
                             f"{ESTIMATOR_SETTINGS}, got {self.estimator_settings!r}")
        if len(self.range_model) != 3 or not all(math.isfinite(float(v))
                                                 for v in self.range_model):
            raise ValueError(f"ControllerConfig.range_model must be 3 finite numbers (a, b, "
                             f"c), got {self.range_model!r}")
        if not 0.0 <= self.max_bad_fraction < 1.0:
            raise ValueError(f"ControllerConfig.max_bad_fraction must be in [0, 1), got "
                             f"{self.max_bad_fraction!r}")

    @classmethod
    def from_dict(cls, d: dict) -> ControllerConfig:
        """From a mapping (e.g. ROS parameters); unknown keys raise ValueError."""
        known = set(cls.__dataclass_fields__)
        extra = sorted(set(d) - known)
        if extra:
            raise ValueError(f"unknown controller settings {extra}; known: {sorted(known)}")
        kw = dict(d)
        if "range_model" in kw:
            kw["range_model"] = tuple(float(v) for v in kw["range_model"])
        return cls(**kw)


def make_estimator(config: ControllerConfig, route=None):
    """The numpy opponent estimator for the car: the chosen settings, the LiDAR detector at
    ``config.lidar_rate`` with no simulated detection noise; ``route`` the raceline ``(xy,
    length)`` for the track-aware prediction (used by the simulation settings)."""
    from jaxrace.perception.estimator import OpponentEstimator
    from jaxrace.perception.settings import REAL_CAR, SIM_SENSORS, SIM_SETTINGS

    settings = REAL_CAR if config.estimator_settings == "real" else SIM_SETTINGS
    sensors = SIM_SENSORS.replace(lidar_rate=float(config.lidar_rate), lidar_centre_sigma=0.0)
    return OpponentEstimator(settings, sensors, seed=config.seed, route=route)


def _finite_record(rec, fields, what: str) -> None:
    vals = [float(getattr(rec, f)) for f in fields]
    if not all(math.isfinite(v) for v in vals):
        bad = [f for f, v in zip(fields, vals) if not math.isfinite(v)]
        raise SensorFault(f"non-finite {what} field(s) {bad}")


class CarController:
    """Scan, pose, camera detections in; watchdog-guarded, clipped commands out (module doc).

    policy: the loaded policy file. builder: the observation builder (default: on the policy's
    raceline). estimator: an object with the `OpponentEstimator` interface (`update`,
    `camera_step`, `reset`; default `make_estimator(config)` when config.opponent is
    "estimator"). log: called with each new stop reason and the recovery message (default:
    the "jaxrace.car" logger's warning).
    """

    def __init__(self, policy: Policy, config: ControllerConfig = ControllerConfig(), *,
                 builder: ObservationBuilder | None = None, estimator=None,
                 log: Callable[[str], None] | None = None):
        self.policy = policy
        self.config = config
        if builder is None:
            builder = ObservationBuilder.from_policy(policy,
                                                     max_bad_fraction=config.max_bad_fraction)
        self.driver = Driver(policy, builder)
        if config.opponent == "estimator" and estimator is None:
            estimator = make_estimator(config, (builder.line_xy, float(builder.length)))
        self.estimator = estimator if config.opponent == "estimator" else None
        self.log = log if log is not None else logging.getLogger("jaxrace.car").warning
        self._reason: tuple[str, str] | None = None  # (kind, message) while stopped
        if self.estimator is not None:
            from jaxrace.perception import camera

            self._frame = camera.CameraDetection
            self._range_of = camera.range_from_height
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget all measurements and the opponent track (a new run)."""
        self.scan: LaserScan | None = None
        self.pose: Odometry | None = None
        self.opponent_truth: Odometry | None = None
        self._detections: list[CameraDetection] = []
        self._t_est = -math.inf  # latest time fed to the estimator
        self._pending = None  # deferred estimator input (scan, ego pose, ego vel, truth)
        self._est_out = None  # (time, (pose, body velocity) or None): its latest output
        self.opponent_ok = False
        self.opponent_state = None  # (pose (3,), body velocity (3,)) while ok
        self.n_late_detections = 0
        self.n_bad_detections = 0
        self.n_estimator_failures = 0
        self.last_command: Command | None = None
        self.driver.reset()
        if self.estimator is not None:
            self.estimator.reset()

    # ------------------------------------------------------------------ inputs
    def on_pose(self, odom: Odometry) -> None:
        """The ego's map-frame pose and body twist (the localiser's nav_msgs/Odometry)."""
        self.pose = Odometry(*(float(v) for v in odom))

    def on_opponent(self, odom: Odometry) -> None:
        """The true opponent odometry (simulation only: ``opponent="truth"`` or the simulated
        camera)."""
        self.opponent_truth = Odometry(*(float(v) for v in odom))

    def on_detection(self, det: CameraDetection) -> None:
        """Queue one camera detection; it reaches the estimator in the next cycle (in stamp
        order; one older than what the estimator has seen is dropped and counted)."""
        det = CameraDetection(*(float(v) for v in det))
        if not (math.isfinite(det.bearing) and math.isfinite(det.stamp)
                and math.isfinite(det.box_height) and det.box_height > 0):
            self.n_bad_detections += 1  # a malformed frame: nothing to track
            return
        self._detections.append(det)

    def on_scan(self, scan: LaserScan, now: float | None = None) -> Command:
        """Store the scan and run one cycle at `now` (default: the scan's stamp)."""
        self.scan = LaserScan(scan.ranges, float(scan.angle_min), float(scan.angle_increment),
                              float(scan.stamp))
        return self.cycle(self.scan.stamp if now is None else float(now))

    # ------------------------------------------------------------------ outputs
    def stale_reason(self, now: float) -> str | None:
        """Why the inputs are not fit to drive on at `now` (s), or None."""
        r = self._stale(now)
        return None if r is None else r[1]

    def _stale(self, now: float) -> tuple[str, str] | None:
        """(kind, message) of the first missing or stale input at `now`, or None."""
        c = self.config
        for what, rec, limit in (("scan", self.scan, c.scan_timeout),
                                 ("pose", self.pose, c.pose_timeout)):
            if rec is None:
                return f"no {what}", f"no {what} received yet"
            age = now - rec.stamp
            if not math.isfinite(age):
                return f"{what} time", f"{what} stamp {rec.stamp!r} is not a time"
            if age > limit:
                return (f"{what} stale",
                        f"{what} stale: {1e3 * age:.0f} ms old (limit {1e3 * limit:.0f} ms)")
            if age < -limit:
                return f"{what} time", f"{what} stamp {-1e3 * age:.0f} ms ahead of the clock"
        return None

    def watchdog(self, now: float) -> Command | None:
        """A stop command when the scan or pose is missing or stale at `now`, else None (call
        from a timer faster than the scan timeout)."""
        stale = self._stale(float(now))
        return None if stale is None else self._stop(float(now), stale[1], stale[0])

    def shutdown(self, now: float) -> Command:
        """The final zero-speed command (publish it before the node exits)."""
        return self._stop(float(now), "shutdown")

    def stop(self, now: float, reason: str) -> Command:
        """A zero-speed command for a reason of the caller's (e.g. a message it cannot read)."""
        return self._stop(float(now), str(reason))

    def after_command(self) -> None:
        """Run the deferred opponent estimator on the last cycle's scan (call right after
        publishing its command; with ``defer_estimator`` off there is nothing to do)."""
        if self._pending is None:
            return
        scan, ego_pose, ego_vel, truth = self._pending
        self._pending = None
        self._est_out = (scan.stamp, self._estimate(scan, ego_pose, ego_vel, truth))

    def cycle(self, now: float) -> Command:
        """One control step on the latest scan and pose at time `now` (s)."""
        stale = self._stale(now)
        if stale is not None:
            return self._stop(now, stale[1], stale[0])
        scan, pose, c = self.scan, self.pose, self.config
        try:
            check_scan(scan.ranges, c.max_bad_fraction)
            self.driver.builder.check_scan_angles(scan.angle_min, scan.angle_increment)
            _finite_record(pose, Odometry._fields, "pose")
            ego_pose = (pose.x, pose.y, pose.yaw)
            ego_vel = (pose.vx, pose.vy, pose.yaw_rate)
            opp = self._opponent(scan, ego_pose, ego_vel)
            steer, speed = self.driver.step(
                scan.ranges, ego_pose, ego_vel, *(opp if opp is not None else (None, None)),
                angle_min=scan.angle_min, angle_increment=scan.angle_increment)
        except SensorFault as e:
            return self._stop(now, f"sensor fault: {e}", "fault " + str(e).split(":")[0])
        except ValueError as e:  # bad scan angles, non-finite estimate or action
            return self._stop(now, f"refused: {e}", "refused " + str(e).split(":")[0])
        p = self.policy
        if not (math.isfinite(steer) and math.isfinite(speed)):
            return self._stop(now, f"non-finite action ({steer}, {speed})", "action")
        steer = min(max(steer, -p.steer_max), p.steer_max)
        speed = min(max(speed, p.speed_min), p.speed_max)
        if self._reason is not None:
            self.log(f"driving again (was stopped: {self._reason[1]})")
            self._reason = None
        self.last_command = Command(steer, speed, now, None)
        return self.last_command

    # ------------------------------------------------------------------ internals
    def _stop(self, now: float, reason: str, kind: str | None = None) -> Command:
        """The zero-speed command; the reason is logged when its kind changes."""
        kind = reason if kind is None else kind
        if self._reason is None or kind != self._reason[0]:
            self.log(f"speed 0: {reason}")
        self._reason = (kind, reason)
        self.driver.prev = (0.0, 0.0)  # the command the car now executes (an obs input)
        self.last_command = Command(0.0, 0.0, now, reason)
        return self.last_command

    def _opponent(self, scan: LaserScan, ego_pose, ego_vel):
        """(pose (3,), body velocity (3,)) of the opponent for the observation, or None."""
        c = self.config
        truth = self.opponent_truth
        if truth is not None and not (0 <= scan.stamp - truth.stamp <= c.opponent_timeout
                                      and all(math.isfinite(v) for v in truth)):
            truth = None
        if c.opponent == "none":
            state = None
        elif c.opponent == "truth":
            state = None if truth is None else (
                np.array([truth.x, truth.y, truth.yaw]),
                np.array([truth.vx, truth.vy, truth.yaw_rate]))
        elif not c.defer_estimator:
            state = self._estimate(scan, ego_pose, ego_vel, truth)
        else:
            if self._pending is not None:  # after_command was not called: catch up now
                self.after_command()
            state = self._predicted(scan.stamp)
            self._pending = (scan, ego_pose, ego_vel, truth)
        self.opponent_ok = state is not None
        self.opponent_state = state
        return state

    def _predicted(self, t: float):
        """The last estimator output moved to time t at its body velocity and yaw rate
        (constant turn rate and speed), or None (not trustworthy, too old or none)."""
        if self._est_out is None or self._est_out[1] is None:
            return None
        t0, (pose, vel) = self._est_out
        dt = t - t0
        if not 0.0 <= dt <= self.config.opponent_timeout:
            return None
        x, y, yaw = pose
        vx, vy, w = vel
        c, s = math.cos(yaw), math.sin(yaw)
        out = np.array([x + (c * vx - s * vy) * dt, y + (s * vx + c * vy) * dt, yaw + w * dt])
        return out, np.asarray(vel, float)

    def _estimate(self, scan: LaserScan, ego_pose, ego_vel, truth):
        """The estimator on the queued camera frames and this scan: (pose, body velocity)
        while its track is trustworthy, else None. An estimator failure (e.g. a covariance
        gone bad) is logged and resets the track: the car drives on with no opponent."""
        try:
            return self._estimate_unguarded(scan, ego_pose, ego_vel, truth)
        except Exception as e:  # the estimator's numerics, not the car's safety
            self.n_estimator_failures += 1
            self.log(f"opponent estimator failed ({e!r}); track reset, no opponent")
            self.estimator.reset()
            self._t_est = max(self._t_est, scan.stamp)
            return None

    def _estimate_unguarded(self, scan: LaserScan, ego_pose, ego_vel, truth):
        est = self.estimator
        t = scan.stamp
        pending = sorted(self._detections, key=lambda d: d.stamp)
        self._detections = [d for d in pending if d.stamp > t]
        for d in pending:
            if d.stamp > t:
                break
            if d.stamp < self._t_est:
                self.n_late_detections += 1
                continue
            r = float(self._range_of(d.box_height, self.config.range_model))
            depth = d.depth if (math.isfinite(d.depth) and d.depth > 0) else math.nan
            frame = self._frame((math.nan,) * 4, r, d.bearing, depth)
            est.camera_step(d.stamp, frame, np.asarray(ego_pose, float),
                            np.asarray(ego_vel, float))
            self._t_est = d.stamp
        sim_truth = None
        if self.config.simulate_camera and truth is not None:
            sim_truth = np.array([truth.x, truth.y, truth.yaw])
        pose_w, vel_b, ok = est.update(t, scan.ranges, np.asarray(ego_pose, float),
                                       np.asarray(ego_vel, float), opp_pose=sim_truth)
        self._t_est = max(self._t_est, t)
        if not ok:
            return None
        if not (np.isfinite(pose_w).all() and np.isfinite(vel_b).all()):
            return None
        return np.asarray(pose_w, float), np.asarray(vel_b, float)
