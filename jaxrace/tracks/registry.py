"""Tracks as device pytrees: distance field + raceline, stacked so that one batch holds many tracks.

A `TrackSet` always carries a leading track axis T (T = 1 for a single track). Jitted code never
slices the big arrays per env (that would copy a whole map per env under vmap); it indexes them
with a per-env `track_id` instead:

- `sdf` (total cells,) float32: every track's distance field (m) with a one-cell border of zeros,
  packed back to back (no padding to the largest map). Track k's (h, w) = `sdf_shape[k]` grid
  (border included) starts at `sdf_offset[k]`, row-major, so cell (row, col) is
  `sdf[sdf_offset[k] + row * w + col]`; a point outside the map is clamped to the track's own
  border cells and reads as an obstacle.
- raceline arrays (T, N, ...): the reference line resampled to N points evenly spaced in arc
  length (spacing `ds` = lap length / N differs per track), so tracks of any length stack.

Host-side loading (`load_track`) resolves a name from the registry in the package's `tracks/data/`
folder, or any F1TENTH map yaml; a missing centerline or raceline is generated and cached.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxrace.curves import PeriodicSpline, lap_time, resample_closed
from jaxrace.tracks import cache_root
from jaxrace.tracks.formats import (
    read_centerline_csv,
    read_raceline_csv,
    write_centerline_csv,
    write_raceline_csv,
)
from jaxrace.tracks.maps import MapError, OccupancyMap, distance_field, load_map
from jaxrace.tracks.room import line_room

__all__ = [
    "DEFAULT_TRACK",
    "TRACKS_DIR",
    "TrackData",
    "TrackSet",
    "available_tracks",
    "distance_at",
    "load_track",
    "load_trackset",
    "packed_cells",
    "resolve_track",
    "stack_tracks",
]

TRACKS_DIR = Path(str(resources.files("jaxrace.tracks") / "data"))  # shipped tracks (package data)
DEFAULT_TRACK = "default"
DEFAULT_NUM_POINTS = 1024
MAX_PACKED_CELLS = int(np.iinfo(np.int32).max)  # a TrackSet's cells: int32 flat indices


@dataclasses.dataclass(frozen=True)
class TrackData:
    """One track on the host (numpy): its map, distance field and resampled raceline."""

    name: str
    map: OccupancyMap
    sdf: np.ndarray  # (H, W) m
    line: np.ndarray  # (N, 7) [s, x, y, psi, kappa, vx, width] resampled evenly in s
    length: float  # lap length of the line (m)
    centerline: np.ndarray  # (Nc, 4) [x, y, w_right, w_left]
    raceline_raw: np.ndarray  # (M, 7) the raceline as read/made (open loop)

    @functools.cached_property
    def room(self) -> np.ndarray:
        """(N, 2) free distance (m) [left, right] from each `line` point to the wall along the
        line's normal, up to `jaxrace.tracks.room.MAX_REACH` (computed once per track)."""
        return line_room(self.sdf, self.map.world_to_cell, self.line[:, 1:3], self.line[:, 3])

    @property
    def lap_time_estimate(self) -> float:
        """Lap time (s) of the raceline's own speed profile."""
        return self.lap_time_at_cap(np.inf)

    def lap_time_at_cap(self, v_cap: float) -> float:
        """Lap time (s) of the raceline's profile with the speed capped at v_cap (m/s)."""
        r = self.raceline_raw
        return lap_time(np.minimum(r[:, 5], v_cap), np.diff(np.append(r[:, 0], self.length)))


