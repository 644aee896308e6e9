"""Scripted drivers, jittable and vmappable: pure pursuit on the raceline, follow-the-gap on LiDAR,
and a passer (pure pursuit that overtakes where the track leaves room beside the opponent).

All return normalised actions (..., 2) in [-1, 1] as RaceEnv.step expects them
([steer / steer_max, speed mapped from [speed_min, speed_max]]).

    act = pure_pursuit(state, params, lookahead=0.6, speed=1.5)     # (A, 2), one env
    act = jax.vmap(pure_pursuit, (0, None, None, 0))(states, params, 0.6, speeds)  # batched
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from jaxrace.env.core import EnvParams, EnvState
from jaxrace.observation import layout as OL
from jaxrace.observation.builder import line_points_at
from jaxrace.sim import dynamics

__all__ = ["PASS_CAR_CLEARANCE", "PASS_WALL_CLEARANCE", "SCRIPTED_KINDS", "ScriptedDriver",
           "follow_the_gap", "parse_driver", "passer", "profile_speed", "pure_pursuit",
           "pure_pursuit_steer", "scripted_actions", "speed_to_action"]

SCRIPTED_KINDS = ("pure_pursuit", "follow_the_gap", "passer")
# m, the passer's margins to the other car's side and to the wall (docs/decisions.md: the
# passer's tuning)
PASS_CAR_CLEARANCE = 0.06
PASS_WALL_CLEARANCE = 0.12


# outward shift of the pursued point, in units of pure pursuit's corner cut (lookahead^2 kappa / 8):
# 0 solo crashes in 1024 pool episodes for 1.5-2.0, 0.4% at 2.5, 16.8% at 0 (docs/decisions.md)
CUT_GAIN = 1.75


def _point_index(s, length, n: int):
    """Index of the resampled line point (n per lap of `length` m) at or before arc length s."""
    return jnp.floor((s % length) / (length / n)).astype(jnp.int32) % n


def speed_to_action(speed, params: EnvParams):
    """Target speed (m/s) -> the normalised speed action in [-1, 1]."""
    span = params.speed_max - params.speed_min
    return jnp.clip(2.0 * (speed - params.speed_min) / span - 1.0, -1.0, 1.0)


def pure_pursuit_steer(pose, target_xy, wheelbase):
    """Steering angle (rad) of pure pursuit from pose [x, y, yaw] (..., 3) to target (..., 2).

    Curvature of the arc through the target, kappa = 2 y_local / d^2, and delta = atan(l kappa).
    """
    dx = target_xy[..., 0] - pose[..., 0]
    dy = target_xy[..., 1] - pose[..., 1]
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    x_l = c * dx + s * dy
    y_l = -s * dx + c * dy
    d2 = jnp.maximum(x_l * x_l + y_l * y_l, 1e-6)
    return jnp.arctan(wheelbase * 2.0 * y_l / d2)


def pure_pursuit(state: EnvState, params: EnvParams, lookahead=0.6, speed=1.5,
                 offset=0.0, cut_gain=CUT_GAIN):
    """Pure pursuit of the raceline for every car of one env: actions (A, 2) in [-1, 1].

    lookahead: m along the raceline ahead of each car's projection (state.s).
    speed: m/s target (scalar or (A,)). offset: m lateral shift of the followed line (left +).
    cut_gain: pure pursuit cuts corners by about lookahead^2 * curvature / 8, and the
        min-curvature racelines pass apexes with ~5 cm to spare, so the target is moved outward
        by cut_gain times that cut (curvature: the line's mean over the lookahead); 0 is plain
        pure pursuit (docs/decisions.md: solo crashes on lab loops 68% -> 0%).
    Needs only state.cars.pose, state.s, state.track_id, state.vehicle and params.tracks.
    """
    ts = params.tracks
    line = ts.line_xy[state.track_id]
    length = ts.length[state.track_id]
    kappa = ts.line_kappa[state.track_id]
    pose = state.cars.pose  # (A, 3)
    s_t = state.s + lookahead
    target = line_points_at(jnp, line, length, s_t)
    ahead = line_points_at(jnp, line, length, s_t + 0.1)
    tangent = ahead - target
    tangent = tangent / jnp.maximum(jnp.linalg.norm(tangent, axis=-1, keepdims=True), 1e-6)
    normal = jnp.stack([-tangent[..., 1], tangent[..., 0]], -1)
    n = kappa.shape[0]
    s_mid = state.s[..., None] + jnp.asarray(lookahead) * jnp.linspace(0.0, 1.0, 5)
    idx = _point_index(s_mid, length, n)
    cut = cut_gain * jnp.asarray(lookahead) ** 2 * kappa[idx].mean(-1) / 8.0
    target = target + (jnp.asarray(offset) - cut)[..., None] * normal
    wheelbase = state.vehicle.lf + state.vehicle.lr  # (A,)
    steer = pure_pursuit_steer(pose, target, wheelbase)
    steer_a = jnp.clip(steer / params.steer_max, -1.0, 1.0)
    speed_a = jnp.broadcast_to(speed_to_action(jnp.asarray(speed, jnp.float32), params),
                               steer_a.shape)
    return jnp.stack([steer_a, speed_a], -1)


def profile_speed(state, tracks, lookahead):
    """(A,) m/s: the raceline's speed profile at `lookahead` m ahead of each car's arc length
    (nearest resampled point), the most a line-following driver may go there."""
    n = tracks.num_points
    ds = tracks.length[state.track_id] / n
    j = jnp.round((state.s + lookahead) / ds).astype(jnp.int32) % n
    return tracks.line_v[state.track_id][j]


def passer(state: EnvState, params: EnvParams, lookahead=0.6, speed=3.0, engage=4.0,
           window=3.0, car_clearance=PASS_CAR_CLEARANCE, wall_clearance=PASS_WALL_CLEARANCE,
           ramp_in=3.5, ramp_out=3.0):
    """A scripted overtaker for every car of a two-car env: actions (A, 2) in [-1, 1].

    Pure pursuit of the raceline at its speed profile (capped at `speed` m/s). When the other
    car is less than `engage` m ahead along the raceline, it looks for a lane beside it: a
    car's width plus `car_clearance` m from the other car's side (taken at its lateral
    position or on the raceline, whichever is nearer that side) and `wall_clearance` m from the
    wall, on every room sample (`TrackSet.line_room`) from this car to `window` m past the
    other car. With a lane it pursues the lane's middle at full profile speed, easing into it
    over `ramp_in` m of gap; without one it follows on the raceline, its speed pulled toward
    the other car's to stay a car length + 0.5 m behind. A side once taken (half a car width
    off the other car's line, or beside it) is kept; `ramp_out` m after clearing the other car
    by a car length + 0.3 m it is back on the raceline.
    It reads the true states (both poses, speeds, arc lengths): a privileged expert, the
    evaluator's measure of what passing a track allows, not a driver for the car.
    """
    ts = params.tracks
    tid = state.track_id
    length = ts.length[tid]
    room = ts.line_room[tid]  # (N, 2) m [left, right]
    n = room.shape[0]
    v_line = jnp.minimum(profile_speed(state, ts, lookahead), speed)
    if state.s.shape[0] < 2:  # alone: the raceline driver
        return pure_pursuit(state, params, lookahead, v_line)
    veh = state.vehicle
    s_o, lat_o = state.s[::-1], state.lat[::-1]
    gap = s_o - state.s
    gap = gap - length * jnp.round(gap / length)  # m, the other car ahead (+) along the line
    near = veh.length + 0.3
    half = 0.5 * veh.width
    # lane centre bounds (m from the raceline, on each side): beyond the other car, off the wall
    lo = jnp.stack([jnp.maximum(lat_o, 0.0), -jnp.minimum(lat_o, 0.0)], -1) + (
        half[::-1] + half + car_clearance)[:, None]  # (A, 2) [left, right]
    wall = (half + wall_clearance)[:, None, None]
    back = jnp.minimum(jnp.maximum(gap, 0.0), engage) + veh.length
    ks = s_o[:, None] + (-back[:, None] + (window + back[:, None]) * jnp.linspace(0.0, 1.0, 17))
    j = _point_index(ks, length, n)
    slack = (room[j] - wall - lo[:, None, :]).min(1)  # (A, 2) m, the lane's narrowest spare
    jt = _point_index(state.s + lookahead, length, n)
    hi_t = room[jt] - wall[:, 0]  # (A, 2) at the pursued point
    mid = jnp.minimum(0.5 * (lo + jnp.maximum(hi_t, lo)), hi_t) * jnp.array([1.0, -1.0])
    beside = jnp.abs(gap) < near
    merging = (gap <= -near) & (gap > -near - ramp_out)
    kept = beside | merging | (jnp.abs(state.lat - lat_o) > half)
    left = jnp.where(kept, state.lat > lat_o, slack[:, 0] >= slack[:, 1])
    engaged = (gap > 0.0) & (gap < engage)
    passing = beside | merging | (engaged & (jnp.where(left, slack[:, 0], slack[:, 1]) >= 0.0))
    share = jnp.where(engaged & ~beside, jnp.clip((engage - gap) / ramp_in, 0.0, 1.0),
                      jnp.where(merging, jnp.clip((gap + near + ramp_out) / ramp_out, 0.0, 1.0),
                                1.0))
    off = jnp.where(passing, share * jnp.where(left, mid[:, 0], mid[:, 1]), 0.0)
    v_follow = jnp.clip(state.cars.x[::-1, dynamics.IV] + 1.5 * (gap - veh.length - 0.5),
                        0.0, v_line)
    v = jnp.where(engaged & ~passing, v_follow, v_line)
    return pure_pursuit(state, params, lookahead, v, off)


def follow_the_gap(obs, params: EnvParams, speed_max=2.0, speed_min=0.5, bubble=0.5,
                   smooth=5, min_gap=1.5):
    """Follow-the-gap on the observation's 108 LiDAR beams: actions (..., 2) in [-1, 1].

    obs: (..., 162) raw observations (scan slots are range / 30). The nearest return is
    surrounded by a "bubble" (m, radius) of zeroed beams; the beam at the middle of the widest
    run of beams longer than `min_gap` (m) -- or, if there is none, the longest smoothed beam --
    is steered at; speed (m/s) falls from speed_max to speed_min as the free range ahead shrinks.
    """
    r = obs[..., OL.SCAN[0]:OL.SCAN[1]] * OL.RANGE_CLIP  # (..., 108) m
    nb = r.shape[-1]
    ang = (jnp.arange(nb) * OL.BEAM_STRIDE - (OL.NUM_BEAMS_FULL - 1) / 2) * (
        OL.FOV / (OL.NUM_BEAMS_FULL - 1))
    # moving-average smoothing (edge-padded)
    k = max(int(smooth), 1)
    pad = jnp.concatenate([jnp.repeat(r[..., :1], k // 2, -1), r,
                           jnp.repeat(r[..., -1:], k - 1 - k // 2, -1)], -1)
    rs = sum(pad[..., i:i + nb] for i in range(k)) / k
    i_min = jnp.argmin(r, axis=-1)
    r_min = jnp.take_along_axis(r, i_min[..., None], -1)
    half = jnp.arctan2(bubble, jnp.maximum(r_min, 1e-3))  # (..., 1) rad
    in_bubble = jnp.abs(ang - jnp.take(ang, i_min)[..., None]) <= half
    rs = jnp.where(in_bubble, 0.0, rs)
    free = rs > min_gap
    # length of the run of free beams ending at each index (forward and backward scans)
    def run(carry, f):
        carry = jnp.where(f, carry + 1, 0)
        return carry, carry
    freeT = jnp.moveaxis(free, -1, 0)
    zeros = jnp.zeros(freeT.shape[1:], jnp.int32)
    _, fwd = jax.lax.scan(run, zeros, freeT)
    _, bwd = jax.lax.scan(run, zeros, freeT[::-1])
    width = jnp.moveaxis(fwd + bwd[::-1] - 1, 0, -1)  # run length through each free beam
    centre_score = width * 1000 + jnp.moveaxis(jnp.minimum(fwd, bwd[::-1]), 0, -1)
    any_free = free.any(-1)
    best = jnp.where(any_free, jnp.argmax(jnp.where(free, centre_score, -1), -1),
                     jnp.argmax(rs, -1))
    target_ang = jnp.take(ang, best)
    steer_a = jnp.clip(target_ang / params.steer_max, -1.0, 1.0)
    ahead = r[..., nb // 2 - 2: nb // 2 + 3].min(-1)
    v = speed_min + (speed_max - speed_min) * jnp.clip(ahead / 5.0, 0.0, 1.0) * (
        1.0 - 0.5 * jnp.abs(steer_a))
    return jnp.stack([steer_a, speed_to_action(v, params)], -1)


@dataclasses.dataclass(frozen=True)
class ScriptedDriver:
    """A scripted driver by name: pure pursuit of the raceline at `speed` (m/s) with `lookahead`
    (m) and a lateral `offset` (m, left +), follow-the-gap up to `speed`, or the passer (`passer`)
    at the raceline's profile capped at `speed`."""

    kind: str
    speed: float = 1.5
    lookahead: float = 0.6
    offset: float = 0.0

    def __post_init__(self):
        if self.kind not in SCRIPTED_KINDS:
            raise ValueError(f"unknown driver {self.kind!r}; choose from {SCRIPTED_KINDS}")
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"driver speed must be a positive number (m/s), got {self.speed}")
        if not (math.isfinite(self.lookahead) and self.lookahead > 0):
            raise ValueError(f"lookahead must be > 0 m, got {self.lookahead}")
        if not math.isfinite(self.offset):
            raise ValueError(f"offset must be finite (m), got {self.offset}")

    @property
    def label(self) -> str:
        return f"{self.kind}:{self.speed:g}"


