"""Collisions: car footprint vs the map's distance field, and car vs car by separating axes.

Wall test: points spaced at most one map cell apart along the car's outline (and its long axis)
are looked up in the distance field; the car hits a wall when any of them lies in a non-free
cell. This is a geometric test of the footprint itself, speed-independent, unlike f1tenth_gym's
instantaneous time-to-collision heuristic on the scan (ttc < 5 ms), which flags cars that merely
drive fast and close along a wall (f1tenth_gym issue #91) and uses half the wheelbase, not the
body length. Resolution: a wall closer than one cell to the outline may or may not count.
The test runs once per control step; at 0.05 s and <= 8 m/s the car moves < 0.4 m, less than
its 0.58 m length, so a thin wall cannot pass unseen between two checks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.tracks.registry import TrackSet, distance_at

__all__ = ["boxes_overlap", "corners", "footprint_points", "pairwise_collisions", "wall_collision"]


def footprint_points(length: float, width: float, spacing: float) -> np.ndarray:
    """(P, 2) sample points in the car frame: the outline at <= spacing, plus the long axis."""
    nl = max(int(np.ceil(length / spacing)), 1)
    nw = max(int(np.ceil(width / spacing)), 1)
    xs = np.linspace(-length / 2, length / 2, nl + 1)
    ys = np.linspace(-width / 2, width / 2, nw + 1)
    pts = [np.stack([xs, np.full_like(xs, -width / 2)], 1), np.stack([xs, np.full_like(xs, width / 2)], 1),
           np.stack([np.full_like(ys[1:-1], -length / 2), ys[1:-1]], 1),
           np.stack([np.full_like(ys[1:-1], length / 2), ys[1:-1]], 1),
           np.stack([xs[1:-1], np.zeros(nl - 1)], 1)]
    return np.concatenate(pts).astype(np.float32)


def corners(pose: jax.Array, length, width) -> jax.Array:
    """(4, 2) world corners of a box centred on pose [x, y, yaw]."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    hl, hw = 0.5 * length, 0.5 * width
    local = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]]) * jnp.stack([hl, hw])
    return pose[:2] + local @ jnp.array([[c, s], [-s, c]])


def wall_collision(ts: TrackSet, track_id: jax.Array, pose: jax.Array, points: jax.Array) -> jax.Array:
    """True when any footprint point (P, 2), car frame, of the car at pose lies in a non-free cell."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    world = pose[:2] + points @ jnp.array([[c, s], [-s, c]])
    return jnp.any(distance_at(ts, track_id, world) <= 0.0)


def boxes_overlap(pose_a: jax.Array, pose_b: jax.Array, length, width, length_b=None,
                  width_b=None) -> jax.Array:
    """Separating-axis test of two oriented boxes (m); True when they overlap.

    Box b has box a's size unless `length_b` / `width_b` are given.
    """
    length_b = length if length_b is None else length_b
    width_b = width if width_b is None else width_b
    ca, cb = corners(pose_a, length, width), corners(pose_b, length_b, width_b)
    axes = jnp.stack([
        jnp.stack([jnp.cos(pose_a[2]), jnp.sin(pose_a[2])]),
        jnp.stack([-jnp.sin(pose_a[2]), jnp.cos(pose_a[2])]),
        jnp.stack([jnp.cos(pose_b[2]), jnp.sin(pose_b[2])]),
        jnp.stack([-jnp.sin(pose_b[2]), jnp.cos(pose_b[2])]),
    ])
    pa, pb = ca @ axes.T, cb @ axes.T  # (4 corners, 4 axes)
    separated = (pa.max(0) < pb.min(0)) | (pb.max(0) < pa.min(0))
    return ~jnp.any(separated)


def pairwise_collisions(poses: jax.Array, length, width) -> jax.Array:
    """(A,) True for each car overlapping any other car; poses (A, 3), sizes scalar or (A,)."""
    a = poses.shape[0]
    if a < 2:
        return jnp.zeros((a,), bool)
    lengths = jnp.broadcast_to(jnp.asarray(length, poses.dtype), (a,))
    widths = jnp.broadcast_to(jnp.asarray(width, poses.dtype), (a,))
    pair = lambda p, l, w: jax.vmap(lambda q, lq, wq: boxes_overlap(p, q, l, w, lq, wq))(
        poses, lengths, widths)
    hit = jax.vmap(pair)(poses, lengths, widths)
    return jnp.any(hit & ~jnp.eye(a, dtype=bool), axis=1)