@struct.dataclass
class TrackSet:
    """T tracks stacked for jitted code: the distance fields packed into one flat buffer (see the
    module doc), every other field a device array with a leading T axis."""

    sdf: jax.Array  # (total cells,) float32 packed distance fields with zero borders (m)
    sdf_offset: jax.Array  # (T,) int32 start of each track's grid in `sdf`
    sdf_shape: jax.Array  # (T, 2) int32 [h, w] of each track's grid, border included (cells)
    resolution: jax.Array  # (T,) m per cell
    origin: jax.Array  # (T, 3) map origin [x, y, yaw] (m, m, rad)
    line_xy: jax.Array  # (T, N, 2) raceline points (m)
    line_psi: jax.Array  # (T, N) heading (rad, [-pi, pi))
    line_kappa: jax.Array  # (T, N) curvature (1/m, > 0 left)
    line_v: jax.Array  # (T, N) raceline speed profile (m/s)
    line_width: jax.Array  # (T, N) free distance to the nearest wall at the point (m)
    line_room: jax.Array  # (T, N, 2) free distance [left, right] along the normal (m)
    length: jax.Array  # (T,) lap length (m)

    @property
    def num_tracks(self) -> int:
        return self.sdf_offset.shape[0]

    def sdf_grid(self, k: int) -> np.ndarray:
        """Host copy (h, w) of track k's distance field, zero border included (m)."""
        off = int(self.sdf_offset[k])
        h, w = (int(v) for v in self.sdf_shape[k])
        return np.asarray(self.sdf[off : off + h * w]).reshape(h, w)

    @property
    def num_points(self) -> int:
        return self.line_xy.shape[1]

    @property
    def ds(self) -> jax.Array:
        """(T,) spacing of the resampled line (m)."""
        return self.length / self.num_points


def _line_from_raceline(raceline: np.ndarray, sdf: np.ndarray, m: OccupancyMap, n: int):
    """(n, 7) [s, x, y, psi, kappa, vx, width] from an (M, 7) raceline; also the lap length."""
    pts, length, s_in = resample_closed(raceline[:, 1:3], n, return_knot_s=True)
    s = np.arange(n) * length / n
    sp = PeriodicSpline(pts, knots=np.append(s, length))
    psi, kappa = sp.heading(s), sp.curvature(s)
    v = np.interp(s, np.append(s_in, length), np.append(raceline[:, 5], raceline[0, 5]))
    cr = np.floor(m.world_to_cell(pts)).astype(int)
    h, w = sdf.shape
    cr[:, 0] = np.clip(cr[:, 0], 0, w - 1)
    cr[:, 1] = np.clip(cr[:, 1], 0, h - 1)
    width = sdf[cr[:, 1], cr[:, 0]]
    psi = (psi + np.pi) % (2 * np.pi) - np.pi
    return np.stack([s, pts[:, 0], pts[:, 1], psi, kappa, v, width], axis=1), length


# ----------------------------------------------------------------------------- registry / files


def available_tracks() -> list[str]:
    """Names of the tracks shipped with the package (jaxrace/tracks/data)."""
    if not TRACKS_DIR.is_dir():
        return []
    return sorted(p.name for p in TRACKS_DIR.iterdir() if (p / f"{p.name}_map.yaml").is_file())


def _siblings(yaml_path: Path) -> tuple[Path | None, Path | None]:
    """Centerline / raceline CSVs next to a map yaml, by the f1tenth_racetracks naming."""
    stem = yaml_path.stem
    bases = [stem]
    if stem.endswith("_map"):
        bases.insert(0, stem[: -len("_map")])
    center = race = None
    for b in bases:
        for cand in (yaml_path.parent / f"{b}_centerline.csv", yaml_path.parent / f"{b}.csv"):
            if center is None and cand.is_file():
                center = cand
        cand = yaml_path.parent / f"{b}_raceline.csv"
        if race is None and cand.is_file():
            race = cand
    return center, race


def resolve_track(track: str | os.PathLike) -> Path:
    """A registry name ("default", "narrow", ...) or a path to a map yaml -> the yaml path."""
    p = Path(track)
    if p.suffix in (".yaml", ".yml"):
        if not p.is_file():
            raise MapError(f"map yaml not found: {p}")
        return p
    name = str(track)
    cand = TRACKS_DIR / name / f"{name}_map.yaml"
    if cand.is_file():
        return cand
    if p.is_dir():
        ys = sorted(p.glob("*.yaml"))
        if len(ys) == 1:
            return ys[0]
    known = ", ".join(available_tracks()) or "(none shipped)"
    raise MapError(f"unknown track {name!r}: not a map yaml path and not one of: {known}")


