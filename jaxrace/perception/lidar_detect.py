"""LiDAR opponent detector (numpy): scan -> points -> clusters -> L-shape boxes -> car centres.

Pipeline
--------
1. :func:`scan_to_points`: ranges (inf / NaN / <= 0 / outside [range_min, range_max] = no
   return) at angles ``angle_min + i * angle_increment`` [rad] -> points (x forward, y left) [m]
   in the LiDAR frame.
2. :func:`adaptive_breakpoints`: Borges & Aldon (2004) adaptive breakpoint detector. Walking the
   valid returns in angular order, a new cluster starts when the gap to the previous point exceeds
   ``D_max = r_prev sin(dphi) / sin(lambda - dphi) + 3 sigma_r`` (``dphi`` the angle between the
   two returns, so missing returns widen the threshold). Defaults are for 1:10 cars
   (lambda = 10 deg, sigma_r = 0.01 m).
3. :func:`lshape_fit`: Zhang et al. (2017) search-based rectangle fit: theta over [0, pi/2) in
   steps of ``dtheta`` (optionally refined around the best), scored by the ``"area"``,
   ``"closeness"`` or ``"variance"`` criterion. For closeness and variance each point's distance
   to an axis is taken to the *whole side* (min edge or max edge) whose distance vector has the
   smaller norm, as in the paper's pseudo-code; ``d0`` floors the closeness distances.
4. :func:`car_centre`: the visible L only covers the near sides; with the known car size
   (jaxrace.vehicle's, 0.58 x 0.31 m) each axis is extended away from the sensor to give the
   box centre and yaw (yaw modulo pi).
5. :func:`detect_cars`: keeps clusters whose visible extent fits a car (walls and other long
   straight clusters are rejected) and returns candidate centres for the tracker's gating.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxrace.vehicle import CAR_LENGTH, CAR_WIDTH

__all__ = [
    "CRITERIA",
    "Box",
    "Detection",
    "DetectorParams",
    "adaptive_breakpoints",
    "car_centre",
    "detect_cars",
    "lshape_fit",
    "scan_to_points",
]

CRITERIA = ("area", "closeness", "variance")


@dataclass(frozen=True)
class DetectorParams:
    """Detector settings (1:10 scale defaults). Lengths in m, angles in degrees where noted."""

    range_min: float = 0.05
    range_max: float = 10.0
    lambda_deg: float = 10.0       # smallest reliable incidence angle (breakpoint detector)
    sigma_r: float = 0.01          # range noise [m] (breakpoint detector)
    min_points: int = 5            # smaller clusters are dropped
    criterion: str = "variance"    # L-shape criterion: area | closeness | variance
    dtheta_deg: float = 1.0        # L-shape search step
    refine: bool = True            # second pass around the best angle at dtheta / 10
    d0: float = 0.01               # closeness floor [m]
    car_length: float = CAR_LENGTH
    car_width: float = CAR_WIDTH
    size_tol: float = 0.12         # allowed excess of the visible extent over the car size [m]
    min_extent: float = 0.08       # clusters whose longest visible side is shorter are dropped [m]
    max_missing: int | None = None  # more consecutive no-return beams always break a cluster

    def __post_init__(self):
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {self.criterion!r}")
        if not 0 < self.lambda_deg < 90:
            raise ValueError(f"lambda_deg must be in (0, 90), got {self.lambda_deg}")
        if not (self.dtheta_deg > 0 and self.car_length >= self.car_width > 0):
            raise ValueError("need dtheta_deg > 0 and car_length >= car_width > 0")
        if self.min_points < 2:
            raise ValueError(f"min_points must be >= 2, got {self.min_points}")
        if self.max_missing is not None and self.max_missing < 0:
            raise ValueError(f"max_missing must be None or >= 0, got {self.max_missing}")


@dataclass(frozen=True)
class Box:
    """Rectangle fitted to a cluster: axis angle ``theta`` in [0, pi/2) [rad], unit axes
    ``e1 = (cos, sin)`` and ``e2 = (-sin, cos)``, extents ``c1 = (min, max)`` and
    ``c2 = (min, max)`` of the points along them [m], ``corners`` (4, 2), criterion ``score``."""

    theta: float
    c1: tuple
    c2: tuple
    corners: np.ndarray
    score: float

    @property
    def extents(self) -> tuple:
        return (self.c1[1] - self.c1[0], self.c2[1] - self.c2[0])


@dataclass(frozen=True)
class Detection:
    """A car candidate: ``centre`` (x, y) [m] and ``yaw`` (modulo pi) [rad] in the LiDAR frame,
    the fitted ``box``, and the cluster's ``points`` (M, 2)."""

    centre: np.ndarray
    yaw: float
    box: Box
    points: np.ndarray


