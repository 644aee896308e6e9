"""The closed-curve kit (numpy only): resampling, periodic splines, normals, curvature, lap time.

One home for the maths of closed loops (centerlines, racelines, track edges) used by the track
tools on the host and by the car runtime. Points are (N, 2) arrays in metres, in open form (the
last point is not a repeat of the first); arc lengths in m, curvature in 1/m (positive = left).
"""

from __future__ import annotations

import numpy as np


def resample_closed(xy, n: int, return_knot_s: bool = False):
    """Resample a closed polyline (M, 2) (open form: last point != first) at n points evenly
    spaced in arc length: (points (n, 2) m, lap length m), plus the arc length of each kept
    input point (m) with `return_knot_s`.

    A periodic cubic spline through the input points (knots at chord lengths), arc length refined
    on a 20x dense evaluation. The env's tracks and the car runtime both resample with it, so a
    raceline CSV read on the car gives the env's line exactly.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 4:
        raise ValueError(f"resample_closed needs (M >= 4, 2) points, got {xy.shape}")
    if n < 4:
        raise ValueError(f"n must be >= 4, got {n}")
    closed = np.concatenate([xy, xy[:1]])
    seg = np.hypot(*np.diff(closed, axis=0).T)
    if np.any(seg <= 0):
        keep = np.append(seg > 1e-9, True)[:-1]
        xy = xy[keep]
        closed = np.concatenate([xy, xy[:1]])
        seg = np.hypot(*np.diff(closed, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    spline = _PeriodicCubic(s, closed)
    dense = np.linspace(0.0, s[-1], 20 * len(xy) + 1)
    pts = spline(dense)
    ds_dense = np.hypot(*np.diff(pts, axis=0).T)
    s_true = np.concatenate([[0.0], np.cumsum(ds_dense)])
    length = float(s_true[-1])
    target = np.arange(n) * length / n
    param = np.interp(target, s_true, dense)
    if return_knot_s:
        return spline(param), length, np.interp(s[:-1], dense, s_true)
    return spline(param), length


class _PeriodicCubic:
    """C2 periodic cubic spline through (t_i, y_i), i = 0..M with y_M = y_0 (scipy's
    CubicSpline(bc_type="periodic") in plain numpy)."""

    def __init__(self, t: np.ndarray, y: np.ndarray):
        self.t = t
        self.y = y
        m = len(t) - 1  # segments = unknown second derivatives (periodic)
        h = np.diff(t)
        d = np.diff(y, axis=0) / h[:, None]  # (m, 2) slopes
        # h[i-1] M[i-1] + 2 (h[i-1] + h[i]) M[i] + h[i] M[i+1] = 6 (d[i] - d[i-1]), cyclic
        hp = np.roll(h, 1)
        rhs = 6.0 * (d - np.roll(d, 1, axis=0))
        self.M = _solve_cyclic(hp, 2.0 * (hp + h), h, rhs)  # (m, 2)
        self.h = h
        self.m = m

    def __call__(self, x: np.ndarray) -> np.ndarray:
        t, y, h, M = self.t, self.y, self.h, self.M
        i = np.clip(np.searchsorted(t, x, side="right") - 1, 0, self.m - 1)
        M0, M1 = M[i], M[(i + 1) % self.m]
        hi = h[i][:, None]
        a = (t[i + 1] - x)[:, None]
        b = (x - t[i])[:, None]
        return (M0 * a**3 + M1 * b**3) / (6.0 * hi) + (y[i] / hi - M0 * hi / 6.0) * a + (
            y[i + 1] / hi - M1 * hi / 6.0) * b


def _solve_cyclic(lo, diag, up, rhs):
    """Solve the cyclic tridiagonal system lo[i] x[i-1] + diag[i] x[i] + up[i] x[i+1] = rhs[i]
    (indices mod m) by Sherman-Morrison around the Thomas algorithm; rhs (m, k)."""
    m = len(diag)
    gamma = -diag[0]
    b = diag.astype(np.float64).copy()
    b[0] -= gamma
    b[-1] -= lo[0] * up[-1] / gamma
    u = np.zeros((m, 1))
    u[0], u[-1] = gamma, up[-1]
    sol = _thomas(lo, b, up, np.concatenate([rhs, u], axis=1))
    x, z = sol[:, :-1], sol[:, -1:]
    fact = (x[0] + lo[0] * x[-1] / gamma) / (1.0 + z[0, 0] + lo[0] * z[-1, 0] / gamma)
    return x - fact[None, :] * z


def _thomas(lo, diag, up, rhs):
    m = len(diag)
    c = np.zeros(m)
    d = np.zeros_like(rhs, dtype=np.float64)
    c[0] = up[0] / diag[0]
    d[0] = rhs[0] / diag[0]
    for i in range(1, m):
        den = diag[i] - lo[i] * c[i - 1]
        c[i] = up[i] / den
        d[i] = (rhs[i] - lo[i] * d[i - 1]) / den
    for i in range(m - 2, -1, -1):
        d[i] -= c[i] * d[i + 1]
    return d