CACHE_VERSION = 2  # bump when the centerline / raceline algorithms change what they make


def _cache_dir(yaml_path: Path, m: OccupancyMap, inputs: Sequence[Path | None] = (),
               settings: dict | None = None) -> Path:
    """Cache folder of what `load_track` makes for a map: keyed on the content of every input
    file (yaml, image, the centerline / raceline CSVs beside the map) and the settings."""
    h = hashlib.sha256()
    h.update(f"jaxrace-track-cache v{CACHE_VERSION}".encode())
    for label, path in [("yaml", yaml_path), ("image", m.image_path)] + [
            (f"input{i}", p) for i, p in enumerate(inputs)]:
        h.update(f"\0{label}:".encode())
        h.update(path.read_bytes() if path is not None else b"<none>")
    h.update(b"\0settings:")
    h.update(json.dumps(settings or {}, sort_keys=True, default=repr).encode())
    return cache_root() / "tracks" / f"{yaml_path.stem}-{h.hexdigest()[:16]}"


def load_track(
    track: str | os.PathLike = DEFAULT_TRACK,
    num_points: int = DEFAULT_NUM_POINTS,
    binarize: str = "ros",
    raceline_kwargs: dict | None = None,
) -> TrackData:
    """Load a track by registry name or map yaml path, making what it lacks (cached on disk).

    Order of preference: a raceline CSV next to the yaml; else a raceline made from the
    centerline CSV next to the yaml; else a centerline extracted from the map itself.
    """
    yaml_path = resolve_track(track)
    m = load_map(yaml_path, binarize=binarize)
    sdf = distance_field(m)
    center_csv, race_csv = _siblings(yaml_path)
    centerline = read_centerline_csv(center_csv) if center_csv is not None else None
    if race_csv is not None:
        raceline = read_raceline_csv(race_csv)
    else:
        cache = _cache_dir(yaml_path, m, [center_csv], {
            "binarize": binarize, "raceline_kwargs": raceline_kwargs or {}})
        cached_race = cache / "raceline.csv"
        cached_center = cache / "centerline.csv"
        if centerline is None and cached_center.is_file():
            centerline = read_centerline_csv(cached_center)
        if centerline is None:
            from jaxrace.tracks.centerline import extract_centerline

            centerline = extract_centerline(m)
            write_centerline_csv(cached_center, centerline)
        if cached_race.is_file():
            raceline = read_raceline_csv(cached_race)
        else:
            from jaxrace.tracks.raceline import raceline_from_centerline

            raceline = raceline_from_centerline(centerline, occ_map=m, **(raceline_kwargs or {}))
            write_raceline_csv(cached_race, raceline)
    if centerline is None:
        centerline = np.concatenate(
            [raceline[:, 1:3], np.zeros((len(raceline), 2))], axis=1
        )
    line, length = _line_from_raceline(raceline, sdf, m, num_points)
    name = yaml_path.parent.name if yaml_path.parent.parent == TRACKS_DIR else yaml_path.stem
    return TrackData(name, m, sdf, line, length, centerline, raceline)


def packed_cells(track: TrackData) -> int:
    """Cells `track` takes in a TrackSet's packed `sdf` buffer (its grid with the border)."""
    return (track.sdf.shape[0] + 2) * (track.sdf.shape[1] + 2)


