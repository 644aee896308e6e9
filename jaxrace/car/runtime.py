"""Run an exported jaxrace policy on the car: numpy and the standard library only (no JAX).

    policy = Policy.load("policy.npz")                  # written by scripts/export_policy.py
    builder = ObservationBuilder.from_policy(policy)     # or .from_raceline_csv(path)
    driver = Driver(policy, builder)
    steer, speed = driver.step(ranges, ego_pose, ego_vel, opp_pose, opp_vel)   # rad, m/s

`ObservationBuilder.build` turns what the car measures into the (162,) observation of
`jaxrace.obs_layout` by calling the *same* `jaxrace.observation.build_observation` and
`project` the JAX env uses, here with a numpy namespace, so the layout is written once.
`Policy.act` maps an observation to a clipped (steer, speed) command; `Driver` ties both
together and remembers the previous command (an observation input).

Units: m, rad, s; poses are [x, y, yaw] in the map frame; velocities [vx, vy, yaw rate] in the
car's body frame (m/s, m/s, rad/s), as nav_msgs/Odometry's twist gives them.

The file format (``FORMAT_NAME`` v``FORMAT_VERSION``, written by `jaxrace.export`) is an
``.npz`` archive: ``meta`` (a JSON string) plus plain float32 arrays (see `jaxrace.export`).
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from typing import Any

import numpy as np

from jaxrace.curves import resample_closed
from jaxrace.observation import layout as OL
from jaxrace.observation.builder import build_observation, project

__all__ = [
    "FAST_NP",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "Driver",
    "ObservationBuilder",
    "Policy",
    "PolicyFormatError",
    "scan_angles_ok",
]

FORMAT_NAME = "jaxrace-policy"
FORMAT_VERSION = 1
ACTIVATIONS = ("relu", "tanh", "elu", "silu")
ACTION_DISTS = ("gaussian", "tanh")
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # as jaxrace.networks


class PolicyFormatError(ValueError):
    """An exported policy file that is not a jaxrace policy, is corrupt or is incompatible."""


# --------------------------------------------------------------------------- numpy namespace


class _FastNumpy:
    """numpy, with faster `stack`, `clip` and `take_along_axis` for the tiny arrays of one car.

    `build_observation` / `project` call these many times on 0-d to (K, 2) arrays, where
    numpy's Python-level implementations cost 5-10 us each. The replacements give the same
    values and dtypes (checked in tests/test_car_module.py); anything else is numpy itself.
    """

    def __getattr__(self, name):
        return getattr(np, name)

    @staticmethod
    def stack(arrays, axis=0):
        try:  # numpy arrays / scalars of one shape (Python numbers have no .shape)
            shape = arrays[0].shape
            same = all(a.shape == shape for a in arrays)
        except AttributeError:
            same = False
        if same:
            if not shape or axis == 0:
                return np.array(arrays)
            if len(shape) == 1 and axis in (-1, 1):
                return np.array(arrays).T
        return np.stack(arrays, axis)

    @staticmethod
    def clip(a, lo, hi):
        return np.minimum(np.maximum(a, lo), hi)

    @staticmethod
    def take_along_axis(arr, ind, axis):
        if axis in (-1, arr.ndim - 1):
            if arr.ndim == 1:
                return arr[ind]
            if arr.ndim == 2 and ind.shape == (arr.shape[0], 1):
                return arr[np.arange(arr.shape[0])[:, None], ind]
        return np.take_along_axis(arr, ind, axis)


for _n in ("asarray", "arange", "where", "maximum", "minimum", "sqrt", "floor", "int32", "cos",
           "sin", "arctan2", "isfinite", "concatenate", "reshape", "argmin", "broadcast_to"):
    setattr(_FastNumpy, _n, staticmethod(getattr(np, _n)))
FAST_NP = _FastNumpy()


# --------------------------------------------------------------------------- helpers


def _finite_or_raise(x: np.ndarray, what: str) -> None:
    if not np.isfinite(x).all():
        bad = np.flatnonzero(~np.isfinite(np.ravel(x)))
        raise ValueError(f"{what} contains non-finite values at {bad[:10].tolist()}: "
                         f"{np.ravel(x)[bad[:10]].tolist()}")


def _slot_of(i: int) -> str:
    for name, (a, b) in OL.SLOTS.items():
        if a <= i < b:
            return name
    return "?"


def scan_angles_ok(angle_min: float, angle_increment: float, tol: float = 0.01) -> bool:
    """Whether a 1080-beam scan with these angles (rad) matches the layout within `tol` rad.

    The layout's beam k points at -FOV/2 + k FOV/1079 (FOV = 4.7 rad, f1tenth_gym); the first
    and the last beam may be off by at most `tol` (a Hokuyo UST-10LX's 1081-beam scan cut to its
    first 1080 beams is off by 6 mrad).
    """
    n = OL.NUM_BEAMS_FULL
    first = -OL.FOV / 2
    last = OL.FOV / 2
    a_last = angle_min + (n - 1) * angle_increment
    return bool(abs(angle_min - first) <= tol and abs(a_last - last) <= tol)


# --------------------------------------------------------------------------- the policy


def _act_fn(name: str):
    if name == "relu":
        return lambda x: np.maximum(x, 0.0, out=x)
    if name == "tanh":
        return lambda x: np.tanh(x, out=x)
    if name == "elu":
        return lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))).astype(x.dtype)
    if name == "silu":  # x sigmoid(x), overflow-free
        return lambda x: (x * (0.5 + 0.5 * np.tanh(0.5 * x))).astype(x.dtype)
    raise PolicyFormatError(f"unknown activation {name!r}; expected one of {ACTIVATIONS}")


class Policy:
    """The actor of an exported policy: observation (162,) -> command (steer rad, speed m/s).

    Forward pass (float32, as the trainer): z = clip((obs - mean) / sqrt(var + eps), -c, c)
    (if the run normalised observations), h = act(z W_0 + b_0) ... , u = h W_out + b_out, and
    the deterministic action a = tanh(u) in [-1, 1] (both action distributions); then
    steer = a0 steer_max, speed = speed_min + (a1 + 1) / 2 (speed_max - speed_min), clipped.
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]):
        self.meta = meta
        _check_meta(meta)
        self.activation = meta["activation"]
        self.action_dist = meta["action_dist"]
        self._act = _act_fn(self.activation)
        names = list(meta["layers"])
        self.layers: list[tuple[np.ndarray, np.ndarray]] = []
        width = OL.OBS_SIZE
        for name in names:
            try:
                w = np.ascontiguousarray(arrays[f"{name}.kernel"], dtype=np.float32)
                b = np.ascontiguousarray(arrays[f"{name}.bias"], dtype=np.float32)
            except KeyError as e:
                raise PolicyFormatError(f"policy file lacks array {e.args[0]!r}") from None
            if w.ndim != 2 or w.shape[0] != width or b.shape != (w.shape[1],):
                raise PolicyFormatError(f"layer {name}: kernel {w.shape} / bias {b.shape} do not "
                                        f"chain from width {width}")
            _finite_or_raise(w, f"layer {name} kernel")
            _finite_or_raise(b, f"layer {name} bias")
            self.layers.append((w, b))
            width = w.shape[1]
        if width != 2:
            raise PolicyFormatError(f"the last layer has {width} outputs, expected 2")
        norm = meta["obs_norm"]
        self.norm_enabled = bool(norm["enabled"])
        self.norm_eps = float(norm["eps"])
        self.norm_clip = float(norm["clip"])
        mean = np.asarray(arrays.get("obs_mean"), dtype=np.float32)
        var = np.asarray(arrays.get("obs_var"), dtype=np.float32)
        if mean.shape != (OL.OBS_SIZE,) or var.shape != (OL.OBS_SIZE,):
            raise PolicyFormatError(f"obs_mean / obs_var must be ({OL.OBS_SIZE},), got "
                                    f"{mean.shape} / {var.shape}")
        _finite_or_raise(mean, "obs_mean")
        if not (np.isfinite(var).all() and (var >= 0).all()):
            raise PolicyFormatError("obs_var must be finite and >= 0")
        self.obs_mean = mean
        self.obs_var = var
        self.obs_std = np.sqrt(var + np.float32(self.norm_eps))  # float32, as the trainer
        ls = np.asarray(arrays.get("log_std", np.zeros(2)), dtype=np.float32)
        if ls.shape != (2,):
            raise PolicyFormatError(f"log_std must be (2,), got {ls.shape}")
        self.log_std = ls
        self.std = np.exp(np.clip(ls, LOG_STD_MIN, LOG_STD_MAX)).astype(np.float32)
        a = meta["action"]
        self.steer_max = float(a["steer_max"])
        self.speed_min = float(a["speed_min"])
        self.speed_max = float(a["speed_max"])
        if not (self.steer_max > 0 and self.speed_max > self.speed_min):
            raise PolicyFormatError(f"bad action scaling {a}")
        rl = meta.get("raceline") or {}
        xy = arrays.get("raceline_xy")
        self.raceline_xy = None if xy is None else np.asarray(xy, dtype=np.float32)
        self.raceline_length = rl.get("length")
        self.track = rl.get("track")
        # preallocated buffers of the single-observation path
        self._z = np.empty(OL.OBS_SIZE, np.float32)
        self._h = [np.empty(w.shape[1], np.float32) for w, _ in self.layers]

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | os.PathLike) -> Policy:
        """Load an exported ``.npz`` policy; PolicyFormatError for a wrong or newer format."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no policy file at {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, ValueError, OSError) as e:
            raise PolicyFormatError(f"{path} is not a jaxrace policy (.npz) file: {e}") from None
        if "meta" not in arrays:
            raise PolicyFormatError(f"{path} is not a jaxrace policy file (no 'meta' entry)")
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except json.JSONDecodeError as e:
            raise PolicyFormatError(f"{path}: corrupt metadata: {e}") from None
        try:
            return cls(arrays, meta)
        except PolicyFormatError as e:
            raise PolicyFormatError(f"{path}: {e}") from None

    # ------------------------------------------------------------------ acting
    def act_normalized(self, obs, rng: np.random.Generator | None = None) -> np.ndarray:
        """Action(s) in [-1, 1], shape (..., 2), for raw observation(s) (..., 162).

        rng=None: the deterministic (mean) action tanh(u). With a numpy Generator, a sample of
        the policy's distribution: "gaussian" clip(tanh(u) + std n, -1, 1) (the env's clip),
        "tanh" tanh(u + std n), n ~ N(0, 1). NaN/inf anywhere in obs raises ValueError.
        """
        x = np.asarray(obs)
        if x.shape[-1:] != (OL.OBS_SIZE,):
            raise ValueError(f"obs must have shape (..., {OL.OBS_SIZE}), got {x.shape}")
        if x.ndim == 1:
            if not math.isfinite(float(np.add.reduce(x, dtype=np.float64))):
                self._raise_nonfinite(x)
            u = self._forward1(x)
        else:
            if not np.isfinite(x).all():
                self._raise_nonfinite(x)
            u = self._forward(x)
        if rng is None:
            a = np.tanh(u)
        else:
            if not isinstance(rng, np.random.Generator):
                raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng)}")
            n = rng.standard_normal(u.shape).astype(np.float32)
            if self.action_dist == "gaussian":
                a = np.clip(np.tanh(u) + self.std * n, -1.0, 1.0)
            else:
                a = np.tanh(u + self.std * n)
        if not np.isfinite(a).all():
            raise ValueError("the policy produced a non-finite action (corrupt weights?)")
        return a

    def act(self, obs, rng: np.random.Generator | None = None) -> tuple[float, float]:
        """(steering angle rad, speed m/s) for one observation (162,), clipped to the limits."""
        x = np.asarray(obs)
        if x.ndim != 1:
            raise ValueError(f"act takes one observation ({OL.OBS_SIZE},); got {x.shape} (use "
                             "act_normalized + command for batches)")
        a = self.act_normalized(x, rng)
        return self._command1(float(a[0]), float(a[1]))

    def command(self, a) -> np.ndarray:
        """Normalised action(s) (..., 2) -> [steer rad, speed m/s] (..., 2), as RaceEnv.map_action
        (out-of-range values clipped to [-1, 1]; NaN raises ValueError)."""
        a = np.asarray(a, dtype=np.float64)
        if a.shape[-1:] != (2,):
            raise ValueError(f"actions must have shape (..., 2), got {a.shape}")
        _finite_or_raise(a, "action")
        a = np.clip(a, -1.0, 1.0)
        steer = a[..., 0] * self.steer_max
        speed = self.speed_min + 0.5 * (a[..., 1] + 1.0) * (self.speed_max - self.speed_min)
        return np.stack([steer, speed], -1)

    def _command1(self, a0: float, a1: float) -> tuple[float, float]:
        a0 = min(max(a0, -1.0), 1.0)
        a1 = min(max(a1, -1.0), 1.0)
        steer = min(max(a0 * self.steer_max, -self.steer_max), self.steer_max)
        speed = self.speed_min + 0.5 * (a1 + 1.0) * (self.speed_max - self.speed_min)
        return steer, min(max(speed, self.speed_min), self.speed_max)

    def _raise_nonfinite(self, x):
        bad = np.argwhere(~np.isfinite(x))
        idx = sorted({int(b[-1]) for b in bad})
        slots = sorted({_slot_of(i) for i in idx})
        raise ValueError(f"observation has NaN/inf at index {idx[:10]} (slots {slots}); refusing "
                         "to act on it")

    def _normalize(self, x):
        if not self.norm_enabled:
            return x.astype(np.float32)
        z = (x.astype(np.float32) - self.obs_mean) / self.obs_std
        return np.clip(z, -self.norm_clip, self.norm_clip)

    def _forward(self, x) -> np.ndarray:
        h = self._normalize(x)
        for k, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if k < len(self.layers) - 1:
                h = self._act(h)
        return h

    def _forward1(self, x) -> np.ndarray:
        z = self._z
        if x.dtype != np.float32:
            x = x.astype(np.float32)
        if self.norm_enabled:
            np.subtract(x, self.obs_mean, out=z)
            np.divide(z, self.obs_std, out=z)
            np.minimum(np.maximum(z, -self.norm_clip, out=z), self.norm_clip, out=z)
        else:
            z[...] = x
        h = z
        last = len(self.layers) - 1
        for k, (w, b) in enumerate(self.layers):
            out = self._h[k]
            np.dot(h, w, out=out)
            np.add(out, b, out=out)
            if k < last:
                r = self._act(out)
                if r is not out:
                    out[...] = r
            h = out
        return h.copy()


def _check_meta(meta: dict) -> None:
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise PolicyFormatError(f"not a {FORMAT_NAME} file (format = "
                                f"{meta.get('format') if isinstance(meta, dict) else meta!r})")
    v = meta.get("format_version")
    if not isinstance(v, int):
        raise PolicyFormatError(f"format_version must be an integer, got {v!r}")
    if v > FORMAT_VERSION:
        raise PolicyFormatError(f"format_version {v} is newer than this jaxrace reads "
                                f"({FORMAT_VERSION}): update jaxrace on the car")
    if v != FORMAT_VERSION:
        raise PolicyFormatError(f"format_version {v} is not supported (this jaxrace reads "
                                f"{FORMAT_VERSION}): re-export the policy")
    lay = meta.get("obs_layout")
    if not isinstance(lay, dict):
        raise PolicyFormatError("missing obs_layout")
    if lay.get("obs_version") != OL.OBS_VERSION:
        raise PolicyFormatError(f"the policy was trained on observation layout version "
                                f"{lay.get('obs_version')}, this jaxrace builds version "
                                f"{OL.OBS_VERSION}: its inputs would not match")
    want = OL.layout_dict()
    diff = {k: (lay.get(k), want[k]) for k in want if lay.get(k) != want[k]}
    if diff:
        raise PolicyFormatError(f"observation layout parameters differ (file, here): {diff}")
    for k in ("activation", "action_dist", "layers", "obs_norm", "action"):
        if k not in meta:
            raise PolicyFormatError(f"metadata lacks {k!r}")
    if meta["activation"] not in ACTIVATIONS:
        raise PolicyFormatError(f"unknown activation {meta['activation']!r}")
    if meta["action_dist"] not in ACTION_DISTS:
        raise PolicyFormatError(f"unknown action_dist {meta['action_dist']!r}")


# --------------------------------------------------------------------------- observations


class ObservationBuilder:
    """The JAX env's (162,) observation from what the car measures (numpy only).

    Raceline: `line_xy` (N, 2) m, evenly spaced by length / N, closed; `length` m. Use the
    exported line (`from_policy`, exactly the env's float32 points) or a raceline CSV
    (`from_raceline_csv`, resampled like the env).

    Projection (s, lateral error) of each car: a search over `window` points either side of its
    last index (the env's window, 24), falling back to all N points on the first call, after
    `reset`, when a car reappears, or when the best point lies on the window's edge.

    Race gap (opponent's lead along the raceline, m, slot 161): on the first call with an
    opponent it is the wrapped arc-length difference s_opp - s_ego in [-L/2, L/2); after that it
    is unwrapped over time like the env's race_pos: gap += w(ds_opp) - w(ds_ego), w wrapping each
    car's arc-length change to [-L/2, L/2) (so a car crossing the start line or one lapping
    the other is counted right; cars must move less than L/2 between calls). It restarts when
    the opponent is lost (opp_pose None) or on `reset(race_gap=...)`.

    dtype float32 (default) mirrors the env's arithmetic; the result is always float32.
    """

    def __init__(self, line_xy, length: float, *, window: int = 24,
                 angle_min: float | None = None, angle_increment: float | None = None,
                 angle_tol: float = 0.01, dtype=np.float32, xp=None):
        line = np.asarray(line_xy)
        if line.ndim != 2 or line.shape[1] != 2 or line.shape[0] < 8:
            raise ValueError(f"line_xy must be (N >= 8, 2), got {line.shape}")
        _finite_or_raise(line, "line_xy")
        if not (math.isfinite(length) and length > 0):
            raise ValueError(f"length must be a positive number (m), got {length}")
        if not isinstance(window, int) or window < 1 or 2 * window + 1 > line.shape[0]:
            raise ValueError(f"window must be an int in [1, (N-1)/2], got {window}")
        self.dtype = np.dtype(dtype)
        self.line_xy = line.astype(self.dtype)
        self.length = self.dtype.type(length)
        self.num_points = line.shape[0]
        self.window = window
        self.angle_tol = float(angle_tol)
        self.xp = FAST_NP if xp is None else xp
        self._checked_angles: tuple[float, float] | None = None
        if angle_min is not None or angle_increment is not None:
            self.check_scan_angles(angle_min, angle_increment)
        f = self.dtype
        self._buf = np.zeros(14, f)
        b = self._buf
        self._views = (b[0:3], b[3:6], b[6:8], b[8:11], b[11:14])
        self._pt = np.zeros(2, f)
        w = window
        self._line_ext = np.concatenate([self.line_xy[-w:], self.line_xy, self.line_xy[:w]])
        self._lx = list(self.line_xy[:, 0])  # numpy scalars: fast to index from Python
        self._ly = list(self.line_xy[:, 1])
        self._ds = float(self.length / self.num_points)  # as observation.project: f(L) / N
        self._length_f = float(self.length)
        self._tiny = f.type(1e-12)
        self._one = f.type(1.0)
        self._zero = f.type(0.0)
        self.reset()

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_policy(cls, policy: Policy, **kw) -> ObservationBuilder:
        """The builder on the raceline stored in an exported policy (the env's exact points)."""
        if policy.raceline_xy is None or policy.raceline_length is None:
            raise ValueError("this policy file has no raceline; use from_raceline_csv")
        return cls(policy.raceline_xy, float(policy.raceline_length), **kw)

    @classmethod
    def from_raceline_csv(cls, path, num_points: int = 1024, **kw) -> ObservationBuilder:
        """The builder on a TUM raceline CSV (`s; x; y; psi; kappa; vx; ax`), resampled to
        num_points evenly in arc length like `jaxrace.track.load_track` (1024 by default)."""
        from jaxrace.tracks.formats import read_raceline_csv

        race = read_raceline_csv(path)
        pts, length = resample_closed(race[:, 1:3], num_points)
        return cls(pts.astype(np.float32), float(np.float32(length)), **kw)

    # ------------------------------------------------------------------ state
    def reset(self, race_gap: float | None = None) -> None:
        """Forget the projection indices and the race gap (new episode / relocalisation).

        race_gap: m, seeds the unwrapped gap instead of the wrapped difference (e.g. the known
        grid offset when the cars start more than L/2 apart)."""
        self._idx = [None, None]  # last raceline index of ego, opponent
        self._s_prev = [None, None]
        self._gap = None if race_gap is None else float(race_gap)
        self._gap_seeded = race_gap is not None
        self.s_ego = self.lat_ego = self.s_opp = self.lat_opp = float("nan")
        self.race_gap = 0.0

    def check_scan_angles(self, angle_min, angle_increment) -> None:
        """ValueError unless the scan's angles (rad) match the layout (see scan_angles_ok)."""
        if angle_min is None or angle_increment is None:
            raise ValueError("give both angle_min and angle_increment (rad)")
        am, ai = float(angle_min), float(angle_increment)
        if self._checked_angles == (am, ai):
            return
        if not scan_angles_ok(am, ai, self.angle_tol):
            n = OL.NUM_BEAMS_FULL
            raise ValueError(
                f"scan angles do not match the observation layout: angle_min {am:.5f}, "
                f"angle_increment {ai:.7f} (beams {am:.4f}..{am + (n - 1) * ai:.4f} rad); "
                f"expected {n} beams over [{-OL.FOV / 2:.4f}, {OL.FOV / 2:.4f}] rad (+- "
                f"{self.angle_tol} rad)")
        self._checked_angles = (am, ai)

    # ------------------------------------------------------------------ projection
    def project(self, x, y, car: int) -> tuple[float, float]:
        """(s m, lateral error m) of point (x, y) for `car` (0 ego, 1 opponent), updating its
        last index: windowed search, global fallback (see the class docstring).

        The windowed path is a scalar twin of `jaxrace.observation.project` (same candidates,
        tie-breaks and float32 / float64 arithmetic; bit-identical, see tests), ~5x faster for
        one point than the array version; the global path calls project itself.
        """
        f = self.dtype.type
        x, y = f(x), f(y)
        n, w = self.num_points, self.window
        c = self._idx[car]
        if c is not None:
            pt = self._pt
            pt[0], pt[1] = x, y
            d = self._line_ext[c: c + 2 * w + 1] - pt
            k = int((d * d).sum(-1).argmin())
            if 0 < k < 2 * w:
                i = (c - w + k) % n
                s, lat = self._refine(x, y, i)
                self._idx[car] = i
                return s, lat
        xy = np.array([x, y], self.dtype)
        s, lat, i = project(self.xp, self.line_xy, self.length, xy)
        self._idx[car] = int(i)
        return float(s), float(lat)

    def _refine(self, x, y, i: int) -> tuple[float, float]:
        """observation.project's refinement on segments (i-1, i) and (i, i+1), scalar form."""
        n = self.num_points
        lx, ly = self._lx, self._ly
        zero, one = self._zero, self._one
        best_d2 = best_s = best_lat = None
        for j0 in (i - 1, i):
            ja, jb = j0 % n, (j0 + 1) % n
            ax, ay = lx[ja], ly[ja]
            sx, sy = lx[jb] - ax, ly[jb] - ay
            sl2 = sx * sx + sy * sy
            if not sl2 >= self._tiny:
                sl2 = self._tiny
            dx, dy = x - ax, y - ay
            t = (dx * sx + dy * sy) / sl2
            t = min(max(t, zero), one)
            ex, ey = x - (ax + t * sx), y - (ay + t * sy)
            d2 = ex * ex + ey * ey
            s = (j0 + float(t)) * self._ds
            lat = float(np.sqrt(d2)) * (1.0 if sx * dy - sy * dx >= 0 else -1.0)
            if best_d2 is None or d2 < best_d2:
                best_d2, best_s, best_lat = d2, s, lat
        return best_s % self._length_f, best_lat

    def _wrap_l(self, d: float) -> float:
        L = self._length_f
        return (d + 0.5 * L) % L - 0.5 * L

    # ------------------------------------------------------------------ build
    def build(self, scan, ego_pose, ego_vel, prev_action=(0.0, 0.0), opp_pose=None, opp_vel=None,
              *, angle_min: float | None = None, angle_increment: float | None = None
              ) -> np.ndarray:
        """The (162,) float32 observation.

        scan: (1080,) ranges (m) over the layout's 4.7 rad (inf/NaN/0 = no return); its
        angle_min / angle_increment (rad) are checked when given (or once at construction).
        ego_pose: [x, y, yaw] (m, m, rad); ego_vel: [vx, vy, yaw rate] body frame (m/s, rad/s).
        prev_action: the last command sent [steer rad, speed m/s] (the env starts at [0, 0]).
        opp_pose / opp_vel: the opponent estimate, the same quantities in its own body frame,
        or None (no opponent: its slots are 0). Non-finite odometry / estimates raise ValueError.
        After the call, s_ego, lat_ego, s_opp, lat_opp (m) and race_gap (m) hold this step's
        projection and gap.
        """
        if angle_min is not None or angle_increment is not None:
            self.check_scan_angles(angle_min, angle_increment)
        r = np.asarray(scan)
        if r.shape != (OL.NUM_BEAMS_FULL,):
            raise ValueError(f"scan must have {OL.NUM_BEAMS_FULL} ranges (m), got shape "
                             f"{r.shape}")
        r = r[:: OL.BEAM_STRIDE]
        if r.dtype != self.dtype:
            r = r.astype(self.dtype)
        has_opp = opp_pose is not None
        if has_opp and opp_vel is None:
            raise ValueError("opp_vel is needed with opp_pose ([vx, vy, yaw_rate] in the "
                             "opponent's body frame; zeros if unknown)")
        buf = self._buf  # [ego pose 3, ego vel 3, prev 2, opp pose 3, opp vel 3]
        self._put(0, ego_pose, 3, "ego_pose [x, y, yaw]")
        self._put(3, ego_vel, 3, "ego_vel [vx, vy, yaw_rate]")
        self._put(6, prev_action, 2, "prev_action [steer, speed]")
        if has_opp:
            self._put(8, opp_pose, 3, "opp_pose [x, y, yaw]")
            self._put(11, opp_vel, 3, "opp_vel [vx, vy, yaw_rate]")
            used = buf
        else:
            used = buf[:8]
        if not np.isfinite(used).all():
            self._raise_nonfinite_inputs(used)
        ego_p, ego_v, prev = self._views[:3]
        s_ego, lat_ego = self.project(buf[0], buf[1], 0)
        if has_opp:
            opp_p, opp_v = self._views[3:]
            s_opp, lat_opp = self.project(buf[8], buf[9], 1)
        else:
            self._idx[1] = self._s_prev[1] = None
            if not self._gap_seeded:
                self._gap = None
            opp_p, opp_v, s_opp, lat_opp = ego_p, ego_v, s_ego, float("nan")
        self.s_ego, self.lat_ego = s_ego, lat_ego
        self.s_opp, self.lat_opp = (s_opp, lat_opp) if has_opp else (float("nan"),) * 2
        gap = self._update_gap(s_ego, s_opp if has_opp else None)
        f = self.dtype.type
        obs = build_observation(
            self.xp, r, ego_p, ego_v, opp_p, opp_v, self._one if has_opp else self._zero,
            self.line_xy, self.length, f(s_ego), f(lat_ego), f(s_opp), f(gap), prev)
        return obs.astype(np.float32, copy=False)

    _NAMES = ("ego_pose", "ego_pose", "ego_pose", "ego_vel", "ego_vel", "ego_vel", "prev_action",
              "prev_action", "opp_pose", "opp_pose", "opp_pose", "opp_vel", "opp_vel", "opp_vel")

    def _put(self, at: int, x, n: int, what: str) -> None:
        try:
            ok = len(x) == n
        except TypeError:
            ok = False
        if not ok:
            raise ValueError(f"{what} must have shape ({n},), got {np.shape(x)}")
        try:
            self._buf[at: at + n] = x
        except (TypeError, ValueError) as e:
            raise ValueError(f"{what} must be {n} numbers: {e}") from None

    def _raise_nonfinite_inputs(self, used) -> None:
        bad = np.flatnonzero(~np.isfinite(used))
        names = sorted({self._NAMES[k] for k in bad})
        raise ValueError(f"non-finite odometry / estimate input(s) {names}: {used.tolist()}; "
                         "refusing to build an observation (must be finite)")

    def _update_gap(self, s_ego: float, s_opp: float | None) -> float:
        se_prev, so_prev = self._s_prev
        self._s_prev[0] = s_ego
        if s_opp is None:
            self.race_gap = 0.0
            return 0.0
        self._s_prev[1] = s_opp
        if self._gap is None:
            self._gap = self._wrap_l(s_opp - s_ego)
        elif se_prev is not None and so_prev is not None:
            self._gap += self._wrap_l(s_opp - so_prev) - self._wrap_l(s_ego - se_prev)
        # else: a seeded gap on its first use is kept as given
        self._gap_seeded = False
        self.race_gap = self._gap
        return self._gap


# --------------------------------------------------------------------------- driver


class Driver:
    """Policy + ObservationBuilder + the previous command: one call per scan on the car."""

    def __init__(self, policy: Policy, builder: ObservationBuilder | None = None):
        self.policy = policy
        self.builder = builder if builder is not None else ObservationBuilder.from_policy(policy)
        self.prev = (0.0, 0.0)
        self.last_obs: np.ndarray | None = None

    def reset(self, race_gap: float | None = None) -> None:
        """New run: previous command [0, 0] (as the env's reset) and a fresh builder state."""
        self.prev = (0.0, 0.0)
        self.builder.reset(race_gap)

    def step(self, scan, ego_pose, ego_vel, opp_pose=None, opp_vel=None, *,
             angle_min: float | None = None, angle_increment: float | None = None,
             rng: np.random.Generator | None = None) -> tuple[float, float]:
        """(steer rad, speed m/s) for the current measurements (see ObservationBuilder.build)."""
        obs = self.builder.build(scan, ego_pose, ego_vel, self.prev, opp_pose, opp_vel,
                                 angle_min=angle_min, angle_increment=angle_increment)
        self.last_obs = obs
        cmd = self.policy.act(obs, rng)
        self.prev = cmd
        return cmd
