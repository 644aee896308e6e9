"""Single-track (ST) and kinematic (KS) vehicle dynamics with f1tenth_gym parity, in pure JAX.

State vector ``x`` (..., 7), f1tenth_gym order (SI units):
    0 x (m), 1 y (m), 2 steering angle δ (rad), 3 speed v (m/s), 4 yaw ψ (rad, CCW from +x,
    kept in [-π, π) here; f1tenth uses [0, 2π), see ``to_f1tenth_state``), 5 yaw rate ψ̇ (rad/s),
    6 slip angle β (rad).
Input to the models ``u`` (..., 2) = [steering velocity (rad/s), acceleration (m/s²)], constrained
inside every derivative call as in f1tenth_gym. An action is [desired steering angle (rad),
desired speed (m/s)], turned into ``u`` by f1tenth's controllers after the steering delay.

Models: "st" is f1tenth main's single-track model; "st_signed" switches to the kinematic
equations for v < 0.5 m/s (signed, as f1tenth's dev-dynamics branch), so reversing is always
kinematic; "ks" is the kinematic bicycle. Faithful f1tenth quirks worth knowing: (1) "st" is
unstable in reverse above 0.5 m/s (the ψ̇/v damping terms change sign; yaw rate overflows within
about a second); (2) with the default params, braking harder than about 1.6 m/s² makes the
load-transferred linear tyres oversteer, so hard braking at speed with steering spins the car
(β is unbounded, it is not wrapped).

Every function broadcasts over leading batch axes of the state and of the ``VehicleParams``
leaves, and is jittable and vmappable (over cars and over params). ``integrator`` and ``model``
are static strings; ``substeps`` is a static int.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxrace.geometry import PI, _xp, wrap_angle, wrap_angle_2pi
from jaxrace.sim.params import VehicleParams

G = 9.81  # gravity (m/s^2), as in f1tenth_gym
ST_SWITCH_SPEED = 0.5  # |v| below this the ST model uses the kinematic equations (m/s)
STEER_TOL = 1e-4  # bang-bang steering dead band (rad)
DEFAULT_DELAY_STEPS = 2  # f1tenth_gym's steering delay (physics steps)
DEFAULT_BUFFER_SIZE = 8  # static size of the delay buffer = the largest supported delay

MODELS = ("st", "st_signed", "ks")
IX, IY, ISTEER, IV, IYAW, IYAW_RATE, ISLIP = range(7)
STATE_NAMES = ("x", "y", "steer", "v", "yaw", "yaw_rate", "slip")


@struct.dataclass
class CarState:
    """Per-car physics state; every field is a pytree leaf with shared leading batch axes.

    x: (..., 7) [x, y, δ, v, ψ, ψ̇, β] (see module docstring).
    steer_buffer: (..., D) past steering commands (rad); [..., k] was issued k+1 steps ago.
    delay_steps: (...,) int32 steering delay in physics steps, 0..D (f1tenth: 2). Being a leaf,
        it can differ per env without recompiling.
    """

    x: jax.Array
    steer_buffer: jax.Array
    delay_steps: jax.Array

    @property
    def pose(self) -> jax.Array:
        """(..., 3) [x, y, ψ]."""
        return jnp.stack([self.x[..., IX], self.x[..., IY], self.x[..., IYAW]], axis=-1)

    @property
    def body_velocity(self) -> jax.Array:
        """(..., 3) [vx, vy, ψ̇] in the car's own frame (m/s, m/s, rad/s), as an Odometry twist."""
        v, beta = self.x[..., IV], self.x[..., ISLIP]
        return jnp.stack([v * jnp.cos(beta), v * jnp.sin(beta), self.x[..., IYAW_RATE]], axis=-1)


