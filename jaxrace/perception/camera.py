"""Simulated camera opponent detector: pinhole projection of the opponent's 3-D box
into a RealSense D435 colour image, a noisy YOLO-like bounding box, the box-height range model
``d = a / (h + b) + c``, bearing from the box centre and a depth reading at the box centre.

Frames: base frame x forward, y left, z up [m]; the camera sits at ``mount = (x, y, z, yaw)``
looking along its own x axis (no pitch/roll). Pixel coordinates: u to the right, v down, origin
at the top-left corner; the principal point is the image centre. Opponent pose
``(x, y, yaw)`` [m, m, rad] in the base frame; its box spans ``z in [0, car_height]``.

The frame simulation is written once over an array namespace ``xp`` (:func:`simulate_frame`:
numpy on the car and in the study, jax.numpy under ``jit`` / ``vmap`` in the env; this module
never imports JAX), with its randomness passed in (:func:`draw_noise` draws it from a numpy
generator); :func:`simulate_detection` is its numpy view. The range-model fit is numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np

from jaxrace.geometry import ray_box, to_local, to_world
from jaxrace.vehicle import CAR_LENGTH, CAR_WIDTH

__all__ = [
    "CAMERA_NORMALS",
    "CAMERA_UNIFORMS",
    "CameraDetection",
    "CameraFrame",
    "CameraParams",
    "bbox_height",
    "bearing_from_bbox",
    "box_corners",
    "default_range_model",
    "depth_along_ray",
    "draw_noise",
    "fit_range_model",
    "focal_lengths",
    "project",
    "range_from_height",
    "simulate_detection",
    "simulate_frame",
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


def _corners(xp, pose, p: CameraParams):
    local = np.array([(sx * p.car_length / 2, sy * p.car_width / 2)
                      for sx in (-1, 1) for sy in (-1, 1) for _ in range(2)])
    xy = to_world(xp.asarray(local, dtype=pose.dtype), pose, xp)
    z = xp.asarray(np.tile([0.0, p.car_height], 4), dtype=pose.dtype)
    return xp.concatenate([xy, z[:, None]], axis=-1)


def box_corners(pose, p: CameraParams) -> np.ndarray:
    """The opponent box's 8 corners (8, 3) in the base frame."""
    return _corners(np, np.asarray(pose, float), p)


def _project(xp, P, p: CameraParams):
    mx, my, mz, myaw = p.mount
    q = to_local(P[:, :2], xp.asarray([mx, my, myaw], dtype=P.dtype), xp)
    fx, fy = focal_lengths(p)
    x = q[:, 0]
    xs = xp.where(x == 0, 1e-300 if P.dtype == np.float64 else 1e-30, x)
    return p.width / 2 - fx * q[:, 1] / xs, p.height / 2 - fy * (P[:, 2] - mz) / xs, x


def project(P, p: CameraParams):
    """Pixel coordinates ``(u, v)`` of base-frame points (N, 3) and their forward depth x_c."""
    return _project(np, np.asarray(P, float), p)


def _true_bbox(xp, pose, p: CameraParams):
    """Clipped box (4,) [px] and whether it is seen (see :func:`true_bbox`)."""
    u, v, xc = _project(xp, _corners(xp, pose, p), p)
    u0, u1 = xp.maximum(xp.min(u), 0.0), xp.minimum(xp.max(u), float(p.width))
    v0, v1 = xp.maximum(xp.min(v), 0.0), xp.minimum(xp.max(v), float(p.height))
    seen = xp.all(xc > 0.05) & ~(u1 - u0 < p.min_box_px) & ~(v1 - v0 < p.min_box_px)
    return xp.stack([u0, v0, u1, v1]), seen


def true_bbox(pose, p: CameraParams):
    """Noise-free box ``(u0, v0, u1, v1)`` [px] of the opponent clipped to the image, or None
    when it is (partly) behind the camera, outside the image or smaller than ``min_box_px``."""
    box, seen = _true_bbox(np, np.asarray(pose, float), p)
    return tuple(float(v) for v in box) if bool(seen) else None


def bbox_height(bbox) -> float:
    """Box height [px]."""
    return float(bbox[3] - bbox[1])


def _bearing(xp, bbox, p: CameraParams):
    fx, _ = focal_lengths(p)
    return xp.arctan((p.width / 2 - 0.5 * (bbox[0] + bbox[2])) / fx)


def bearing_from_bbox(bbox, p: CameraParams) -> float:
    """Bearing [rad] of the box centre in the camera frame (pinhole, left positive)."""
    return float(_bearing(np, np.asarray(bbox, float), p))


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