def scan_to_points(ranges, angle_min: float, angle_increment: float,
                   range_min: float = 0.0, range_max: float = math.inf):
    """Valid returns of a scan as ``(points (M, 2), angles (M,), index (M,))``."""
    r = np.asarray(ranges, dtype=float)
    if r.ndim != 1:
        raise ValueError(f"ranges must be 1-D, got shape {r.shape}")
    if not (np.isfinite(angle_increment) and angle_increment > 0):
        raise ValueError(f"angle_increment must be > 0 [rad], got {angle_increment}")
    a = angle_min + angle_increment * np.arange(len(r))
    ok = np.isfinite(r) & (r > 0) & (r >= range_min) & (r <= range_max)
    idx = np.flatnonzero(ok)
    pts = np.c_[r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])]
    return pts, a[ok], idx


def adaptive_breakpoints(points, angles, lambda_deg: float = 10.0, sigma_r: float = 0.01,
                         index=None, max_missing: int | None = None):
    """Cluster labels (M,) for points in angular order (Borges & Aldon adaptive breakpoints).

    With beam ``index`` (M,) and ``max_missing``, more than ``max_missing`` no-return beams
    between two returns always start a new cluster (free space was seen between them; without
    this, a far return next to a run of out-of-range beams widens the threshold enough to
    bridge to a near object)."""
    pts = np.asarray(points, dtype=float)
    n = len(pts)
    if n == 0:
        return np.zeros(0, dtype=int)
    lam = math.radians(lambda_deg)
    dphi = np.abs(np.diff(angles))
    r_prev = np.hypot(pts[:-1, 0], pts[:-1, 1])
    gap = np.hypot(*(pts[1:] - pts[:-1]).T)
    denom = np.sin(lam - dphi)
    dmax = np.where(denom > 1e-6, r_prev * np.sin(dphi) / np.maximum(denom, 1e-6), np.inf)
    dmax = np.where(dphi < lam, dmax, 0.0) + 3.0 * sigma_r  # beyond lambda: always break
    brk = gap > dmax
    if index is not None and max_missing is not None:
        brk |= np.diff(np.asarray(index)) > max_missing + 1
    return np.concatenate([[0], np.cumsum(brk)]).astype(int)


def _edge_dist(c):
    """Per point distance (T, M) to the min or the max edge, whichever whole side is closer."""
    dmin = c - c.min(axis=1, keepdims=True)
    dmax = c.max(axis=1, keepdims=True) - c
    use_min = np.linalg.norm(dmin, axis=1) < np.linalg.norm(dmax, axis=1)
    return np.where(use_min[:, None], dmin, dmax)


def _scores(pts, thetas, criterion, d0):
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    C1 = c * pts[None, :, 0] + s * pts[None, :, 1]
    C2 = -s * pts[None, :, 0] + c * pts[None, :, 1]
    if criterion == "area":
        return -(np.ptp(C1, axis=1) * np.ptp(C2, axis=1))
    D1, D2 = _edge_dist(C1), _edge_dist(C2)
    if criterion == "closeness":
        return np.sum(1.0 / np.maximum(np.minimum(D1, D2), d0), axis=1)
    # variance: points split by which edge is nearer
    m1 = D1 < D2
    m2 = ~m1

    def _var(D, m):
        cnt = m.sum(axis=1)
        mu = np.where(cnt > 0, (D * m).sum(axis=1) / np.maximum(cnt, 1), 0.0)
        v = (((D - mu[:, None]) ** 2) * m).sum(axis=1) / np.maximum(cnt, 1)
        return np.where(cnt > 0, v, 0.0)

    return -(_var(D1, m1) + _var(D2, m2))