def reset_state(pose, delay_steps=DEFAULT_DELAY_STEPS, buffer_size: int = DEFAULT_BUFFER_SIZE,
                dtype=None) -> CarState:
    """CarState at ``pose`` (..., 3) [x, y, ψ] with zero steer/speed/yaw rate/slip and an empty
    (all-zero) delay buffer. ``delay_steps``: int or int array broadcastable to the batch shape."""
    pose = jnp.asarray(pose, dtype=dtype)
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(jnp.result_type(float))
    if isinstance(delay_steps, int) and not 0 <= delay_steps <= buffer_size:
        raise ValueError(f"delay_steps={delay_steps} outside [0, buffer_size={buffer_size}]")
    batch = pose.shape[:-1]
    z = jnp.zeros(batch, pose.dtype)
    x = jnp.stack([pose[..., 0], pose[..., 1], z, z, wrap_angle(pose[..., 2]), z, z], axis=-1)
    return CarState(
        x=x,
        steer_buffer=jnp.zeros(batch + (buffer_size,), pose.dtype),
        delay_steps=jnp.broadcast_to(jnp.asarray(delay_steps, jnp.int32), batch),
    )


# ----------------------------------------------------------------------------- constraints


def steering_constraint(delta, sv, p: VehicleParams):
    """f1tenth steering-velocity constraint: 0 when δ is at a limit and sv pushes outward,
    else sv clipped to [sv_min, sv_max] (rad/s). δ itself is never clipped."""
    outward = ((delta <= p.s_min) & (sv <= 0)) | ((delta >= p.s_max) & (sv >= 0))
    return jnp.where(outward, 0.0, jnp.clip(sv, p.sv_min, p.sv_max))


def accel_constraint(v, a, p: VehicleParams):
    """f1tenth acceleration constraint (m/s²): a ∈ [-a_max, a_max·v_switch/max(v, v_switch)],
    and 0 when v ≤ v_min with a ≤ 0 or v ≥ v_max with a ≥ 0."""
    pos_limit = p.a_max * p.v_switch / jnp.maximum(v, p.v_switch)
    stop = ((v <= p.v_min) & (a <= 0)) | ((v >= p.v_max) & (a >= 0))
    return jnp.where(stop, 0.0, jnp.clip(a, -p.a_max, pos_limit))


# ----------------------------------------------------------------------------- models


class _Coef(NamedTuple):
    """Parameter combinations reused by every derivative call of a step."""

    inv_l: jax.Array  # 1/l (1/m)
    k_yaw: jax.Array  # μ m / (I l)
    k_slip: jax.Array  # μ / l
    cf_glr: jax.Array  # C_Sf g lr
    cf_h: jax.Array  # C_Sf h
    cr_glf: jax.Array  # C_Sr g lf
    cr_h: jax.Array  # C_Sr h


def _coef(p: VehicleParams) -> _Coef:
    l = p.lf + p.lr
    return _Coef(1.0 / l, p.mu * p.m / (p.I * l), p.mu / l,
                 p.C_Sf * G * p.lr, p.C_Sf * p.h, p.C_Sr * G * p.lf, p.C_Sr * p.h)


def _ks_f(x, sv, a, c: _Coef):
    """Kinematic bicycle derivative for constrained inputs (7-vector, β̇ = 0)."""
    delta, v, yaw = x[..., ISTEER], x[..., IV], x[..., IYAW]
    tan_d = jnp.tan(delta)
    return jnp.stack([
        v * jnp.cos(yaw),
        v * jnp.sin(yaw),
        sv,
        a,
        v * tan_d * c.inv_l,
        (a * tan_d + v * sv * (1.0 + tan_d * tan_d)) * c.inv_l,  # d/dt (v tan δ / l)
        jnp.zeros_like(v),
    ], axis=-1)


