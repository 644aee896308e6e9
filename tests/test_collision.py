"""Collisions: footprint vs the distance field, separating axes between cars."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.sim.collision import (
    boxes_overlap,
    footprint_points,
    pairwise_collisions,
    wall_collision,
)
from jaxrace.tracks.maps import OccupancyMap, distance_field
from jaxrace.tracks.registry import TrackData, stack_tracks


def _room(size=10.0, res=0.05):
    n = round(size / res)
    free = np.ones((n, n), bool)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    free[100:102, 100:102] = False  # a 10 cm post at (5.0..5.1, 5.0..5.1)
    m = OccupancyMap(free, res, (0.0, 0.0, 0.0))
    line = np.zeros((8, 7))
    return stack_tracks([TrackData("room", m, distance_field(m), line, 1.0, np.zeros((4, 4)), line)])


def test_wall_collision_geometry():
    ts = _room()
    pts = jnp.asarray(footprint_points(0.58, 0.31, 0.05))
    hit = lambda x, y, yaw: bool(wall_collision(ts, jnp.int32(0), jnp.array([x, y, yaw]), pts))
    assert not hit(2.0, 2.0, 0.0)
    # the wall's inner face is at x = 0.05: the car's rear at x - 0.29
    assert not hit(0.05 + 0.29 + 0.06, 2.0, 0.0)
    assert hit(0.05 + 0.29 - 0.03, 2.0, 0.0)
    # side clearance uses the width, not the length
    assert not hit(2.0, 0.05 + 0.155 + 0.06, 0.0)
    assert hit(2.0, 0.05 + 0.155 - 0.03, 0.0)
    # the post is found under the car's long axis (not only on its outline)
    assert hit(5.05, 5.05, 0.0)
    assert hit(5.05 + 0.2, 5.05, 0.0)
    # rotation: a car across the wall at 90 degrees
    assert hit(2.0, 0.05 + 0.2, np.pi / 2) and not hit(2.0, 0.05 + 0.35, np.pi / 2)


def test_car_car_sat():
    a = jnp.array([0.0, 0.0, 0.0])
    assert bool(boxes_overlap(a, jnp.array([0.5, 0.0, 0.0]), 0.58, 0.31))
    assert not bool(boxes_overlap(a, jnp.array([0.6, 0.0, 0.0]), 0.58, 0.31))
    assert not bool(boxes_overlap(a, jnp.array([0.0, 0.32, 0.0]), 0.58, 0.31))
    # rotated: a box at 45 degrees whose corner just misses / touches the first box's front
    half_diag = np.hypot(0.29, 0.155)
    ang = np.arctan2(0.155, 0.29)
    far = 0.29 + half_diag * np.cos(np.pi / 4 - ang) + 0.01
    assert not bool(boxes_overlap(a, jnp.array([far + 0.02, 0.0, np.pi / 4]), 0.58, 0.31))
    assert bool(boxes_overlap(a, jnp.array([far - 0.05, 0.0, np.pi / 4]), 0.58, 0.31))
    poses = jnp.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.1], [5.0, 5.0, 0.0]])
    assert np.array_equal(np.asarray(pairwise_collisions(poses, 0.58, 0.31)), [True, True, False])
    assert pairwise_collisions(poses[:1], 0.58, 0.31).shape == (1,)


def test_batched():
    ts = _room()
    pts = jnp.asarray(footprint_points(0.58, 0.31, 0.05))
    poses = jnp.array([[2.0, 2.0, 0.0], [0.2, 2.0, 0.0], [5.05, 5.05, 1.0]])
    out = jax.vmap(lambda p: wall_collision(ts, jnp.int32(0), p, pts))(poses)
    assert np.array_equal(np.asarray(out), [False, True, True])
