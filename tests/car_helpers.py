"""Small numpy-made policy files and measurements for the car-runtime tests (no JAX needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxrace.observation import layout as OL

RADIUS = 6.0  # m, the circular raceline of the test policies
N_LINE = 256
ANGLE_MIN = -OL.FOV / 2
ANGLE_INC = OL.FOV / (OL.NUM_BEAMS_FULL - 1)
LIMITS = {"steer_max": 0.34, "speed_min": 0.0, "speed_max": 3.0}


def circle_line(radius: float = RADIUS, n: int = N_LINE):
    """(n, 2) points of a counter-clockwise circle and its polygon length (m)."""
    th = 2 * np.pi * np.arange(n) / n
    xy = radius * np.stack([np.cos(th), np.sin(th)], 1)
    return xy.astype(np.float32), float(n * 2 * radius * np.sin(np.pi / n))


def random_params(hidden=(32, 32), seed: int = 0, head_gain: float = 1.0) -> dict:
    """Flax-shaped actor params (numpy) of jaxrace.train.networks.ActorCritic."""
    rng = np.random.default_rng(seed)
    p, width = {}, OL.OBS_SIZE
    for i, h in enumerate(hidden):
        p[f"actor_{i}"] = {"kernel": (rng.normal(size=(width, h)) / np.sqrt(width))
                           .astype(np.float32), "bias": (0.1 * rng.normal(size=h))
                           .astype(np.float32)}
        width = h
    p["actor_out"] = {"kernel": (head_gain * rng.normal(size=(width, 2)) / np.sqrt(width))
                      .astype(np.float32), "bias": np.zeros(2, np.float32)}
    p["log_std"] = np.array([-0.5, -0.5], np.float32)
    return {"params": p}


def config_dict(hidden=(32, 32), activation="tanh", action_dist="gaussian") -> dict:
    return {"hidden": list(hidden), "activation": activation, "action_dist": action_dist,
            "norm_obs": True, "obs_clip": 10.0}


def write_policy(path, hidden=(32, 32), seed: int = 0, limits=None, head_gain: float = 1.0,
                 activation: str = "tanh") -> Path:
    """A valid policy file on the circle raceline (written with jaxrace.train.export)."""
    from jaxrace.train.export import export_arrays, save_policy

    rng = np.random.default_rng(seed + 1)
    mean = (0.1 * rng.normal(size=OL.OBS_SIZE)).astype(np.float32)
    var = rng.uniform(0.05, 1.5, OL.OBS_SIZE).astype(np.float32)
    xy, length = circle_line()
    arrays = export_arrays(random_params(hidden, seed, head_gain), mean, var,
                           config_dict(hidden, activation), dict(limits or LIMITS),
                           norm_eps=1e-8, raceline_xy=xy, raceline_length=length, track="circle")
    return save_policy(Path(path), arrays)


def rewrite_meta(src, dst, **changes) -> Path:
    """Copy a policy file with some meta entries replaced (dicts are merged one level)."""
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    for k, v in changes.items():
        meta[k] = dict(meta[k], **v) if isinstance(v, dict) and isinstance(meta.get(k), dict) \
            else v
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(dst, **arrays)
    return Path(dst)


def wall_scan(pose, radius_in: float = RADIUS - 1.1, radius_out: float = RADIUS + 1.1,
              opp=None):
    """(1080,) ranges (m) of an ideal LiDAR at pose [x, y, yaw] inside a circular corridor,
    with the opponent's body box (CAR_LENGTH x CAR_WIDTH at pose `opp`) if given."""
    x, y, yaw = pose
    ang = yaw + ANGLE_MIN + ANGLE_INC * np.arange(OL.NUM_BEAMS_FULL)
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    p = np.array([x, y])
    best = np.full(len(ang), np.inf)
    if opp is not None:
        best = np.minimum(best, _box_hits(p, d, opp))
    for r in (radius_in, radius_out):
        b = d @ p
        c = p @ p - r * r
        disc = b * b - c
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        for t in (-b - sq, -b + sq):
            hit = ok & (t > 1e-6)
            best = np.where(hit & (t < best), t, best)
    return np.minimum(best, 30.0)


def _box_hits(p, d, box_pose):
    """Ray parameters (m) where rays p + t d first hit the car box at box_pose (inf: miss)."""
    from jaxrace.vehicle import CAR_LENGTH, CAR_WIDTH

    bx, by, byaw = box_pose
    c, s = np.cos(byaw), np.sin(byaw)
    hl, hw = CAR_LENGTH / 2, CAR_WIDTH / 2
    corners = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]]) @ np.array(
        [[c, s], [-s, c]]) + [bx, by]
    best = np.full(len(d), np.inf)
    for k in range(4):
        a, e = corners[k], corners[(k + 1) % 4] - corners[k]
        den = d[:, 0] * e[1] - d[:, 1] * e[0]
        w = a - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[0] * e[1] - w[1] * e[0]) / den
            u = (w[0] * d[:, 1] - w[1] * d[:, 0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    return best


def camera_frame(ego, opp, camera_mount, depth_offset, range_model, t):
    """An ideal camera detection (controller.CameraDetection) of `opp` from `ego` (Odometry or
    [x, y, yaw]) for a camera at camera_mount (x, y, yaw) with the given range model."""
    from jaxrace.car.controller import CameraDetection
    from jaxrace.geometry import to_local

    mx, my, myaw = camera_mount
    rel = to_local(np.array([opp[0], opp[1]], float), np.array(ego[:3], float))
    dxy = rel - np.array([mx, my])
    r = float(np.hypot(*dxy))
    a, b, c = range_model
    return CameraDetection(float(np.arctan2(dxy[1], dxy[0]) - myaw), a / (r - c) - b,
                           r - depth_offset, t)