def _st_f(x, sv, a, p: VehicleParams, c: _Coef, signed: bool = False):
    """ST derivative for constrained inputs; kinematic for |v| < 0.5 m/s as f1tenth main
    (``signed``: for v < 0.5 m/s, so reversing is always kinematic)."""
    delta, v, yaw = x[..., ISTEER], x[..., IV], x[..., IYAW]
    r, beta = x[..., IYAW_RATE], x[..., ISLIP]
    low = (v < ST_SWITCH_SPEED) if signed else (jnp.abs(v) < ST_SWITCH_SPEED)
    # one set of trig for both branches: heading ψ (kinematic) or ψ + β (dynamic)
    course = yaw + jnp.where(low, 0.0, beta)
    tan_d = jnp.tan(delta)
    # safe speed: the dynamic branch must stay finite where it is not selected (values and grads)
    inv_v = 1.0 / jnp.where(low, 1.0, v)
    ff = c.cf_glr - c.cf_h * a  # C_Sf (g lr - a h)
    fr = c.cr_glf + c.cr_h * a  # C_Sr (g lf + a h)
    yaw_acc_dyn = c.k_yaw * (p.lf * ff * delta + (p.lr * fr - p.lf * ff) * beta
                             - (p.lf * p.lf * ff + p.lr * p.lr * fr) * r * inv_v)
    slip_dot_dyn = (c.k_slip * inv_v * (ff * delta - (fr + ff) * beta)
                    + (c.k_slip * inv_v * inv_v * (fr * p.lr - ff * p.lf) - 1.0) * r)
    yaw_dot = jnp.where(low, v * tan_d * c.inv_l, r)
    yaw_acc = jnp.where(low, (a * tan_d + v * sv * (1.0 + tan_d * tan_d)) * c.inv_l, yaw_acc_dyn)
    slip_dot = jnp.where(low, 0.0, slip_dot_dyn)
    return jnp.stack([v * jnp.cos(course), v * jnp.sin(course), sv, a, yaw_dot, yaw_acc, slip_dot],
                     axis=-1)


def _constrained(x, u_sv, u_a, p):
    return steering_constraint(x[..., ISTEER], u_sv, p), accel_constraint(x[..., IV], u_a, p)


def st_derivative(x, u, p: VehicleParams):
    """dx/dt (..., 7) of f1tenth's single-track model (linear tyres, load transfer) for raw input
    ``u`` (..., 2) = [steering velocity (rad/s), acceleration (m/s²)]; constraints applied here.
    Below |v| < 0.5 m/s it uses the kinematic equations (ẋ = v cos ψ, ψ̇ = v tan δ / l,
    ψ̈ = a tan δ / l + v δ̇ / (l cos² δ)) with β̇ = 0, i.e. β frozen, exactly as f1tenth main."""
    sv, a = _constrained(x, u[..., 0], u[..., 1], p)
    return _st_f(x, sv, a, p, _coef(p))


def ks_derivative(x, u, p: VehicleParams):
    """dx/dt (..., 7) of the kinematic bicycle for raw ``u`` (constraints applied here).
    Yaw rate ψ̇ tracks v tan δ / l through its derivative; β̇ = 0."""
    sv, a = _constrained(x, u[..., 0], u[..., 1], p)
    return _ks_f(x, sv, a, _coef(p))


# ----------------------------------------------------------------------------- controllers


def steer_controller(delta, delta_des, p: VehicleParams):
    """f1tenth bang-bang steering: ±sv_max (rad/s) toward δ_des when |δ_des − δ| > 1e-4 rad,
    else 0."""
    diff = delta_des - delta
    return jnp.where(jnp.abs(diff) > STEER_TOL, jnp.sign(diff) * p.sv_max, 0.0)


def speed_controller(v, v_des, p: VehicleParams):
    """f1tenth P speed control (m/s²) on Δv = v_des − v. Gains: v > 0: 10·a_max/v_max (Δv > 0),
    10·a_max/(−v_min) (Δv ≤ 0); v ≤ 0: 2·a_max/v_max (Δv > 0), 2·a_max/(−v_min) (Δv ≤ 0)."""
    dv = v_des - v
    up = dv > 0
    kp = jnp.where(up, p.a_max / p.v_max, p.a_max / -p.v_min) * jnp.where(v > 0, 10.0, 2.0)
    return kp * dv


# ----------------------------------------------------------------------------- stepping


def _apply_delay(buf, delay_steps, cmd):
    """Push ``cmd`` into the delay line; return (command applied now, new buffer)."""
    full = jnp.concatenate([cmd[..., None], buf], axis=-1)  # [..., k] = command from k steps ago
    size = buf.shape[-1]
    sel = jnp.arange(size + 1) == jnp.clip(delay_steps, 0, size)[..., None]
    return jnp.sum(jnp.where(sel, full, 0.0), axis=-1), full[..., :-1]


