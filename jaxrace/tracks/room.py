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


def side_room(sdf: np.ndarray, world_to_cell, xy: np.ndarray, normal: np.ndarray,
              step: float = 0.01, reach: float = MAX_REACH) -> np.ndarray:
    """Free distance (m) from each point `xy` (N, 2) to the wall along `normal` (N, 2, unit):
    the first distance where the bilinear distance field `sdf` (H, W; m, > 0 free, cell
    centres at +0.5) reaches 0, capped at `reach` (m)."""
    if step <= 0:
        raise ValueError(f"step must be > 0 m, got {step}")
    if reach <= 0:
        raise ValueError(f"reach must be > 0 m, got {reach}")
    out = np.full(len(xy), float(reach))
    open_ = np.ones(len(xy), bool)
    for r in np.arange(0.0, reach, step):
        cr = world_to_cell(xy + r * normal) - 0.5
        v = map_coordinates(sdf, [cr[:, 1], cr[:, 0]], order=1, mode="nearest")
        hit = open_ & (v <= 0.0)
        out[hit] = r
        open_ &= ~hit
        if not open_.any():
            break
    return out


def line_room(sdf: np.ndarray, world_to_cell, xy: np.ndarray, psi: np.ndarray,
              step: float = 0.01, reach: float = MAX_REACH) -> np.ndarray:
    """(N, 2) free distance (m) [left, right] of a line's points `xy` (N, 2) with headings
    `psi` (N,) (rad), each capped at `reach`."""
    left = np.stack([-np.sin(psi), np.cos(psi)], axis=1)
    return np.stack([side_room(sdf, world_to_cell, xy, left, step, reach),
                     side_room(sdf, world_to_cell, xy, -left, step, reach)], axis=1)