def stack_tracks(tracks: Sequence[TrackData], capacity: int | None = None) -> TrackSet:
    """Stack host tracks into one device TrackSet, their distance fields packed back to back
    (each with its one-cell zero border; no padding to the largest map).

    capacity: total cells of the packed buffer, zero-padded at its end (None: just what the
    tracks need), so TrackSets of different tracks share one shape (no recompilation when a
    trainer swaps them); MapError when the tracks need more."""
    if not tracks:
        raise ValueError("stack_tracks needs at least one track")
    ns = {t.line.shape[0] for t in tracks}
    if len(ns) != 1:
        raise ValueError(f"all tracks need the same num_points, got {sorted(ns)}")
    shapes = np.array([[t.sdf.shape[0] + 2, t.sdf.shape[1] + 2] for t in tracks], np.int64)
    sizes = shapes[:, 0] * shapes[:, 1]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    total = int(sizes.sum())
    if total > MAX_PACKED_CELLS:
        raise MapError(f"{len(tracks)} tracks hold {total} distance-field cells, more than the "
                       f"{MAX_PACKED_CELLS} an int32 index reaches; stack fewer or coarser maps")
    if capacity is not None:
        if total > int(capacity):
            raise MapError(f"{len(tracks)} tracks need {total} distance-field cells, more than "
                           f"the capacity {int(capacity)}")
        total = int(capacity)
    sdf = np.zeros(total, np.float32)
    for t, off, (hp, wp) in zip(tracks, offsets, shapes):
        grid = sdf[off : off + hp * wp].reshape(hp, wp)
        grid[1:-1, 1:-1] = t.sdf
    line = np.stack([t.line for t in tracks]).astype(np.float32)
    return TrackSet(
        sdf=jnp.asarray(sdf),
        sdf_offset=jnp.asarray(offsets, jnp.int32),
        sdf_shape=jnp.asarray(shapes, jnp.int32),
        resolution=jnp.asarray([t.map.resolution for t in tracks], jnp.float32),
        origin=jnp.asarray([t.map.origin for t in tracks], jnp.float32),
        line_xy=jnp.asarray(line[..., 1:3]),
        line_psi=jnp.asarray(line[..., 3]),
        line_kappa=jnp.asarray(line[..., 4]),
        line_v=jnp.asarray(line[..., 5]),
        line_width=jnp.asarray(line[..., 6]),
        line_room=jnp.asarray(np.stack([t.room for t in tracks]).astype(np.float32)),
        length=jnp.asarray([t.length for t in tracks], jnp.float32),
    )


def load_trackset(
    tracks: str | os.PathLike | Sequence[str | os.PathLike] = DEFAULT_TRACK,
    num_points: int = DEFAULT_NUM_POINTS,
    binarize: str = "ros",
) -> tuple[TrackSet, list[TrackData]]:
    """Load one or several tracks and stack them; returns (device TrackSet, host TrackData list)."""
    if isinstance(tracks, (str, os.PathLike)):
        tracks = [tracks]
    data = [load_track(t, num_points=num_points, binarize=binarize) for t in tracks]
    return stack_tracks(data), data


# ----------------------------------------------------------------------------- jitted lookups


def cell_index(ts: TrackSet, track_id: jax.Array, xy: jax.Array) -> jax.Array:
    """Flat index into `ts.sdf` of the cell holding world points xy (..., 2) of track `track_id`;
    nearest cell. Points outside the map are clamped to the track's own zero border, so they
    read as obstacles."""
    hp, wp = ts.sdf_shape[track_id, 0], ts.sdf_shape[track_id, 1]
    o = ts.origin[track_id]
    inv_res = 1.0 / ts.resolution[track_id]
    c, s = jnp.cos(o[2]), jnp.sin(o[2])
    dx = xy[..., 0] - o[0]
    dy = xy[..., 1] - o[1]
    u = (dx * c + dy * s) * inv_res
    v = (-dx * s + dy * c) * inv_res
    col = jnp.clip(jnp.floor(u).astype(jnp.int32) + 1, 0, wp - 1)
    row = jnp.clip(jnp.floor(v).astype(jnp.int32) + 1, 0, hp - 1)
    return ts.sdf_offset[track_id] + row * wp + col


def distance_at(ts: TrackSet, track_id: jax.Array, xy: jax.Array) -> jax.Array:
    """Distance field (m) at world points xy (..., 2) of track `track_id` (nearest cell)."""
    return jnp.take(ts.sdf, cell_index(ts, track_id, xy), mode="clip")