def _check(integrator, model):
    if integrator not in ("rk4", "euler"):
        raise ValueError(f"integrator must be 'rk4' or 'euler', got {integrator!r}")
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")


def step(state: CarState, action, p: VehicleParams, dt=0.01, integrator: str = "rk4",
         model: str = "st") -> CarState:
    """One physics step of ``dt`` s: delay the steering command, run the controllers, integrate
    with the input held over the step (RK4 or explicit Euler), wrap ψ to [-π, π).
    ``action`` (..., 2) = [desired steering angle (rad), desired speed (m/s)].
    ``model``: "st" (f1tenth main: kinematic for |v| < 0.5), "ks" (kinematic bicycle) or
    "st_signed" (kinematic for v < 0.5, i.e. always when reversing, where f1tenth's ST
    equations are unstable: yaw rate grows ~e^(113 t/|v|) and overflows within a second)."""
    _check(integrator, model)
    x = state.x
    action = jnp.asarray(action, x.dtype)
    steer_cmd, buf = _apply_delay(state.steer_buffer, state.delay_steps, action[..., 0])
    u_sv = steer_controller(x[..., ISTEER], steer_cmd, p)
    u_a = speed_controller(x[..., IV], action[..., 1], p)
    c = _coef(p)

    if model in ("st", "st_signed"):
        signed = model == "st_signed"

        def f(xs):
            sv, a = _constrained(xs, u_sv, u_a, p)
            return _st_f(xs, sv, a, p, c, signed)
    else:
        def f(xs):
            sv, a = _constrained(xs, u_sv, u_a, p)
            return _ks_f(xs, sv, a, c)

    if integrator == "rk4":
        k1 = f(x)
        k2 = f(x + (0.5 * dt) * k1)
        k3 = f(x + (0.5 * dt) * k2)
        k4 = f(x + dt * k3)
        x_new = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    else:
        x_new = x + dt * f(x)
    yaw = x_new[..., IYAW]
    # in-range yaw passes through untouched: wrapping every step would round it to ulp(π)
    yaw = jnp.where((yaw >= -PI) & (yaw < PI), yaw, wrap_angle(yaw))
    x_new = x_new.at[..., IYAW].set(yaw)
    return state.replace(x=x_new, steer_buffer=buf)


def multi_step(state: CarState, action, p: VehicleParams, dt=0.01, substeps: int = 1,
               integrator: str = "rk4", model: str = "st") -> CarState:
    """Apply ``step`` ``substeps`` times with the same action (control period = substeps·dt s)."""
    _check(integrator, model)
    if substeps == 1:
        return step(state, action, p, dt, integrator, model)
    return jax.lax.fori_loop(
        0, substeps, lambda _, s: step(s, action, p, dt, integrator, model), state)


def rollout(state: CarState, actions, p: VehicleParams, dt=0.01, substeps: int = 1,
            integrator: str = "rk4", model: str = "st") -> jax.Array:
    """States over a time-major action sequence ``actions`` (T, ..., 2), one control period each;
    returns (T+1, ..., 7), row 0 the initial state (yaw in [-π, π))."""

    def body(s, a):
        s = multi_step(s, a, p, dt, substeps, integrator, model)
        return s, s.x

    _, xs = jax.lax.scan(body, state, jnp.asarray(actions, state.x.dtype))
    return jnp.concatenate([state.x[None], xs], axis=0)


def to_f1tenth_yaw(yaw):
    """Yaw (rad) -> f1tenth_gym's [0, 2π) convention (numpy or JAX)."""
    return wrap_angle_2pi(yaw)


def to_f1tenth_state(x):
    """State array (..., 7) with yaw mapped to f1tenth_gym's [0, 2π) (numpy or JAX)."""
    xp = _xp(None, x)
    return xp.concatenate([x[..., :IYAW], to_f1tenth_yaw(x[..., IYAW:IYAW + 1]), x[..., IYAW + 1:]],
                          axis=-1)
