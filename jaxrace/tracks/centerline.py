"""Track centerline and widths from an occupancy map alone (host side, numpy/scipy/skimage).

Method (`extract_centerline`):
1. Free cells are split into 4-connected components. A component that touches the image
   border is unbounded (on the thin-walled f1tenth_racetracks maps the region outside the
   walls is free too) and is used only if no bounded one has a loop.
2. A component has a loop if it has a hole (an enclosed non-free region). The component
   with the largest hole is the track; the hole is the infield / the central block of an
   indoor loop (side rooms are spurs or hang off the main loop).
3. The component is skeletonised, spurs are peeled off, and the face of the skeleton that
   holds the largest hole is flood-filled. Its outer contour runs along the skeleton loop
   nearest to the hole, i.e. the medial line of the corridor around it.
4. That contour is smoothed with a circular Gaussian (the seam is treated like any other
   point), resampled at a fixed spacing, moved towards the middle between the walls once
   (a smoothed, bounded shift), oriented (counter-clockwise unless `direction` says
   otherwise) and started at the point nearest `start_xy`.
5. Widths are measured along the right / left normal to the first non-free cell
   (distance to that cell's edge), capped at 1.5 x their median over +-3 m of loop and at
   twice the distance to the nearest wall, so that doorways and side rooms do not produce
   width spikes.
Gaps narrower than `min_passage` (0.5 m) are closed and specks smaller than `min_hole`
(0.1 m^2) are filled first, so SLAM clutter neither splits the corridor nor bends the loop.

Output: (N, 4) [x, y, w_right, w_left] in metres, an open loop (first point not repeated),
right / left as seen in the driving direction (the centerline CSV convention).
"""

from __future__ import annotations

import numpy as np

from jaxrace.curves import loop_length, resample_polyline, right_normals, signed_area

from .maps import OccupancyMap

__all__ = ["CenterlineError", "extract_centerline"]


class CenterlineError(ValueError):
    """No closed track loop can be found in the map (or the input is unusable)."""


def _components(free: np.ndarray):
    from scipy.ndimage import find_objects, label

    lab, n = label(free)  # default structure: 4-connectivity
    return lab, n, find_objects(lab)


def _holes(mask: np.ndarray):
    """Label image of the holes of `mask` (enclosed False regions) and their sizes."""
    from scipy.ndimage import label

    pad = np.pad(~mask, 1, constant_values=True)
    lab, n = label(pad, structure=np.ones((3, 3), bool))  # 8-conn so diagonal gaps don't split
    outside = np.unique(np.r_[lab[0], lab[-1], lab[:, 0], lab[:, -1]])
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    sizes[outside] = 0
    sizes[0] = 0
    return lab[1:-1, 1:-1], sizes


def _prune_spurs(skel: np.ndarray) -> np.ndarray:
    """Peel end points (<= 1 neighbour, 8-connectivity) until only cycles and their links remain."""
    from scipy.ndimage import convolve

    sk = skel.copy()
    kern = np.ones((3, 3), np.int32)
    kern[1, 1] = 0
    nb = convolve(sk.astype(np.int32), kern, mode="constant") * sk
    h, w = sk.shape
    stack = list(zip(*np.nonzero(sk & (nb <= 1))))
    offs = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    while stack:
        r, c = stack.pop()
        if not sk[r, c]:
            continue
        sk[r, c] = False
        for dr, dc in offs:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and sk[rr, cc]:
                nb[rr, cc] -= 1
                if nb[rr, cc] <= 1:
                    stack.append((rr, cc))
    return sk


def _loop_in_component(comp: np.ndarray, hole_lab: np.ndarray, hole_id: int):
    """Medial loop (K, 2) in (row, col) cell-centre coordinates of the component crop."""
    from scipy.ndimage import label
    from skimage.measure import find_contours
    from skimage.morphology import skeletonize

    skel = _prune_spurs(skeletonize(comp))
    if not skel.any():
        return None
    faces, _ = label(np.pad(~skel, 1, constant_values=True))  # 4-conn: 8-conn skeleton blocks it
    faces = faces[1:-1, 1:-1]
    hr, hc = np.argwhere(hole_lab == hole_id)[0]
    fid = faces[hr, hc]
    face = faces == fid
    if face[0].any() or face[-1].any() or face[:, 0].any() or face[:, -1].any():
        return None  # the skeleton does not close around the hole
    contours = find_contours(np.pad(face, 1).astype(np.float32), 0.5)
    if not contours:
        return None
    best = max(contours, key=lambda c: abs(signed_area(c)))
    if len(best) < 8:
        return None
    loop = best[:-1] - 1.0 if np.allclose(best[0], best[-1]) else best - 1.0
    return loop


