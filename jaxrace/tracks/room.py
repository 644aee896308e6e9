"""Free room beside a line: the wall distance along the line's normal, on each side.

Marched through a track's distance field (bilinear, m), so it is the room a car has *sideways*
at each point, not the nearest wall in any direction (`TrackData.line`'s width column). The
passing bound (`jaxrace.tracks.passing`) and the observation's room slots (layout v2) read it.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

__all__ = ["MAX_REACH", "line_room", "side_room"]

MAX_REACH = 5.0  # m, farthest wall distance marched (wider counts as this)
_LIPSCHITZ = 1.5  # bound on the bilinear distance field's change per m (sqrt(2), with margin)


def side_room(sdf: np.ndarray, world_to_cell, xy: np.ndarray, normal: np.ndarray,
              step: float = 0.01, reach: float = MAX_REACH) -> np.ndarray:
    """Free distance (m) from each point `xy` (N, 2) to the wall along `normal` (N, 2, unit):
    the first of the distances 0, step, 2 step, ... below `reach` where the bilinear distance
    field `sdf` (H, W; m, > 0 free, cell centres at +0.5) is <= 0; `reach` (m) where none is.

    The march skips every grid distance the field proves free: the bilinear interpolation of a
    distance field changes by at most sqrt(2) per m, so no wall lies within v / sqrt(2) of a
    point reading v. It returns what a march over every multiple of `step` returns, in a
    handful of samples per point instead of up to reach / step."""
    if step <= 0:
        raise ValueError(f"step must be > 0 m, got {step}")
    if reach <= 0:
        raise ValueError(f"reach must be > 0 m, got {reach}")
    n_grid = len(np.arange(0.0, reach, step))
    out = np.full(len(xy), float(reach))
    k = np.zeros(len(xy), np.int64)  # grid index of each point's next sample
    live = np.flatnonzero(k < n_grid)
    while live.size:
        r = k[live] * step
        cr = world_to_cell(xy[live] + r[:, None] * normal[live]) - 0.5
        v = map_coordinates(sdf, [cr[:, 1], cr[:, 0]], order=1, mode="nearest")
        hit = v <= 0.0
        out[live[hit]] = r[hit]
        go = live[~hit]
        k[go] += np.maximum(np.floor(v[~hit] / (_LIPSCHITZ * step)).astype(np.int64), 1)
        live = go[k[go] < n_grid]
    return out


def line_room(sdf: np.ndarray, world_to_cell, xy: np.ndarray, psi: np.ndarray,
              step: float = 0.01, reach: float = MAX_REACH) -> np.ndarray:
    """(N, 2) free distance (m) [left, right] of a line's points `xy` (N, 2) with headings
    `psi` (N,) (rad), each capped at `reach`."""
    left = np.stack([-np.sin(psi), np.cos(psi)], axis=1)
    return np.stack([side_room(sdf, world_to_cell, xy, left, step, reach),
                     side_room(sdf, world_to_cell, xy, -left, step, reach)], axis=1)