def lshape_fit(points, criterion: str = "variance", dtheta_deg: float = 1.0,
               d0: float = 0.01, refine: bool = True) -> Box:
    """Zhang et al. (2017) rectangle fit of a cluster (M >= 2 points, (M, 2)) [m]."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise ValueError(f"lshape_fit needs (M >= 2, 2) points, got shape {pts.shape}")
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    step = math.radians(dtheta_deg)
    thetas = np.arange(0.0, math.pi / 2 - 1e-12, step)
    sc = _scores(pts, thetas, criterion, d0)
    best = thetas[int(np.argmax(sc))]
    if refine:
        fine = (best + np.linspace(-step, step, 21)) % (math.pi / 2)
        scf = _scores(pts, fine, criterion, d0)
        best = fine[int(np.argmax(scf))]
    th = float(best)
    e1 = np.array([math.cos(th), math.sin(th)])
    e2 = np.array([-math.sin(th), math.cos(th)])
    C1, C2 = pts @ e1, pts @ e2
    c1 = (float(C1.min()), float(C1.max()))
    c2 = (float(C2.min()), float(C2.max()))
    corners = np.array([a * e1 + b * e2 for a, b in
                        ((c1[0], c2[0]), (c1[1], c2[0]), (c1[1], c2[1]), (c1[0], c2[1]))])
    score = float(_scores(pts, np.array([th]), criterion, d0)[0])
    return Box(th, c1, c2, corners, score)


def car_centre(box: Box, car_length: float = CAR_LENGTH, car_width: float = CAR_WIDTH,
               sensor=(0.0, 0.0)):
    """Centre (2,) [m] and yaw (mod pi) [rad] of a car of known size from its visible box.

    The axis whose visible extent exceeds the car width (plus a 2 cm margin) carries the
    length; otherwise only one face is seen and the longer visible extent is the width (the
    length then runs away from the sensor). Along each axis the hidden far side lies away from
    the sensor: centre = near edge + size / 2, or the middle of the visible extent when the
    sensor lies within it (face seen head-on) or the extent already reaches the size.
    """
    ext = box.extents
    e1 = np.array([math.cos(box.theta), math.sin(box.theta)])
    e2 = np.array([-math.sin(box.theta), math.cos(box.theta)])
    if max(ext) > car_width + 0.02:
        long_axis = 0 if ext[0] >= ext[1] else 1
    else:
        long_axis = 1 if ext[0] >= ext[1] else 0
    size = [car_width, car_width]
    size[long_axis] = car_length
    s = np.asarray(sensor, dtype=float)
    cc = []
    for e, (lo, hi), d in ((e1, box.c1, size[0]), (e2, box.c2, size[1])):
        sp = float(s @ e)
        if hi - lo >= d or lo <= sp <= hi:
            cc.append(0.5 * (lo + hi))
        elif sp < lo:
            cc.append(lo + 0.5 * d)
        else:
            cc.append(hi - 0.5 * d)
    centre = cc[0] * e1 + cc[1] * e2
    yaw = box.theta + (0.0 if long_axis == 0 else math.pi / 2)
    yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2
    return centre, yaw


def detect_cars(ranges, angle_min: float, angle_increment: float,
                params: DetectorParams = DetectorParams()) -> list:
    """Car candidates in a scan, nearest first: list of :class:`Detection` (LiDAR frame).

    A cluster is kept if it has ``min_points`` returns and its fitted box fits a car:
    longest visible side in [min_extent, car_length + size_tol] and shortest side at most
    ``car_width + size_tol`` (or ``car_length + size_tol`` when the longer side is a width).
    """
    p = params
    pts, ang, idx = scan_to_points(ranges, angle_min, angle_increment, p.range_min, p.range_max)
    labels = adaptive_breakpoints(pts, ang, p.lambda_deg, p.sigma_r, idx, p.max_missing)
    out = []
    # any rectangle holding a cluster is at least as long (diagonal) as the cluster's spread
    # from its first point, so clusters spreading beyond the largest car-sized box's diagonal
    # can be dropped before the (costly) L-shape fit without changing the result
    diag = math.hypot(p.car_length + p.size_tol, p.car_width + p.size_tol)
    for k in np.unique(labels):
        cp = pts[labels == k]
        if len(cp) < p.min_points:
            continue
        if np.max(np.hypot(*(cp - cp[0]).T)) > diag + 1e-9:
            continue
        box = lshape_fit(cp, p.criterion, p.dtheta_deg, p.d0, p.refine)
        lo, hi = sorted(box.extents)
        if hi < p.min_extent or hi > p.car_length + p.size_tol:
            continue
        if lo > p.car_width + p.size_tol:
            continue
        centre, yaw = car_centre(box, p.car_length, p.car_width)
        out.append(Detection(centre, yaw, box, cp))
    out.sort(key=lambda d: float(np.hypot(*d.centre)))
    return out