def parse_driver(spec: str) -> ScriptedDriver:
    """"pure_pursuit[:SPEED[:OFFSET]]", "follow_the_gap[:SPEED]" or "passer[:SPEED]" (m/s, m)
    -> ScriptedDriver."""
    kind, *rest = str(spec).strip().split(":")
    if kind not in SCRIPTED_KINDS or len(rest) > (2 if kind == "pure_pursuit" else 1):
        raise ValueError(f"bad driver {spec!r}: use 'pure_pursuit:SPEED[:OFFSET]', "
                         "'follow_the_gap:SPEED' or 'passer:SPEED' (SPEED in m/s, OFFSET in m)")
    try:
        nums = [float(x) for x in rest]
    except ValueError:
        raise ValueError(f"bad number in driver {spec!r} (e.g. 'pure_pursuit:1.5')") from None
    speed = nums[0] if nums else 1.5
    offset = nums[1] if len(nums) > 1 else 0.0
    return ScriptedDriver(kind, speed, offset=offset)


def scripted_actions(driver: ScriptedDriver, state: EnvState, obs, params: EnvParams, speed=None):
    """Actions (A, 2) of `driver` for every car of one env (obs: (A, 162), the cars' last
    observations). `speed` (scalar or (A,), m/s) overrides driver.speed, e.g. from a param leaf."""
    v = driver.speed if speed is None else speed
    if driver.kind == "pure_pursuit":
        return pure_pursuit(state, params, driver.lookahead, v, driver.offset)
    if driver.kind == "passer":
        return passer(state, params, driver.lookahead, v)
    return follow_the_gap(obs, params, speed_max=v, speed_min=jnp.minimum(0.5, v))