def _keep_component_at(mask: np.ndarray, loop_rc: np.ndarray) -> np.ndarray:
    """The 4-connected component of mask that holds most of the loop's cells."""
    from scipy.ndimage import label

    lab, _ = label(mask)
    rc = np.clip(np.round(loop_rc).astype(int), 0, np.array(mask.shape) - 1)
    ids = lab[rc[:, 0], rc[:, 1]]
    ids = ids[ids > 0]
    if ids.size == 0:
        return mask
    return lab == np.bincount(ids).argmax()


def _march(free: np.ndarray, m: OccupancyMap, pts: np.ndarray, dirs: np.ndarray, reach: float):
    """Distance [m] along unit rays to the edge of the first non-free cell (capped at reach)."""
    step = m.resolution / 4.0
    s = np.arange(step, reach + step, step)
    q = pts[:, None, :] + s[None, :, None] * dirs[:, None, :]
    cr = np.floor(m.world_to_cell(q)).astype(np.int64)
    h, w = free.shape
    inside = (cr[..., 0] >= 0) & (cr[..., 0] < w) & (cr[..., 1] >= 0) & (cr[..., 1] < h)
    ok = np.zeros(cr.shape[:-1], bool)
    ok[inside] = free[cr[..., 1][inside], cr[..., 0][inside]]
    first = np.where(ok.all(axis=1), len(s), np.argmin(ok, axis=1))
    return np.where(first >= len(s), reach, s[np.minimum(first, len(s) - 1)] - 0.5 * step)


def _circular_median(x: np.ndarray, win: int) -> np.ndarray:
    from scipy.ndimage import median_filter

    return median_filter(x, size=max(win, 1), mode="wrap")


