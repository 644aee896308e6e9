"""Minimum-curvature raceline (iterative QP after Heilmeier et al. 2019) and speed profile.

Geometry (all lengths in metres, curvature in 1/m, angles in rad):

- The reference line is the closed centerline resampled at an equal arc-length `spacing` h.
  Its unit normals `n` point to the **right** of the driving direction, so the right wall is
  at p + n * w_right and the left wall at p - n * w_left (the TUM convention).
- The decision variable is one lateral shift alpha_i per reference point along the fixed
  reference normal: r_i = p_i + alpha_i n_i (alpha > 0 moves right). Box constraints come
  from the map (distance field along the normal) or from the widths, minus half the vehicle
  width and a safety margin.
- r is the periodic cubic spline through the r_i with a uniform parameter (one unit per
  point). At the knots its derivatives are r' = K1 r, r'' = K2 r with K1, K2 circulant
  matrices from the periodic tridiagonal (1, 4, 1) spline system. Their entries decay like
  (2 - sqrt 3)^|k|, so they are stored as sparse banded matrices (truncated below 1e-13).
- Curvature kappa = (x'y'' - y'x'') / (x'^2 + y'^2)^(3/2) is linearised around the current
  line (both first and second derivatives; Heilmeier freezes the first derivatives, which
  is the special case of this Jacobian with those terms dropped) and sum(ds_i kappa_i^2) is
  minimised by a sparse QP (OSQP). The line is re-linearised and the QP re-solved, with a
  damped step for the first iterations, until the linearisation error max|kappa_lin - kappa|
  and the step are small.

Speed profile: forward-backward passes over the closed loop with a lateral limit
v^2 |kappa| <= ay_max, a top speed, and a longitudinal tyre capacity that falls with speed
and is shared with the lateral acceleration (see `VehicleLimits`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

__all__ = [
    "RacelineError",
    "VehicleLimits",
    "RACETRACKS_LIMITS",
    "Reference",
    "RacelineResult",
    "prepare_reference",
    "bounds_from_widths",
    "bounds_from_map",
    "min_curvature_offsets",
    "min_curvature_raceline",
    "spline_raceline",
    "velocity_profile",
    "lap_time",
    "closed_curvature",
    "wall_clearance",
    "plot_raceline",
    "CAR_WIDTH",
]

CAR_WIDTH = 0.31  # m, F1TENTH car width (the paper's vehicle)


class RacelineError(ValueError):
    """The raceline cannot be computed (bad input, infeasible width, solver failure)."""


# --------------------------------------------------------------------------- vehicle limits


@dataclasses.dataclass(frozen=True)
class VehicleLimits:
    """Acceleration limits of the speed profile.

    v_max [m/s]: top speed. ay_max [m/s^2]: pure lateral limit, v^2 |kappa| <= ay_max.
    ax_max / a_brake_max [m/s^2]: longitudinal tyre capacity at standstill for driving /
    braking; both fall by `ax_speed_slope` [m/s^2 per m/s] with speed: cap(v) = a - slope*v.
    drag [1/m]: aerodynamic-like deceleration drag*v^2, which slows acceleration and helps
    braking. exponent e in [1, 2] (1 = diamond, 2 = ellipse) sets how lateral acceleration
    ay = v^2|kappa| uses up the longitudinal capacity:
      combine="shared": a_avail = (cap^e - ay^e)^(1/e)          (one grip pool of size cap(v))
      combine="scaled": a_avail = cap * (1 - (ay/ay_max)^e)^(1/e) (TUM ggv style)
    Driving: a = max(a_avail - drag v^2, 0); braking: b = max(a_avail, 0) + drag v^2. So the
    forward pass never lowers the speed (where the tyres cannot beat drag, the speed is held,
    as in the shipped files); only braking ahead of a corner does.

    The defaults reproduce the shipped f1tenth_racetracks racelines: fitted on their files
    (accelerating rows give ax = 8 - 0.5 v - 0.02416 v^2 - ay with rms error 1e-6 m/s^2, the
    braking rows the same capacity plus drag), v_max 8, ay_max 10.
    """

    v_max: float = 8.0
    ay_max: float = 10.0
    ax_max: float = 8.0
    a_brake_max: float = 8.0
    ax_speed_slope: float = 0.5
    drag: float = 0.02416
    exponent: float = 1.0
    combine: str = "shared"

    def __post_init__(self):
        for name in ("v_max", "ay_max", "ax_max", "a_brake_max"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise RacelineError(f"VehicleLimits.{name} must be positive, got {val}")
        if not (np.isfinite(self.ax_speed_slope) and self.ax_speed_slope >= 0):
            raise RacelineError(f"VehicleLimits.ax_speed_slope must be >= 0, got {self.ax_speed_slope}")
        if not (np.isfinite(self.drag) and self.drag >= 0):
            raise RacelineError(f"VehicleLimits.drag must be >= 0, got {self.drag}")
        if not (1.0 <= self.exponent <= 2.0):
            raise RacelineError(f"VehicleLimits.exponent must be in [1, 2], got {self.exponent}")
        if self.combine not in ("shared", "scaled"):
            raise RacelineError(f"VehicleLimits.combine must be 'shared' or 'scaled', got {self.combine!r}")

    def _avail(self, cap: float, ay: float) -> float:
        e = self.exponent
        if cap <= 0.0:
            return 0.0
        if self.combine == "shared":
            rest = cap**e - ay**e
            return rest ** (1.0 / e) if rest > 0.0 else 0.0
        frac = 1.0 - (ay / self.ay_max) ** e
        return cap * frac ** (1.0 / e) if frac > 0.0 else 0.0

    def accel(self, v: float, ay: float) -> float:
        """Largest forward acceleration [m/s^2] at speed v [m/s] and lateral accel ay."""
        cap = self.ax_max - self.ax_speed_slope * v
        return max(self._avail(cap, ay) - self.drag * v * v, 0.0)

    def decel(self, v: float, ay: float) -> float:
        """Largest deceleration magnitude [m/s^2] (positive) at speed v and lateral accel ay."""
        cap = self.a_brake_max - self.ax_speed_slope * v
        return self._avail(cap, ay) + self.drag * v * v


RACETRACKS_LIMITS = VehicleLimits()


# --------------------------------------------------------------------------- speed profile


def _segment_lengths(ds, n: int) -> np.ndarray:
    ds = np.broadcast_to(np.asarray(ds, dtype=np.float64), (n,)).copy()
    if not np.all(np.isfinite(ds)) or np.any(ds <= 0):
        raise RacelineError("segment lengths ds must be positive and finite")
    return ds


def velocity_profile(kappa, ds, limits: VehicleLimits = RACETRACKS_LIMITS, closed: bool = True,
                     v_start: float | None = None, v_end: float | None = None, max_laps: int = 6):
    """Forward-backward speed profile.

    kappa (N,) [1/m] at the points; ds [m], scalar or (N,): length of segment i -> i+1
    (for an open line the last entry is unused). Closed: the loop is run lap after lap from
    the slowest corner until start and end speeds agree. Open: v_start / v_end (default:
    the lateral limit) fix the end speeds.
    Returns (v (N,) [m/s], ax (N,) [m/s^2]) with ax_i = (v_{i+1}^2 - v_i^2) / (2 ds_i)
    (for an open line ax[-1] = 0).
    """
    k = np.abs(np.asarray(kappa, dtype=np.float64))
    if k.ndim != 1 or k.size < 2 or not np.all(np.isfinite(k)):
        raise RacelineError("kappa must be a finite 1-D array with at least 2 points")
    n = k.size
    d = _segment_lengths(ds, n)
    with np.errstate(divide="ignore"):
        vlim = np.minimum(limits.v_max, np.sqrt(limits.ay_max / np.maximum(k, 1e-12)))
    k_l = k.tolist()
    d_l = d.tolist()
    acc, dec = limits.accel, limits.decel

    if closed:
        i0 = int(np.argmin(vlim))
        order = [(i0 + j) % n for j in range(n)]
        v = vlim.copy()
        # forward passes (acceleration-limited), repeated until the seam agrees
        for _ in range(max_laps):
            changed = False
            vl = v.tolist()
            for j in range(n):
                i = order[j]
                nx = (i + 1) % n
                vi = vl[i]
                a = acc(vi, vi * vi * k_l[i])
                v2 = vi * vi + 2.0 * a * d_l[i]
                vn = np.sqrt(v2) if v2 > 0.0 else 0.0
                if vn < vl[nx] - 1e-12:
                    vl[nx] = vn
                    changed = changed or nx == i0
            v = np.asarray(vl)
            if not changed:
                break
        # backward passes (braking-limited)
        for _ in range(max_laps):
            changed = False
            vl = v.tolist()
            for j in range(n):
                nx = order[(n - j) % n]  # i0, i0-1, ...
                i = (nx - 1) % n
                vn = vl[nx]
                b = dec(vn, vn * vn * k_l[nx])
                v2 = vn * vn + 2.0 * b * d_l[i]
                vi = np.sqrt(v2) if v2 > 0.0 else 0.0
                if vi < vl[i] - 1e-12:
                    vl[i] = vi
                    changed = changed or i == i0
            v = np.asarray(vl)
            if not changed:
                break
        v_next = np.roll(v, -1)
        ax = (v_next**2 - v**2) / (2.0 * d)
        return v, ax

    vl = vlim.tolist()
    if v_start is not None:
        vl[0] = min(vl[0], float(v_start))
    if v_end is not None:
        vl[-1] = min(vl[-1], float(v_end))
    for i in range(n - 1):
        vi = vl[i]
        v2 = vi * vi + 2.0 * acc(vi, vi * vi * k_l[i]) * d_l[i]
        vl[i + 1] = min(vl[i + 1], np.sqrt(v2) if v2 > 0 else 0.0)
    for i in range(n - 2, -1, -1):
        vn = vl[i + 1]
        v2 = vn * vn + 2.0 * dec(vn, vn * vn * k_l[i + 1]) * d_l[i]
        vl[i] = min(vl[i], np.sqrt(v2) if v2 > 0 else 0.0)
    v = np.asarray(vl)
    ax = np.zeros(n)
    ax[:-1] = (v[1:] ** 2 - v[:-1] ** 2) / (2.0 * d[:-1])
    return v, ax


def lap_time(v, ds, closed: bool = True) -> float:
    """Time [s] over the line with constant acceleration between points: sum 2 ds/(v_i+v_{i+1})."""
    v = np.asarray(v, dtype=np.float64)
    d = _segment_lengths(ds, v.size)
    v_next = np.roll(v, -1)
    if not closed:
        v, v_next, d = v[:-1], v_next[:-1], d[:-1]
    vs = v + v_next
    if np.any(vs <= 0):
        raise RacelineError("speed profile has a standstill segment; lap time is infinite")
    return float(np.sum(2.0 * d / vs))


# --------------------------------------------------------------------------- spline operators


def _circulant_kernels(n: int, tol: float = 1e-13):
    """Offsets k and kernel values of K1 (r'), K2 (r'') for a periodic unit-spacing cubic spline."""
    w = 2.0 * np.pi * np.arange(n) / n
    lam2 = 6.0 * (2.0 * np.cos(w) - 2.0) / (4.0 + 2.0 * np.cos(w))
    lam1 = 1j * np.sin(w) * (1.0 - lam2 / 6.0)
    # (K x)_i = sum_k c_k x_{i+k}  <=>  lambda(w) = sum_k c_k e^{i w k}
    c1 = np.real(np.fft.fft(lam1)) / n
    c2 = np.real(np.fft.fft(lam2)) / n
    offs = np.arange(n)
    offs = np.where(offs > n // 2, offs - n, offs)
    keep = (np.abs(c1) > tol) | (np.abs(c2) > tol)
    return offs[keep], c1[keep], c2[keep]


def _spline_matrices(n: int):
    """Sparse (n, n) K1, K2 with r'(knots) = K1 r, r''(knots) = K2 r (parameter: point index)."""
    if n < 4:
        raise RacelineError(f"a closed spline needs at least 4 points, got {n}")
    offs, c1, c2 = _circulant_kernels(n)
    rows = np.repeat(np.arange(n), offs.size)
    cols = (rows + np.tile(offs, n)) % n
    k1 = sp.csr_matrix((np.tile(c1, n), (rows, cols)), shape=(n, n))
    k2 = sp.csr_matrix((np.tile(c2, n), (rows, cols)), shape=(n, n))
    k1.sum_duplicates()
    k2.sum_duplicates()
    return k1, k2


def closed_curvature(xy: np.ndarray) -> np.ndarray:
    """Curvature [1/m] (left turn > 0) at the points of the closed periodic cubic spline through xy."""
    xy = np.asarray(xy, dtype=np.float64)
    k1, k2 = _spline_matrices(len(xy))
    d1, d2 = k1 @ xy, k2 @ xy
    q = d1[:, 0] ** 2 + d1[:, 1] ** 2
    return (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / q**1.5


# --------------------------------------------------------------------------- reference line


@dataclasses.dataclass(frozen=True)
class Reference:
    """Closed reference line at equal arc-length spacing h [m]: points p (N, 2), unit right
    normals n (N, 2), widths w_right / w_left (N,) [m] to the walls along n."""

    p: np.ndarray
    n: np.ndarray
    w_right: np.ndarray
    w_left: np.ndarray
    h: float

    @property
    def length(self) -> float:
        return self.h * len(self.p)


def _check_centerline(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] not in (2, 4) or c.shape[0] < 4:
        raise RacelineError(f"centerline must be (N>=4, 4) [x, y, w_right, w_left], got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise RacelineError("centerline contains non-finite values")
    if c.shape[1] == 2:
        c = np.concatenate([c, np.ones((len(c), 2))], axis=1)
    if np.allclose(c[0, :2], c[-1, :2]):
        c = c[:-1]
    seg = np.hypot(*np.diff(np.vstack([c[:, :2], c[:1, :2]]), axis=0).T)
    keep = seg > 1e-9
    if not keep.all():
        c = c[keep]
    if len(c) < 4:
        raise RacelineError("centerline has fewer than 4 distinct points")
    return c


def prepare_reference(centerline: np.ndarray, spacing: float = 0.25, smooth: float = 0.0) -> Reference:
    """Resample a closed centerline (N, 4) [x, y, w_right, w_left] at equal arc length.

    spacing [m]: target point spacing (the exact value is L / round(L / spacing)).
    smooth [m]: standard deviation of a circular Gaussian filter applied to the resampled
    points (0 = interpolate only); the widths are shifted so the walls stay in place.
    """
    from scipy.interpolate import CubicSpline
    from scipy.ndimage import gaussian_filter1d

    c = _check_centerline(centerline)
    if not (np.isfinite(spacing) and spacing > 0):
        raise RacelineError(f"spacing must be positive, got {spacing}")
    pts = np.vstack([c[:, :2], c[:1, :2]])
    chord = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    spl = CubicSpline(chord, pts, bc_type="periodic")
    wr = np.r_[c[:, 2], c[0, 2]]
    wl = np.r_[c[:, 3], c[0, 3]]
    # arc length of the spline via dense sampling
    tt = np.linspace(0.0, chord[-1], 20 * len(c) + 1)
    dense = spl(tt)
    s_dense = np.r_[0.0, np.cumsum(np.hypot(*np.diff(dense, axis=0).T))]
    length = s_dense[-1]
    n = max(int(round(length / spacing)), 8)
    s_new = np.arange(n) * (length / n)
    t_new = np.interp(s_new, s_dense, tt)
    p = spl(t_new)
    w_r = np.interp(t_new, chord, wr)
    w_l = np.interp(t_new, chord, wl)
    if smooth > 0:
        sig = smooth / (length / n)
        p_s = np.stack([gaussian_filter1d(p[:, i], sig, mode="wrap") for i in (0, 1)], axis=1)
        # re-parameterise the smoothed curve to equal spacing again
        closed = np.vstack([p_s, p_s[:1]])
        s_c = np.r_[0.0, np.cumsum(np.hypot(*np.diff(closed, axis=0).T))]
        spl_s = CubicSpline(s_c, closed, bc_type="periodic")
        shifted = np.interp(s_new * s_c[-1] / length, s_c, np.r_[np.arange(n), n])
        p_raw = p
        p = spl_s(s_new * s_c[-1] / length)
        # shift widths: offset of the smoothed point from the raw line along the normal
        idx = np.clip(np.round(shifted).astype(int) % n, 0, n - 1)
        nrm = _right_normals(p)
        delta = np.einsum("ij,ij->i", p - p_raw[idx], nrm)
        w_r = w_r[idx] - delta
        w_l = w_l[idx] + delta
        length = s_c[-1]
    nrm = _right_normals(p)
    return Reference(p=p, n=nrm, w_right=w_r, w_left=w_l, h=float(length / n))


def _right_normals(p: np.ndarray) -> np.ndarray:
    k1, _ = _spline_matrices(len(p))
    d1 = k1 @ p
    t = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    return np.stack([t[:, 1], -t[:, 0]], axis=1)


def bounds_from_widths(ref: Reference, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Box [lo, hi] [m] on alpha from the widths: -(w_left - half_width) .. w_right - half_width."""
    lo = -(ref.w_left - half_width)
    hi = ref.w_right - half_width
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        i = int(bad[0])
        raise RacelineError(
            f"track narrower than vehicle width + margins ({2 * half_width:.3f} m) at s = "
            f"{i * ref.h:.2f} m (width {ref.w_left[i] + ref.w_right[i]:.3f} m)")
    return lo, hi


def _edt_sampler(occ_map, edt: np.ndarray | None):
    from scipy.ndimage import map_coordinates

    from .maps import distance_field

    e = distance_field(occ_map) if edt is None else np.asarray(edt, dtype=np.float32)
    half = 0.5 * occ_map.resolution

    def clearance(xy: np.ndarray) -> np.ndarray:
        """Distance [m] from world points to the nearest wall cell's edge (EDT - res/2)."""
        cr = occ_map.world_to_cell(xy) - 0.5
        shp = cr.shape[:-1]
        cr = cr.reshape(-1, 2)
        vals = map_coordinates(e, [cr[:, 1], cr[:, 0]], order=1, mode="constant", cval=0.0)
        return (vals - half).reshape(shp)

    return clearance


def wall_clearance(xy: np.ndarray, occ_map, edt: np.ndarray | None = None) -> np.ndarray:
    """Distance [m] of world points (..., 2) to the walls: bilinear EDT minus half a cell."""
    return _edt_sampler(occ_map, edt)(np.asarray(xy, dtype=np.float64))


def bounds_from_map(ref: Reference, occ_map, need: float, edt: np.ndarray | None = None,
                    reach: float | None = None, step: float | None = None):
    """Box [lo, hi] [m] on alpha: the interval around alpha = 0 along each normal where the
    wall clearance (`wall_clearance`) is at least `need` [m] (half width + margin)."""
    clear = _edt_sampler(occ_map, edt)
    c0 = clear(ref.p)
    if reach is None:
        reach = float(max(3.0 * np.max(c0), 1.0))
    if step is None:
        step = min(occ_map.resolution / 3.0, 0.02)
    s = np.arange(step, reach + step, step)
    bad0 = np.flatnonzero(c0 < need)
    if bad0.size:
        i = int(bad0[np.argmin(c0[bad0])])
        raise RacelineError(
            f"reference line is only {c0[i]:.3f} m from a wall at s = {i * ref.h:.2f} m "
            f"(x={ref.p[i, 0]:.2f}, y={ref.p[i, 1]:.2f}); need {need:.3f} m (half vehicle "
            "width + margin): the track is too narrow or the centerline leaves it")
    out = []
    for sign in (1.0, -1.0):
        pts = ref.p[:, None, :] + sign * s[None, :, None] * ref.n[:, None, :]
        cl = clear(pts)  # (N, S)
        ok = cl >= need
        first_bad = np.where(ok.all(axis=1), len(s), np.argmin(ok, axis=1))
        # linear interpolation of the crossing between the last good and first bad sample
        rows = np.arange(len(cl))
        prev_c = np.where(first_bad > 0, cl[rows, np.maximum(first_bad - 1, 0)], c0)
        bad_c = cl[rows, np.minimum(first_bad, len(s) - 1)]
        prev_s = np.where(first_bad > 0, s[np.maximum(first_bad - 1, 0)], 0.0)
        frac = np.clip((prev_c - need) / np.maximum(prev_c - bad_c, 1e-12), 0.0, 1.0)
        dist = np.where(first_bad >= len(s), s[-1], prev_s + frac * step)
        out.append(dist)
    hi, lo = out[0], -out[1]
    return lo, hi


# --------------------------------------------------------------------------- the IQP


def _curvature_terms(p, nrm, alpha, k1, k2):
    """Curvature at the knots and its partial derivatives w.r.t. x', y', x'', y''."""
    r = p + alpha[:, None] * nrm
    d1 = k1 @ r
    d2 = k2 @ r
    q = d1[:, 0] ** 2 + d1[:, 1] ** 2
    q15 = q**1.5
    kap = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / q15
    ga = d2[:, 1] / q15 - 3.0 * kap * d1[:, 0] / q
    gb = -d2[:, 0] / q15 - 3.0 * kap * d1[:, 1] / q
    gc = -d1[:, 1] / q15
    gd = d1[:, 0] / q15
    return kap, np.sqrt(q), (ga, gb, gc, gd)


def _shift(n: int, k: int) -> sp.csr_matrix:
    """(S x)_i = x_{(i + k) mod n}."""
    i = np.arange(n)
    return sp.csr_matrix((np.ones(n), (i, (i + k) % n)), shape=(n, n))


class _SparseQP:
    """Sparse Clarabel model of one linearised minimum-curvature QP.

    Variables z = [d (alpha step), Mx, My (second-derivative changes), k (linearised
    curvature)], each (N,). Equalities: A3 Mx = B2 (nx * d), A3 My = B2 (ny * d) (the
    periodic (1, 4, 1) spline system, B2 = 6 * second difference) and k = kappa0 + grad .
    (x', y', x'', y'') changes, with x' change = C1 (nx d) - S Mx / 12. Objective:
    sum w_i k_i^2 + ridge |d|^2. Inequalities: box on d, optional |k| <= kappa_max.
    Every row has <= 10 non-zeros, so a solve costs O(N).
    """

    def __init__(self, nrm: np.ndarray, kappa_max: float | None):
        n = len(nrm)
        self.n = n
        sm, s0, spl = _shift(n, -1), sp.identity(n, format="csr"), _shift(n, 1)
        self.a3 = (sm + 4.0 * s0 + spl).tocsr()
        self.b2 = (6.0 * (sm - 2.0 * s0 + spl)).tocsr()
        self.c1 = (0.5 * (spl - sm)).tocsr()
        self.sd = (spl - sm).tocsr()
        self.nx = sp.diags(nrm[:, 0])
        self.ny = sp.diags(nrm[:, 1])
        self.kappa_max = kappa_max

    def solve(self, kap, grads, wgt, lo, hi, ridge):
        import clarabel

        n = self.n
        ga, gb, gc, gd = (sp.diags(g) for g in grads)
        z = sp.csr_matrix((n, n))
        eye = sp.identity(n, format="csr")
        row1 = sp.hstack([-self.b2 @ self.nx, self.a3, z, z])
        row2 = sp.hstack([-self.b2 @ self.ny, z, self.a3, z])
        g_d = ga @ self.c1 @ self.nx + gb @ self.c1 @ self.ny
        g_x = -(ga @ self.sd) / 12.0 + gc
        g_y = -(gb @ self.sd) / 12.0 + gd
        row3 = sp.hstack([-g_d, -g_x, -g_y, eye])
        blocks = [row1, row2, row3]
        b = [np.zeros(n), np.zeros(n), kap]
        cones = [clarabel.ZeroConeT(3 * n)]
        box = sp.hstack([eye, z, z, z])
        blocks += [box, -box]
        b += [hi, -lo]
        ineq = 2 * n
        if self.kappa_max is not None:
            kb = sp.hstack([z, z, z, eye])
            blocks += [kb, -kb]
            b += [np.full(n, self.kappa_max), np.full(n, self.kappa_max)]
            ineq += 2 * n
        cones.append(clarabel.NonnegativeConeT(ineq))
        A = sp.vstack(blocks).tocsc()
        P = sp.block_diag([ridge * 2.0 * eye, 1e-12 * eye, 1e-12 * eye, sp.diags(2.0 * wgt)]).tocsc()
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.max_iter = 200
        solver = clarabel.DefaultSolver(sp.triu(P).tocsc(), np.zeros(4 * n), A, np.concatenate(b),
                                        cones, settings)
        res = solver.solve()
        status = str(res.status)
        x = np.asarray(res.x, dtype=np.float64)
        if status not in ("Solved", "AlmostSolved") or not np.all(np.isfinite(x)):
            raise RacelineError(f"QP solver (Clarabel) failed: {status}")
        return x[:n], x[3 * n:], status


def min_curvature_offsets(ref: Reference, lo: np.ndarray, hi: np.ndarray, kappa_max: float | None = None,
                          max_iter: int = 60, tol_kappa: float = 0.01, tol_step: float = 2e-3,
                          trust: float = 0.25, ridge: float = 1e-6, full_jacobian: bool = True,
                          verbose: bool = False):
    """Iterative minimum-curvature QP: offsets alpha (N,) [m] along ref.n within [lo, hi].

    Each iteration linearises kappa at the current line and solves the sparse QP for the
    step, limited to |step| <= trust radius (initially `trust` [m]): the step is kept if the
    true objective sum(ds kappa^2) drops by at least 10% of the predicted drop, and the
    radius grows or shrinks with the agreement (the damping of the first iterations).
    kappa_max [1/m]: optional bound |kappa_lin| <= kappa_max (linearised, e.g. the car's
    turning limit). Stops when the linearisation error max|kappa_lin - kappa| <= tol_kappa
    [1/m] and the step max|d alpha| <= tol_step [m].
    full_jacobian=False freezes the first derivatives (Heilmeier's linearisation).
    Returns (alpha, info) with info keys iterations, lin_error, status, objective.
    """
    nn = len(ref.p)
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if lo.shape != (nn,) or hi.shape != (nn,) or np.any(lo > hi + 1e-12):
        raise RacelineError("bounds must be (N,) arrays with lo <= hi")
    k1, k2 = _spline_matrices(nn)
    qp = _SparseQP(ref.n, kappa_max)
    alpha = np.clip(np.zeros(nn), lo, hi)
    lin_err = np.inf
    status = ""
    radius = float(trust)
    it = 0
    kap, speed, grads = _curvature_terms(ref.p, ref.n, alpha, k1, k2)
    for it in range(1, max_iter + 1):
        if not full_jacobian:
            grads = (np.zeros(nn), np.zeros(nn), grads[2], grads[3])
        wgt = speed * ref.h  # ~ ds_i [m]: the objective approximates the integral of kappa^2 ds
        f0 = float(np.sum(wgt * kap**2))
        wn = wgt / max(f0, 1e-12)
        lo_s = np.maximum(lo - alpha, -radius)
        hi_s = np.minimum(hi - alpha, radius)
        step, kap_lin, status = qp.solve(kap, grads, wn, lo_s, hi_s, ridge)
        step = np.clip(step, lo_s, hi_s)
        kap_lin = kap + (kap_lin - kap)  # linearised curvature at the step
        trial = alpha + step
        kap_t, speed_t, grads_t = _curvature_terms(ref.p, ref.n, trial, k1, k2)
        pred = f0 - float(np.sum(wgt * kap_lin**2))
        actual = f0 - float(np.sum(wgt * kap_t**2))
        rho = actual / pred if pred > 1e-15 * max(f0, 1e-12) else (1.0 if actual >= 0 else -1.0)
        smax = float(np.max(np.abs(step)))
        lin_err = float(np.max(np.abs(kap_lin - kap_t)))
        accepted = rho > 0.1
        if verbose:
            print(f"iqp {it}: radius {radius:.3f} step {smax:.4f} rho {rho:.3f} lin_err {lin_err:.4f} "
                  f"obj {f0:.5f}->{f0 - actual:.5f} max|k| {np.max(np.abs(kap_t)):.3f}")
        if accepted:
            alpha, kap, speed, grads = trial, kap_t, speed_t, grads_t
            if lin_err <= tol_kappa and smax <= tol_step:
                break
        if rho < 0.25:
            radius = max(0.25 * smax, 1e-4)
        elif rho > 0.75 and smax >= 0.99 * radius:
            radius = min(2.0 * radius, 4.0)
        if radius <= 1e-4 and not accepted:
            break
    return alpha, {"iterations": it, "lin_error": lin_err, "status": status}


# --------------------------------------------------------------------------- final line


def spline_raceline(xy: np.ndarray, step: float = 0.2, samples_per_seg: int = 16):
    """Resample the closed uniform-parameter cubic spline through xy (N, 2) at equal arc length.

    Returns s (M,), points (M, 2), psi (M,) [rad, 0 along +x, in (-pi, pi]], kappa (M,) and
    the lap length [m]; the exact step is length / round(length / step).
    """
    from scipy.interpolate import CubicSpline

    xy = np.asarray(xy, dtype=np.float64)
    nn = len(xy)
    t = np.arange(nn + 1, dtype=np.float64)
    spl = CubicSpline(t, np.vstack([xy, xy[:1]]), bc_type="periodic")
    tt = np.linspace(0.0, nn, nn * samples_per_seg + 1)
    sp1 = np.linalg.norm(spl(tt, 1), axis=1)
    # arc length by Simpson-like cumulative trapezoid on a fine grid
    s_dense = np.r_[0.0, np.cumsum(0.5 * (sp1[1:] + sp1[:-1]) * np.diff(tt))]
    length = float(s_dense[-1])
    m = max(int(round(length / step)), 4)
    s = np.arange(m) * (length / m)
    tq = np.interp(s, s_dense, tt)
    # one Newton refinement of t(s)
    for _ in range(2):
        s_at = np.interp(tq, tt, s_dense)
        tq = tq - (s_at - s) / np.linalg.norm(spl(tq, 1), axis=1)
    pts = spl(tq)
    d1 = spl(tq, 1)
    d2 = spl(tq, 2)
    psi = np.arctan2(d1[:, 1], d1[:, 0])
    kap = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
    return s, pts, psi, kap, length


@dataclasses.dataclass
class RacelineResult:
    """raceline (M, 7) [s, x, y, psi, kappa, vx, ax] (open loop, step ds); reference, alpha;
    lap_time_s, length_m, max_curvature, min_wall_clearance_m (minus half the car width),
    solve_s, iterations, lin_error."""

    raceline: np.ndarray
    reference: Reference
    alpha: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lap_time_s: float
    length_m: float
    max_curvature: float
    min_wall_clearance_m: float
    solve_s: float
    iterations: int
    lin_error: float

    def summary(self) -> dict:
        return {
            "lap_length_m": round(self.length_m, 3),
            "max_curvature": round(self.max_curvature, 4),
            "lap_time_s": round(self.lap_time_s, 3),
            "min_wall_clearance_m": round(self.min_wall_clearance_m, 4),
            "solve_s": round(self.solve_s, 3),
            "iterations": self.iterations,
        }


def min_curvature_raceline(centerline: np.ndarray, occ_map=None, *, vehicle_width: float = CAR_WIDTH,
                           margin: float = 0.05, spacing: float = 0.25, step: float = 0.2,
                           limits: VehicleLimits = RACETRACKS_LIMITS, kappa_max: float | None = None,
                           smooth: float = 0.0, edt: np.ndarray | None = None,
                           repair_iters: int = 3) -> RacelineResult:
    """Centerline (N, 4) [x, y, w_right, w_left] -> minimum-curvature raceline with speeds.

    With `occ_map` (an OccupancyMap) the lateral box comes from the map's distance field
    (clearance >= vehicle_width/2 + margin along each normal) and the reported clearance is
    measured on the map; otherwise both come from the widths. If the final line dips below
    the required clearance between knots, the box is tightened there and the QP re-solved.
    spacing [m]: optimisation point spacing; step [m]: output spacing.
    """
    t0 = time.perf_counter()
    if vehicle_width < 0 or margin < 0:
        raise RacelineError("vehicle_width and margin must be >= 0")
    half = 0.5 * vehicle_width
    need = half + margin
    ref = prepare_reference(centerline, spacing=spacing, smooth=smooth)
    clear_fn = None
    if occ_map is not None:
        clear_fn = _edt_sampler(occ_map, edt)
        lo, hi = bounds_from_map(ref, occ_map, need, edt=edt)
    else:
        lo, hi = bounds_from_widths(ref, need)
    lo0, hi0 = lo.copy(), hi.copy()
    info = {}
    for rep in range(repair_iters + 1):
        alpha, info = min_curvature_offsets(ref, lo, hi, kappa_max=kappa_max)
        r = ref.p + alpha[:, None] * ref.n
        s, pts, psi, kap, length = spline_raceline(r, step=step)
        if clear_fn is not None:
            clr = clear_fn(pts)
            # dense check between output points too
            mid = 0.5 * (pts + np.roll(pts, -1, axis=0))
            clr = np.minimum(clr, clear_fn(mid))
        else:
            clr = _width_clearance(ref, alpha, pts)
        deficit = need - 1e-3 - clr
        if rep == repair_iters or np.all(deficit <= 0):
            break
        # tighten the box at the knots nearest to the violations
        bad = np.flatnonzero(deficit > 0)
        kn = _nearest_knots(r, pts[bad])
        for j, dfc in zip(kn, deficit[bad]):
            for jj in (j - 1, j, (j + 1) % len(r)):
                jj %= len(r)
                if alpha[jj] >= 0:
                    hi[jj] = max(lo[jj], min(hi[jj], alpha[jj] - dfc - 0.005))
                else:
                    lo[jj] = min(hi[jj], max(lo[jj], alpha[jj] + dfc + 0.005))
    ds = length / len(s)
    v, ax = velocity_profile(kap, ds, limits=limits, closed=True)
    lt = lap_time(v, ds)
    race = np.column_stack([s, pts, psi, kap, v, ax])
    return RacelineResult(
        raceline=race, reference=ref, alpha=alpha, lo=lo0, hi=hi0, lap_time_s=lt, length_m=length,
        max_curvature=float(np.max(np.abs(kap))), min_wall_clearance_m=float(np.min(clr) - half),
        solve_s=time.perf_counter() - t0, iterations=int(info.get("iterations", 0)),
        lin_error=float(info.get("lin_error", np.nan)))


def _nearest_knots(r: np.ndarray, q: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(r).query(q)[1]


def _width_clearance(ref: Reference, alpha: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Clearance [m] of output points from the width-defined walls (via the nearest knot's frame)."""
    r = ref.p + alpha[:, None] * ref.n
    j = _nearest_knots(r, pts)
    lat = alpha[j] + np.einsum("ij,ij->i", pts - r[j], ref.n[j])
    return np.minimum(ref.w_right[j] - lat, ref.w_left[j] + lat)


# --------------------------------------------------------------------------- plot


def plot_raceline(path: str | Path, raceline: np.ndarray, occ_map=None, centerline: np.ndarray | None = None,
                  title: str = "", dpi: int = 110) -> None:
    """PNG: free space (grey), centerline (dashed), walls from widths, raceline coloured by speed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    r = np.asarray(raceline, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(7, 7))
    pad = 2.0
    if occ_map is not None:
        h, w = occ_map.shape
        corners = occ_map.cell_to_world(np.array([[0, 0], [w, h]], dtype=float))
        xlo, ylo = corners.min(axis=0)
        xhi, yhi = corners.max(axis=0)
        ax.imshow(np.where(occ_map.free, 0.92, 0.25), cmap="gray", vmin=0, vmax=1, origin="lower",
                  extent=(xlo, xhi, ylo, yhi), interpolation="nearest")
    if centerline is not None:
        c = _check_centerline(centerline)
        cc = np.vstack([c, c[:1]])
        ax.plot(cc[:, 0], cc[:, 1], "--", color="0.45", lw=0.7, label="centerline")
        ref = prepare_reference(c, spacing=max(0.05, np.median(np.hypot(*np.diff(c[:, :2], axis=0).T))))
        for sign, w in ((1, ref.w_right), (-1, ref.w_left)):
            wall = ref.p + sign * w[:, None] * ref.n
            wall = np.vstack([wall, wall[:1]])
            ax.plot(wall[:, 0], wall[:, 1], "-", color="k", lw=0.8)
    xy = np.vstack([r[:, 1:3], r[:1, 1:3]])
    segs = np.stack([xy[:-1], xy[1:]], axis=1)
    lc = LineCollection(segs, cmap="plasma", linewidths=1.8)
    lc.set_array(r[:, 5])
    ax.add_collection(lc)
    fig.colorbar(lc, ax=ax, shrink=0.7, label="speed [m/s]")
    ax.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
    ax.set_ylim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
