"""The closed-curve kit (numpy only): periodic splines, resampling, normals, curvature, lap time.

One home for the maths of closed loops (centerlines, racelines, track edges) used by the track
tools on the host and by the car runtime. Points are (N, 2) arrays in metres, in open form (the
last point is not a repeat of the first); arc lengths in m, curvature in 1/m (positive = left),
headings in rad (0 along +x), speeds in m/s. Right normals point to the right of the direction
of travel (the centerline CSV's w_right side).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = [
    "ArcSamples",
    "PeriodicSpline",
    "arc_resample",
    "curvature",
    "curvature_from_derivatives",
    "lap_time",
    "loop_length",
    "resample_closed",
    "resample_polyline",
    "right_normals",
    "self_intersection",
    "signed_area",
]


def _loop(xy, min_points: int = 4) -> np.ndarray:
    """(M, 2) float64 closed loop in open form with zero-length segments dropped."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < min_points:
        raise ValueError(f"a closed curve needs (M >= {min_points}, 2) points, got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("a closed curve needs finite points")
    seg = np.hypot(*np.diff(np.concatenate([xy, xy[:1]]), axis=0).T)
    if np.any(seg <= 1e-9):
        xy = xy[seg > 1e-9]
        if len(xy) < min_points:
            raise ValueError(f"a closed curve needs >= {min_points} distinct points, got {len(xy)}")
    return xy


# ----------------------------------------------------------------------------- measures


def loop_length(xy) -> float:
    """Length (m) of a closed polyline (N, 2), the closing segment included."""
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    return float(np.sum(np.hypot(*np.diff(np.vstack([xy, xy[:1]]), axis=0).T)))


def signed_area(xy) -> float:
    """Signed area (m^2) of a closed polyline (shoelace): > 0 counter-clockwise, < 0 clockwise."""
    xy = np.asarray(xy, dtype=np.float64)
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def lap_time(v, ds, closed: bool = True) -> float:
    """Time (s) over a line with constant acceleration between points: sum 2 ds_i / (v_i + v_i+1).

    v (N,) m/s at the points; ds (m), scalar or (N,): length of segment i -> i+1 (closed: the
    last one closes the loop; open: it is unused). Raises ValueError for non-positive ds or a
    standstill segment (the time would be infinite).
    """
    v = np.asarray(v, dtype=np.float64)
    d = np.broadcast_to(np.asarray(ds, dtype=np.float64), v.shape)
    if v.ndim != 1 or v.size < 2:
        raise ValueError(f"lap_time needs a 1-D speed profile of >= 2 points, got shape {v.shape}")
    if not (np.all(np.isfinite(d)) and np.all(d > 0)):
        raise ValueError("segment lengths ds must be positive and finite")
    v_next = np.roll(v, -1)
    if not closed:
        v, v_next, d = v[:-1], v_next[:-1], d[:-1]
    vs = v + v_next
    if not np.all(np.isfinite(vs)) or np.any(vs <= 0):
        raise ValueError("speed profile has a standstill (or non-finite) segment; lap time is infinite")
    return float(np.sum(2.0 * d / vs))


def self_intersection(xy, chunk_pairs: int = 2_000_000) -> tuple[int, int] | None:
    """First pair (i, j), i < j, of non-adjacent segments of the closed polyline xy (N, 2) that
    cross, touch or overlap (segment k runs from point k to point k+1 mod N), or None.

    Indices refer to xy after dropping repeated points. Brute force over bounding-box overlaps,
    in chunks of about `chunk_pairs` pairs: O(N^2) comparisons, ~0.1 s for N = 5000.
    """
    a = _loop(xy, min_points=3)
    n = len(a)
    b = np.roll(a, -1, axis=0)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    step = max(1, chunk_pairs // n)
    jj_all = np.arange(n)
    for start in range(0, n, step):
        ii_all = np.arange(start, min(start + step, n))
        box = ((lo[ii_all, None, 0] <= hi[None, :, 0]) & (hi[ii_all, None, 0] >= lo[None, :, 0])
               & (lo[ii_all, None, 1] <= hi[None, :, 1]) & (hi[ii_all, None, 1] >= lo[None, :, 1]))
        box &= jj_all[None, :] > ii_all[:, None] + 1
        box[ii_all == 0, n - 1] = False  # the closing segment is adjacent to the first
        ci, cj = np.nonzero(box)
        if ci.size == 0:
            continue
        i, j = ii_all[ci], cj
        hit = _segments_meet(a[i], b[i], a[j], b[j])
        if hit.any():
            k = int(np.argmax(hit))
            return int(i[k]), int(j[k])
    return None


def _segments_meet(p1, p2, q1, q2) -> np.ndarray:
    """(K,) bool: segments p1-p2 and q1-q2 share a point (crossing, touching or overlapping)."""

    def cross(u, w):
        return u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]

    dp, dq = p2 - p1, q2 - q1
    o1, o2 = cross(dp, q1 - p1), cross(dp, q2 - p1)
    o3, o4 = cross(dq, p1 - q1), cross(dq, p2 - q1)
    lp, lq = np.hypot(*dp.T), np.hypot(*dq.T)
    eps = 1e-10 * lp * (lp + lq)
    collinear = (np.abs(o1) <= eps) & (np.abs(o2) <= eps)
    general = (o1 * o2 <= 0) & (o3 * o4 <= 0) & ~collinear
    den = np.maximum(lp * lp, 1e-300)
    ta = np.einsum("ij,ij->i", q1 - p1, dp) / den
    tb = np.einsum("ij,ij->i", q2 - p1, dp) / den
    overlap = collinear & (np.maximum(np.minimum(ta, tb), 0.0) <= np.minimum(np.maximum(ta, tb), 1.0))
    return general | overlap


def curvature_from_derivatives(d1, d2) -> np.ndarray:
    """Signed curvature (x'y'' - y'x'') / |r'|^3 (1/m, > 0 left) from first and second
    derivatives (K, 2) of a curve in any parameter."""
    d1, d2 = np.asarray(d1, dtype=np.float64), np.asarray(d2, dtype=np.float64)
    return (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.hypot(d1[:, 0], d1[:, 1]) ** 3, 1e-300)


# ----------------------------------------------------------------------------- periodic spline


class PeriodicSpline:
    """C2 periodic cubic spline r(t) through the points of a closed loop (scipy's
    CubicSpline(bc_type="periodic") in plain numpy).

    knots: "chord" (t = cumulative chord length, m: the parameter is close to arc length),
    "uniform" (t = point index) or an explicit increasing array of M + 1 knots (the last one
    closes the loop). Evaluation wraps t periodically.
    """

    def __init__(self, xy, knots="chord"):
        if isinstance(knots, str):
            xy = _loop(xy)
            if knots == "chord":
                seg = np.hypot(*np.diff(np.concatenate([xy, xy[:1]]), axis=0).T)
                t = np.concatenate([[0.0], np.cumsum(seg)])
            elif knots == "uniform":
                t = np.arange(len(xy) + 1, dtype=np.float64)
            else:
                raise ValueError(f"knots must be 'chord', 'uniform' or an array, got {knots!r}")
        else:
            xy = np.asarray(xy, dtype=np.float64)
            t = np.asarray(knots, dtype=np.float64)
            if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 4 or t.shape != (len(xy) + 1,):
                raise ValueError(f"need (M >= 4, 2) points and M + 1 knots, got {xy.shape}, {t.shape}")
            if not np.all(np.diff(t) > 0):
                raise ValueError("spline knots must increase strictly")
        self.points = xy
        self.knots = t
        self.period = float(t[-1] - t[0])
        self._y = np.concatenate([xy, xy[:1]])
        h = np.diff(t)
        d = np.diff(self._y, axis=0) / h[:, None]  # (m, 2) slopes
        # h[i-1] M[i-1] + 2 (h[i-1] + h[i]) M[i] + h[i] M[i+1] = 6 (d[i] - d[i-1]), cyclic
        hp = np.roll(h, 1)
        self._m2 = _solve_cyclic(hp, 2.0 * (hp + h), h, 6.0 * (d - np.roll(d, 1, axis=0)))
        self._h = h

    def __call__(self, x, nu: int = 0) -> np.ndarray:
        """r(x) (nu = 0), r'(x) (1) or r''(x) (2) at parameters x (K,) -> (K, 2)."""
        t, y, h, m2 = self.knots, self._y, self._h, self._m2
        x = np.asarray(x, dtype=np.float64)
        out = (x < t[0]) | (x > t[-1])
        if np.any(out):
            x = np.where(out, t[0] + np.mod(x - t[0], self.period), x)
        m = len(h)
        i = np.clip(np.searchsorted(t, x, side="right") - 1, 0, m - 1)
        m0, m1 = m2[i], m2[(i + 1) % m]
        hi = h[i][:, None]
        a = (t[i + 1] - x)[:, None]
        b = (x - t[i])[:, None]
        if nu == 0:
            return (m0 * a**3 + m1 * b**3) / (6.0 * hi) + (y[i] / hi - m0 * hi / 6.0) * a + (
                y[i + 1] / hi - m1 * hi / 6.0) * b
        if nu == 1:
            return (m1 * b**2 - m0 * a**2) / (2.0 * hi) + (y[i + 1] - y[i]) / hi - (m1 - m0) * hi / 6.0
        if nu == 2:
            return (m0 * a + m1 * b) / hi
        raise ValueError(f"nu must be 0, 1 or 2, got {nu}")

    def heading(self, x) -> np.ndarray:
        """Heading (rad, in [-pi, pi]) of the direction of travel at parameters x."""
        d1 = self(x, 1)
        return np.arctan2(d1[:, 1], d1[:, 0])

    def curvature(self, x) -> np.ndarray:
        """Curvature (x'y'' - y'x'') / |r'|^3 (1/m, > 0 left) at parameters x."""
        return curvature_from_derivatives(self(x, 1), self(x, 2))

    def right_normals(self, x) -> np.ndarray:
        """Unit normals (K, 2) to the right of the direction of travel at parameters x."""
        d1 = self(x, 1)
        d1 = d1 / np.maximum(np.hypot(d1[:, 0], d1[:, 1]), 1e-300)[:, None]
        return np.stack([d1[:, 1], -d1[:, 0]], axis=1)

    def arc_table(self, samples_per_segment: int = 20) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), s (K,)): parameters and arc length (m) of a dense polyline on the spline
        (K = samples_per_segment * M + 1; s[-1] is the lap length)."""
        dense = np.linspace(self.knots[0], self.knots[-1], samples_per_segment * len(self.points) + 1)
        pts = self(dense)
        return dense, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])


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
    """Tridiagonal solve, one column of rhs at a time on Python floats (~10x faster than
    numpy row indexing for the few columns used here)."""
    m = len(diag)
    lo_l, dg_l, up_l = lo.tolist(), diag.tolist(), up.tolist()
    c = [0.0] * m
    c[0] = up_l[0] / dg_l[0]
    den = [dg_l[0]] + [0.0] * (m - 1)
    for i in range(1, m):
        den[i] = dg_l[i] - lo_l[i] * c[i - 1]
        c[i] = up_l[i] / den[i]
    out = np.empty((m, rhs.shape[1]), dtype=np.float64)
    for k in range(rhs.shape[1]):
        r = rhs[:, k].tolist()
        d = [0.0] * m
        d[0] = r[0] / dg_l[0]
        for i in range(1, m):
            d[i] = (r[i] - lo_l[i] * d[i - 1]) / den[i]
        for i in range(m - 2, -1, -1):
            d[i] -= c[i] * d[i + 1]
        out[:, k] = d
    return out


# ----------------------------------------------------------------------------- resampling


@dataclasses.dataclass(frozen=True)
class ArcSamples:
    """A closed spline sampled at n points evenly spaced in arc length.

    points (n, 2) m; t (n,) their spline parameters; length (m) the lap length; spline the
    PeriodicSpline; dense_t / dense_s the arc-length table (m) the samples were placed with.
    """

    points: np.ndarray
    t: np.ndarray
    length: float
    spline: PeriodicSpline
    dense_t: np.ndarray
    dense_s: np.ndarray

    @property
    def spacing(self) -> float:
        """Exact point spacing (m): length / n."""
        return self.length / len(self.points)

    @property
    def s(self) -> np.ndarray:
        """(n,) arc length (m) of each point from the first."""
        return np.arange(len(self.points)) * self.spacing

    @property
    def heading(self) -> np.ndarray:
        return self.spline.heading(self.t)

    @property
    def curvature(self) -> np.ndarray:
        return self.spline.curvature(self.t)

    @property
    def right_normals(self) -> np.ndarray:
        return self.spline.right_normals(self.t)

    def arc_at(self, t) -> np.ndarray:
        """Arc length (m) at spline parameters t (within one period)."""
        return np.interp(t, self.dense_t, self.dense_s)


def arc_resample(xy, n: int | None = None, spacing: float | None = None, *, knots="chord",
                 min_points: int = 4, samples_per_segment: int = 20) -> ArcSamples:
    """Sample the periodic cubic spline through a closed loop xy (M, 2) (or a PeriodicSpline)
    at n points, or at the spacing (m) nearest to `spacing` (n = max(round(L / spacing),
    min_points)), evenly spaced in arc length; the arc length comes from a dense polyline of
    samples_per_segment points per spline segment."""
    spl = xy if isinstance(xy, PeriodicSpline) else PeriodicSpline(xy, knots)
    if (n is None) == (spacing is None):
        raise ValueError("give exactly one of n and spacing")
    if spacing is not None and not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be positive and finite, got {spacing}")
    dense_t, dense_s = spl.arc_table(samples_per_segment)
    length = float(dense_s[-1])
    if spacing is not None:
        n = max(int(round(length / spacing)), min_points)
    if n < min_points:
        raise ValueError(f"n must be >= {min_points}, got {n}")
    t = np.interp(np.arange(n) * length / n, dense_s, dense_t)
    return ArcSamples(spl(t), t, length, spl, dense_t, dense_s)


def resample_closed(xy, n: int, return_knot_s: bool = False):
    """Resample a closed polyline (M, 2) (open form: last point != first) at n points evenly
    spaced in arc length: (points (n, 2) m, lap length m), plus the arc length of each kept
    input point (m) with `return_knot_s`.

    A periodic cubic spline through the input points (knots at chord lengths), arc length refined
    on a 20x dense evaluation. The env's tracks and the car runtime both resample with it, so a
    raceline CSV read on the car gives the env's line exactly.
    """
    if np.ndim(xy) != 2 or np.shape(xy)[1] != 2 or len(xy) < 4:
        raise ValueError(f"resample_closed needs (M >= 4, 2) points, got {np.shape(xy)}")
    if n < 4:
        raise ValueError(f"n must be >= 4, got {n}")
    r = arc_resample(xy, n=n)
    if return_knot_s:
        return r.points, r.length, r.arc_at(r.spline.knots[:-1])
    return r.points, r.length


def resample_polyline(xy, spacing: float, min_points: int = 8) -> np.ndarray:
    """Closed polyline (N, 2) -> points at equal arc length ~spacing (m) by linear interpolation
    (for raw, staircase-like loops where a spline would ring); n = max(round(L / spacing),
    min_points)."""
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be positive and finite, got {spacing}")
    xy = np.asarray(xy, dtype=np.float64)
    closed = np.vstack([xy, xy[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(closed, axis=0).T))])
    n = max(int(round(s[-1] / spacing)), min_points)
    sq = np.arange(n) * (s[-1] / n)
    return np.stack([np.interp(sq, s, closed[:, 0]), np.interp(sq, s, closed[:, 1])], axis=1)


def _knot_spline(xy, knots) -> PeriodicSpline:
    spl = PeriodicSpline(xy, knots)
    if len(spl.points) != len(xy):
        raise ValueError("the loop repeats a point; drop repeated points first")
    return spl


def right_normals(xy, knots="chord") -> np.ndarray:
    """Unit right normals (N, 2) at the points of a closed loop (from the periodic spline)."""
    spl = _knot_spline(xy, knots)
    return spl.right_normals(spl.knots[:-1])


def curvature(xy, method: str = "spline", knots="chord") -> np.ndarray:
    """Curvature (x'y'' - y'x'') / |r'|^3 (1/m, > 0 left) at the points of a closed loop.

    method "spline": the derivatives of the periodic cubic spline through the points (smooth
    lines: racelines, resampled centerlines). "diff": central differences of evenly spaced
    points (x' ~ (p+ - p-) / 2, x'' ~ p+ - 2p + p-; on a circle 2 / (r (1 + cos dtheta))): no
    overshoot where straights meet arcs, for checking sampled shapes against a radius bound.
    """
    if method == "diff":
        p = np.asarray(xy, dtype=np.float64)
        d1 = 0.5 * (np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0))
        return curvature_from_derivatives(d1, np.roll(p, -1, axis=0) - 2.0 * p + np.roll(p, 1, axis=0))
    if method != "spline":
        raise ValueError(f"method must be 'spline' or 'diff', got {method!r}")
    spl = _knot_spline(xy, knots)
    return spl.curvature(spl.knots[:-1])