def extract_centerline(m: OccupancyMap, spacing: float = 0.1, *, direction: str | None = None,
                       start_xy=(0.0, 0.0), smooth: float = 0.3, width_cap: float = 1.5,
                       min_area: float = 1.0, min_hole: float = 0.1,
                       min_passage: float = 0.5, recentre: int = 1) -> np.ndarray:
    """Centerline (N, 4) [x, y, w_right, w_left] [m] of the main track loop of an occupancy map.

    spacing [m]: point spacing of the output (exactly L / round(L / spacing)).
    direction: None or "ccw" -> counter-clockwise, "cw" -> clockwise driving direction.
    start_xy (x, y) [m]: the loop starts at its point nearest to this.
    smooth [m]: standard deviation of the circular Gaussian smoothing along the loop.
    width_cap: widths are capped at width_cap x their median over +-3 m of loop and at twice
    the distance to the nearest wall (doorways, side rooms).
    min_area [m^2]: free components smaller than this are ignored; min_hole [m^2]: obstacles
    smaller than this inside the track (map noise) are ignored (filled) for the loop and widths.
    min_passage [m]: gaps narrower than this are treated as closed when looking for the loop
    (the loop runs on cells at least min_passage/2 from a wall); widths use the full map.
    recentre: passes that move the loop towards the middle between its walls (smoothed).
    Raises CenterlineError when no free component holds a closed loop.
    """
    from scipy.ndimage import gaussian_filter1d

    if not isinstance(m, OccupancyMap):
        raise CenterlineError(f"expected an OccupancyMap, got {type(m).__name__}")
    if direction not in (None, "ccw", "cw"):
        raise CenterlineError(f"direction must be None, 'ccw' or 'cw', got {direction!r}")
    if not (np.isfinite(spacing) and spacing > 0):
        raise CenterlineError(f"spacing must be positive, got {spacing}")
    from scipy.ndimage import distance_transform_edt

    edt_full = distance_transform_edt(m.free) * m.resolution
    # cells a car can pass: gaps narrower than min_passage close up (SLAM clutter, door jambs)
    free = edt_full > 0.5 * min_passage if min_passage > 0 else m.free
    lab, _, slices = _components(free)
    h, w = free.shape
    min_px = max(int(min_area / m.resolution**2), 16)
    min_hole_px = max(int(min_hole / m.resolution**2), 1)
    cands = []
    for i, sl in enumerate(slices, start=1):
        if sl is None:
            continue
        comp = lab[sl] == i
        area = int(comp.sum())
        if area < min_px:
            continue
        border = sl[0].start == 0 or sl[1].start == 0 or sl[0].stop == h or sl[1].stop == w
        hole_lab, sizes = _holes(comp)
        small = (sizes > 0) & (sizes < min_hole_px)
        if small.any():  # fill specks (SLAM noise) so the skeleton and the widths ignore them
            comp = comp | small[hole_lab]
            sizes[small] = 0
        if sizes.max(initial=0) == 0:
            continue
        cands.append((border, -int(sizes.max()), i, sl, comp, hole_lab, int(np.argmax(sizes))))
    if not cands:
        raise CenterlineError(
            f"map {m.yaml_path or ''}: no free region encloses an obstacle, so there is no closed "
            "track loop (an open corridor or a single room?)")
    cands.sort(key=lambda c: (c[0], c[1]))
    loop_rc = None
    for _border, _, _i, sl, comp, hole_lab, hole_id in cands:
        loop_rc = _loop_in_component(comp, hole_lab, hole_id)
        if loop_rc is not None:
            loop_rc = loop_rc + np.array([sl[0].start, sl[1].start])
            # widths on the full free space of this region (grown back by the erosion depth),
            # with the filled specks kept filled
            mask = np.zeros_like(free)
            mask[sl] = comp
            if min_passage > 0:
                g = int(np.ceil(0.5 * min_passage / m.resolution)) + 2
                r0, r1 = max(sl[0].start - g, 0), min(sl[0].stop + g, h)
                c0, c1 = max(sl[1].start - g, 0), min(sl[1].stop + g, w)
                win = (slice(r0, r1), slice(c0, c1))
                sub = mask[win]
                grown = distance_transform_edt(~sub) * m.resolution <= 0.5 * min_passage + m.resolution
                specks = sub & ~free[win]
                sub = _keep_component_at((grown & m.free[win]) | specks, loop_rc - np.array([r0, c0]))
                mask = np.zeros_like(free)
                mask[win] = sub
            break
    if loop_rc is None:
        raise CenterlineError(f"map {m.yaml_path or ''}: the skeleton of the free space has no closed loop")
    # (row, col) cell-centre coordinates -> world
    xy = m.cell_to_world(np.stack([loop_rc[:, 1] + 0.5, loop_rc[:, 0] + 0.5], axis=1))
    fine = resample_polyline(xy, 0.5 * m.resolution)
    if smooth > 0:
        sig = smooth / (loop_length(fine) / len(fine))
        fine = np.stack([gaussian_filter1d(fine[:, k], sig, mode="wrap") for k in (0, 1)], axis=1)
    want_ccw = direction != "cw"
    if (signed_area(fine) > 0) != want_ccw:
        fine = fine[::-1]
    from scipy.ndimage import map_coordinates

    edt = edt_full  # distance to the nearest wall of the full map (specks count: conservative)
    reach = float(3.0 * edt[mask].max() + 0.5)

    def widths(pts):
        right = right_normals(pts)
        w_r = _march(mask, m, pts, right, reach)
        w_l = _march(mask, m, pts, -right, reach)
        if width_cap and width_cap > 0:
            win = int(round(6.0 / (loop_length(pts) / len(pts)))) | 1
            cr = m.world_to_cell(pts) - 0.5
            near = map_coordinates(edt, [cr[:, 1], cr[:, 0]], order=1)
            w_r = np.minimum.reduce([w_r, width_cap * _circular_median(w_r, win), 2.0 * near])
            w_l = np.minimum.reduce([w_l, width_cap * _circular_median(w_l, win), 2.0 * near])
        return right, w_r, w_l

    pts = resample_polyline(fine, spacing)
    for _ in range(recentre):
        # move to the middle of the (robust) walls; the shift is smoothed and kept small
        right, w_r, w_l = widths(pts)
        shift = 0.5 * (w_r - w_l)
        sig = max(smooth, 0.3, float(np.median(w_r + w_l))) / (loop_length(pts) / len(pts))
        shift = gaussian_filter1d(shift, sig, mode="wrap")
        shift = np.clip(shift, -0.25 * np.minimum(w_r, w_l), 0.25 * np.minimum(w_r, w_l))
        pts = resample_polyline(pts + shift[:, None] * right, spacing)
    if start_xy is not None:
        j = int(np.argmin(np.hypot(*(pts - np.asarray(start_xy, dtype=np.float64)).T)))
        pts = np.roll(pts, -j, axis=0)
    right, w_r, w_l = widths(pts)
    if np.any(w_r <= 0) or np.any(w_l <= 0):
        raise CenterlineError(f"map {m.yaml_path or ''}: the extracted loop touches a wall")
    return np.column_stack([pts, w_r, w_l])