def _depth_along_ray(xp, pose, bearing, p: CameraParams):
    """(distance [m], hit) along the camera ray at ``bearing`` to the footprint's near face
    (slab test; see :func:`depth_along_ray`)."""
    mx, my, _, myaw = p.mount
    ang = myaw + bearing
    d = xp.stack([xp.cos(ang), xp.sin(ang)])
    heading = xp.stack([xp.cos(pose[2]), xp.sin(pose[2])])
    t_near, t_far = ray_box(xp.asarray([mx, my], dtype=pose.dtype), d, pose[:2], heading,
                            p.car_length, p.car_width, xp)
    return xp.where(t_near > 0, t_near, t_far), (t_near <= t_far) & (t_far >= 0)


def depth_along_ray(pose, bearing: float, p: CameraParams) -> float:
    """Distance [m] from the camera along the ground-plane ray at ``bearing`` (camera frame)
    to the opponent footprint's near face; NaN if the ray misses the car."""
    d, hit = _depth_along_ray(np, np.asarray(pose, float), np.float64(bearing), p)
    return float(d) if bool(hit) else math.nan


# pre-drawn randomness of one camera frame (numpy and JAX draw the same layout)
CAMERA_UNIFORMS = 7  # miss, false positive, its box (height, width, u0, v0), depth dropout
CAMERA_NORMALS = 6   # the 4 box edges, their common horizontal shift, the depth error


class CameraFrame(NamedTuple):
    """One simulated frame (fixed shapes): ``valid`` (a box was reported), ``bbox`` (4,) [px],
    ``r_yolo`` [m], ``bearing`` [rad], ``depth`` [m] (``r_yolo`` after a dropout) and
    ``false_positive``; the numbers are meaningless where not ``valid``."""

    valid: Any
    bbox: Any
    r_yolo: Any
    bearing: Any
    depth: Any
    false_positive: Any


def simulate_frame(xp, pose, p: CameraParams, abc, visible, uniform, normal) -> CameraFrame:
    """:func:`simulate_detection` over an array namespace ``xp`` (jittable), with its
    randomness given: ``uniform`` (CAMERA_UNIFORMS,) in [0, 1), ``normal`` (CAMERA_NORMALS,)
    standard normal; ``visible`` a bool (array)."""
    pose = xp.asarray(pose)
    box, seen = _true_bbox(xp, pose, p)
    det = visible & seen & (uniform[0] >= p.miss_prob)
    nb = box + p.pixel_sigma * normal[:4]
    shift = p.center_sigma * normal[4]
    u0, u2 = nb[0] + shift, nb[2] + shift
    nb = xp.stack([u0, nb[1], xp.maximum(u2, u0 + 1.0), xp.maximum(nb[3], nb[1] + 1.0)])
    fp = ~det & (uniform[1] < p.false_positive_rate)
    h = 10.0 + (0.5 * p.height - 10.0) * uniform[2]
    w = 10.0 + (0.5 * p.width - 10.0) * uniform[3]
    fu0 = (p.width - w) * uniform[4]
    fv0 = (p.height - h) * uniform[5]
    bbox = xp.where(det, nb, xp.stack([fu0, fv0, fu0 + w, fv0 + h]))
    a, b, c = abc
    r_yolo = a / (bbox[3] - bbox[1] + b) + c
    bearing = _bearing(xp, bbox, p)
    d, hit = _depth_along_ray(xp, pose, bearing, p)
    d_ok = ~fp & hit
    d = d + (p.depth_sigma0 + p.depth_sigma_r2 * d ** 2) * normal[5]
    depth = xp.where(d_ok & ~(uniform[6] < p.depth_dropout), d, r_yolo)
    return CameraFrame(det | fp, bbox, r_yolo, bearing, depth, fp)


def draw_noise(rng: np.random.Generator):
    """One frame's randomness from a numpy generator: ``(uniform, normal)``."""
    return rng.random(CAMERA_UNIFORMS), rng.standard_normal(CAMERA_NORMALS)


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
    occluded by a wall) leaves only the false positives. Draws :func:`draw_noise` from ``rng``
    and runs :func:`simulate_frame`.
    """
    abc = default_range_model(p) if abc is None else abc
    u, n = draw_noise(rng)
    f = simulate_frame(np, np.asarray(pose, float), p, abc, np.bool_(visible), u, n)
    if not bool(f.valid):
        return None
    return CameraDetection(tuple(float(v) for v in f.bbox), float(f.r_yolo), float(f.bearing),
                           float(f.depth), bool(f.false_positive))
