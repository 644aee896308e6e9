"""Simulated camera opponent detector (numpy): pinhole projection of the opponent's 3-D box
into a RealSense D435 colour image, a noisy YOLO-like bounding box, the box-height range model
``d = a / (h + b) + c``, bearing from the box centre and a depth reading at the box centre.

Frames: base frame x forward, y left, z up [m]; the camera sits at ``mount = (x, y, z, yaw)``
looking along its own x axis (no pitch/roll). Pixel coordinates: u to the right, v down, origin
at the top-left corner; the principal point is the image centre. Opponent pose
``(x, y, yaw)`` [m, m, rad] in the base frame; its box spans ``z in [0, car_height]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from jaxrace.geometry import to_local, to_world
from jaxrace.vehicle import CAR_LENGTH, CAR_WIDTH

__all__ = [
    "CameraDetection",
    "CameraParams",
    "bbox_height",
    "bearing_from_bbox",
    "box_corners",
    "default_range_model",
    "depth_along_ray",
    "fit_range_model",
    "focal_lengths",
    "project",
    "range_from_height",
    "simulate_detection",
    "true_bbox",
]


@dataclass(frozen=True)
class CameraParams:
    """Camera and detector model. Lengths m, angles deg (FOV) / rad (mount yaw), pixels px."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 69.4
    vfov_deg: float = 42.5
    mount: tuple = (0.0, 0.0, 0.1, 0.0)  # camera (x, y, z, yaw) in the base frame
    car_length: float = CAR_LENGTH
    car_width: float = CAR_WIDTH
    car_height: float = 0.2
    pixel_sigma: float = 2.0             # std of each box edge [px]
    center_sigma: float = 0.0            # extra std of the box's horizontal position [px]
    miss_prob: float = 0.05              # probability that a visible car is not detected
    false_positive_rate: float = 0.02    # probability of a spurious box when none is detected
    depth_dropout: float = 0.1           # probability of no depth (the YOLO range is repeated)
    depth_sigma0: float = 0.005          # depth noise std = sigma0 + sigma_r2 d^2 [m]
    depth_sigma_r2: float = 0.004        # [1/m]
    min_box_px: float = 4.0              # smaller (clipped) boxes are not detected [px]

    def __post_init__(self):
        for name in ("miss_prob", "false_positive_rate", "depth_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"CameraParams.{name} must be a probability in [0, 1], got {v}")
        if not (0 < self.hfov_deg < 180 and 0 < self.vfov_deg < 180):
            raise ValueError("CameraParams FOVs must be in (0, 180) degrees")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("CameraParams image size must be positive")
        if self.pixel_sigma < 0 or self.center_sigma < 0:
            raise ValueError("CameraParams pixel_sigma and center_sigma must be >= 0")
        if len(self.mount) != 4:
            raise ValueError(f"CameraParams.mount must be (x, y, z, yaw), got {self.mount!r}")


@dataclass(frozen=True)
class CameraDetection:
    """One detected box ``bbox = (u0, v0, u1, v1)`` [px] with the derived YOLO range
    ``r_yolo`` [m], ``bearing`` [rad, camera frame, left positive] and ``depth`` [m] (equal to
    ``r_yolo`` when the depth reading dropped out, as in the real logs)."""

    bbox: tuple
    r_yolo: float
    bearing: float
    depth: float
    false_positive: bool = False


def focal_lengths(p: CameraParams) -> tuple:
    """Focal lengths ``(fx, fy)`` [px] from the image size and FOVs."""
    return (p.width / 2 / math.tan(math.radians(p.hfov_deg) / 2),
            p.height / 2 / math.tan(math.radians(p.vfov_deg) / 2))


def box_corners(pose, p: CameraParams) -> np.ndarray:
    """The opponent box's 8 corners (8, 3) in the base frame."""
    local = np.array([(sx * p.car_length / 2, sy * p.car_width / 2)
                      for sx in (-1, 1) for sy in (-1, 1) for _ in range(2)])
    xy = to_world(local, np.asarray(pose, float))
    return np.c_[xy, np.tile([0.0, p.car_height], 4)]


def _to_camera(P, p: CameraParams) -> np.ndarray:
    mx, my, mz, myaw = p.mount
    P = np.asarray(P, float)
    return np.c_[to_local(P[:, :2], np.array([mx, my, myaw])), P[:, 2] - mz]


def project(P, p: CameraParams):
    """Pixel coordinates ``(u, v)`` of base-frame points (N, 3) and their forward depth x_c."""
    q = _to_camera(P, p)
    fx, fy = focal_lengths(p)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = p.width / 2 - fx * q[:, 1] / q[:, 0]
        v = p.height / 2 - fy * q[:, 2] / q[:, 0]
    return u, v, q[:, 0]


def true_bbox(pose, p: CameraParams):
    """Noise-free box ``(u0, v0, u1, v1)`` [px] of the opponent clipped to the image, or None
    when it is (partly) behind the camera, outside the image or smaller than ``min_box_px``."""
    u, v, xc = project(box_corners(pose, p), p)
    if np.any(xc <= 0.05):
        return None
    u0, u1 = max(u.min(), 0.0), min(u.max(), float(p.width))
    v0, v1 = max(v.min(), 0.0), min(v.max(), float(p.height))
    if u1 - u0 < p.min_box_px or v1 - v0 < p.min_box_px:
        return None
    return (float(u0), float(v0), float(u1), float(v1))


def bbox_height(bbox) -> float:
    """Box height [px]."""
    return float(bbox[3] - bbox[1])


def bearing_from_bbox(bbox, p: CameraParams) -> float:
    """Bearing [rad] of the box centre in the camera frame (pinhole, left positive)."""
    fx, _ = focal_lengths(p)
    uc = 0.5 * (bbox[0] + bbox[2])
    return math.atan((p.width / 2 - uc) / fx)


def range_from_height(h, abc):
    """Distance [m] from box height ``h`` [px]: ``a / (h + b) + c``."""
    a, b, c = abc
    return a / (np.asarray(h, float) + b) + c


# bounds of the range-model fit: a >= 0, -0.9 h_min <= b <= 1e3 px, |c| <= 5 m
_RANGE_B_MAX = 1e3
_RANGE_C_MAX = 5.0


def _range_fit_ac(u, d):
    """Least squares ``(a, c)`` of ``d = a u + c`` with ``a >= 0``, ``|c| <= 5``: returns
    ``(sse, a, c)`` (the unconstrained solution, else the best on the bounds)."""
    um, dm = u.mean(), d.mean()
    suu = float(np.sum((u - um) ** 2))
    a = float(np.sum((u - um) * (d - dm))) / suu if suu > 0 else 0.0
    c = float(dm - a * um)
    if a >= 0.0 and abs(c) <= _RANGE_C_MAX:
        cands = [(a, c)]
    else:
        uu = float(u @ u)
        cands = [(0.0, float(np.clip(dm, -_RANGE_C_MAX, _RANGE_C_MAX)))]
        cands += [(max(0.0, float(u @ (d - cb)) / uu), cb) for cb in (-_RANGE_C_MAX,
                                                                        _RANGE_C_MAX)]
    best = None
    for a, c in cands:
        r = a * u + c - d
        sse = float(r @ r)
        if best is None or sse < best[0]:
            best = (sse, a, c)
    return best


def fit_range_model(heights, distances) -> tuple:
    """Least-squares ``(a, b, c)`` of ``d = a / (h + b) + c`` from (box height [px], true
    distance [m]) samples, within ``a >= 0``, ``-0.9 min(h) <= b <= 1000``, ``|c| <= 5``.
    Needs at least 3 samples with positive heights.

    numpy only (the car imports this module): for a fixed ``b`` the model is linear in
    ``(a, c)``, so ``b`` is found by a 1-D search (a grid dense near the pole ``b = -min(h)``,
    then golden-section between the best point's neighbours) over the best ``(a, c)``.
    """
    h = np.asarray(heights, float).ravel()
    d = np.asarray(distances, float).ravel()
    if h.shape != d.shape:
        raise ValueError(f"heights and distances differ in length ({h.size} vs {d.size})")
    ok = np.isfinite(h) & np.isfinite(d) & (h > 0)
    if ok.sum() < 3:
        raise ValueError(f"fit_range_model needs >= 3 valid (height, distance) samples, "
                         f"got {int(ok.sum())}")
    h, d = h[ok], d[ok]
    lo = -0.9 * h.min()
    sse = lambda b: _range_fit_ac(1.0 / (h + b), d)[0]
    grid = lo + np.geomspace(1e-3 * h.min(), _RANGE_B_MAX - lo, 400)
    grid[-1] = _RANGE_B_MAX
    k = int(np.argmin([sse(b) for b in grid]))
    x0 = grid[k - 1] if k else lo
    x1 = grid[k + 1] if k + 1 < len(grid) else _RANGE_B_MAX
    g = (math.sqrt(5.0) - 1.0) / 2.0
    p, q = x1 - g * (x1 - x0), x0 + g * (x1 - x0)
    fp, fq = sse(p), sse(q)
    for _ in range(200):
        if x1 - x0 < 1e-12 * max(1.0, abs(x0)):
            break
        if fp <= fq:
            x1, q, fq = q, p, fp
            p = x1 - g * (x1 - x0)
            fp = sse(p)
        else:
            x0, p, fp = p, q, fq
            q = x0 + g * (x1 - x0)
            fq = sse(q)
    b = p if fp <= fq else q
    _, a, c = _range_fit_ac(1.0 / (h + b), d)
    return (a, float(b), c)


@lru_cache(maxsize=8)
def default_range_model(p: CameraParams = CameraParams()) -> tuple:
    """``(a, b, c)`` fitted to noise-free boxes of a car 0.5-4 m straight ahead (the
    calibration a real detector would get from measured samples)."""
    d = np.linspace(0.5, 4.0, 36)
    hs, ds = [], []
    for yaw in (0.0, 0.8, 1.57):
        for x in d:
            b = true_bbox((x, 0.0, yaw), p)
            if b is not None:
                hs.append(bbox_height(b))
                ds.append(x)
    return fit_range_model(hs, ds)


def depth_along_ray(pose, bearing: float, p: CameraParams) -> float:
    """Distance [m] from the camera along the ground-plane ray at ``bearing`` (camera frame)
    to the opponent footprint's near face; NaN if the ray misses the car."""
    mx, my, _, myaw = p.mount
    a = myaw + bearing
    d = np.array([math.cos(a), math.sin(a)])
    pose = np.asarray(pose, float)
    ol = to_local(np.array([mx, my]), pose)  # the ray in the car frame
    dl = to_local(d, np.array([0.0, 0.0, pose[2]]))
    half = np.array([p.car_length / 2, p.car_width / 2])
    tmin, tmax = -math.inf, math.inf
    for k in range(2):  # slab intersection
        if abs(dl[k]) < 1e-12:
            if abs(ol[k]) > half[k]:
                return math.nan
            continue
        t1, t2 = (-half[k] - ol[k]) / dl[k], (half[k] - ol[k]) / dl[k]
        tmin, tmax = max(tmin, min(t1, t2)), min(tmax, max(t1, t2))
    if tmax < max(tmin, 0.0):
        return math.nan
    return float(tmin if tmin > 0 else tmax)


def simulate_detection(pose, p: CameraParams, rng: np.random.Generator, abc=None,
                       visible: bool = True):
    """One camera frame: the detection of the opponent at ``pose`` or None.

    The visible opponent is detected with probability ``1 - miss_prob``: its true box with
    ``pixel_sigma`` noise on each edge (and a common horizontal shift of ``center_sigma``),
    ``r_yolo`` from the height model ``abc`` (default
    :func:`default_range_model`), bearing from the box centre, depth along the bearing ray to
    the near face plus noise, replaced by ``r_yolo`` with probability ``depth_dropout``. With no
    detection, a false positive (random box) is returned with probability
    ``false_positive_rate`` (flagged ``false_positive``). ``visible=False`` (e.g. the car is
    occluded by a wall) leaves only the false positives.
    """
    abc = default_range_model(p) if abc is None else abc
    box = true_bbox(pose, p) if visible else None
    if box is not None and rng.random() >= p.miss_prob:
        nb = np.asarray(box) + p.pixel_sigma * rng.standard_normal(4)
        if p.center_sigma > 0:
            nb[[0, 2]] += p.center_sigma * rng.standard_normal()
        nb[2] = max(nb[2], nb[0] + 1.0)
        nb[3] = max(nb[3], nb[1] + 1.0)
        nb = tuple(float(v) for v in nb)
        fp = False
    elif rng.random() < p.false_positive_rate:
        h = rng.uniform(10.0, 0.5 * p.height)
        w = rng.uniform(10.0, 0.5 * p.width)
        u0 = rng.uniform(0.0, p.width - w)
        v0 = rng.uniform(0.0, p.height - h)
        nb, fp = (u0, v0, u0 + w, v0 + h), True
    else:
        return None
    r_yolo = float(range_from_height(bbox_height(nb), abc))
    bearing = bearing_from_bbox(nb, p)
    depth = math.nan if fp else depth_along_ray(pose, bearing, p)
    if math.isfinite(depth):
        depth += (p.depth_sigma0 + p.depth_sigma_r2 * depth ** 2) * rng.standard_normal()
    if not math.isfinite(depth) or rng.random() < p.depth_dropout:
        depth = r_yolo
    return CameraDetection(nb, r_yolo, bearing, float(depth), fp)
