"""The tracker's input: one sensor reading as an :class:`Event`, and the builders that make
events from LiDAR candidates, camera readings and the detectors' outputs (numpy).

Every source (the real-car logs, the simulated sensors, the car) feeds
:func:`jaxrace.perception.ukf.tracker_step` through these, so the tracker sees one format.
Units: s, m, rad; LiDAR centres in the LiDAR frame, camera bearings in the camera frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import ukf
from .settings import REAL_CAR, PoseSettings

__all__ = [
    "Event",
    "camera_detection_event",
    "camera_measurement",
    "camera_event",
    "depth_is_valid",
    "lidar_detections_event",
    "lidar_event",
]


@dataclass(frozen=True)
class Event:
    """One sensor reading for the tracker. ``Z`` (K, NZ), ``valid`` (K,), ``mask`` (NZ,); see
    :func:`jaxrace.perception.ukf.tracker_step`. ``row``: source row (-1 if none)."""

    t: float
    sensor: int
    Z: np.ndarray
    valid: np.ndarray
    mask: np.ndarray
    row: int = -1


def lidar_event(t: float, centres, row: int = -1, max_candidates: int | None = None) -> Event:
    """LiDAR event from candidate box centres (K, 2) [m, LiDAR frame]; K may be 0 (no
    detection). ``max_candidates`` pads/truncates K to a fixed size (for batching)."""
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    k = len(c) if max_candidates is None else max_candidates
    k = max(k, 1)
    Z = np.zeros((k, ukf.NZ))
    m = min(len(c), k)
    Z[:m, :2] = c[:m]
    valid = np.zeros(k, bool)
    valid[:m] = np.all(np.isfinite(c[:m]), axis=1)
    Z[~valid] = 0.0
    return Event(float(t), ukf.LIDAR, Z, valid, np.array([True, True, False]), row)


def _depth_ok(xp, r_yolo, depth, s: PoseSettings):
    """:func:`depth_is_valid` over an array namespace (NaN-safe, no branches)."""
    fin = xp.isfinite(depth) & (depth > 0) & ~(depth == r_yolo) & ~(depth < s.depth_min)
    lo, hi = s.depth_ratio
    ry = xp.isfinite(r_yolo) & (r_yolo > 0)
    return fin & (~ry | ((lo * r_yolo <= depth) & (depth <= hi * r_yolo)))


def depth_is_valid(r_yolo: float, depth: float, s: PoseSettings = REAL_CAR) -> bool:
    """Depth reading usable: finite, not the repeated YOLO range (``depth == r_yolo`` exactly
    is the logger's fallback), at least ``s.depth_min`` and within ``s.depth_ratio`` x YOLO."""
    return bool(_depth_ok(np, np.float64(r_yolo), np.float64(depth), s))


def camera_measurement(xp, r_yolo, bearing, depth, s: PoseSettings):
    """The tracker's camera input ``(Z (1, NZ), valid (1,), mask (NZ,))`` from one reading
    (NaN / <= 0 YOLO range = none; NaN bearing = no detection; depth validity by
    :func:`depth_is_valid`), over an array namespace ``xp`` (see :func:`camera_event`)."""
    has_y = xp.isfinite(r_yolo) & (r_yolo > 0)
    has_d = _depth_ok(xp, r_yolo, depth, s)
    ok = xp.isfinite(bearing) & (has_y | has_d)
    z = xp.stack([xp.where(has_y, r_yolo, 0.0), xp.where(ok, bearing, 0.0),
                  xp.where(has_d, depth, 0.0)])
    return z[None, :], ok[None], xp.stack([has_y, has_y | True, has_d])


def camera_event(t: float, r_yolo: float, bearing: float, depth: float = math.nan,
                 s: PoseSettings = REAL_CAR, row: int = -1) -> Event:
    """Camera event from one detection: YOLO range [m] (NaN/<=0 = none), bearing [rad] and
    depth at the box centre [m] (NaN = none; validity by :func:`depth_is_valid`). A NaN
    bearing means no detection (``valid`` false)."""
    Z, valid, mask = camera_measurement(np, np.float64(r_yolo), np.float64(bearing),
                                        np.float64(depth), s)
    return Event(float(t), ukf.CAMERA, Z, valid, mask, row)


def lidar_detections_event(dets: list, t: float, max_candidates: int | None = None) -> Event:
    """LiDAR event at time ``t`` [s] from :func:`jaxrace.perception.lidar_detect.detect_cars`
    output (all candidates go to the tracker, which gates them); ``max_candidates`` fixes K."""
    c = np.array([d.centre for d in dets], dtype=float).reshape(-1, 2)
    return lidar_event(t, c, max_candidates=max_candidates)


def camera_detection_event(det, t: float, s: PoseSettings = REAL_CAR) -> Event:
    """Camera event at time ``t`` [s] from one
    :class:`jaxrace.perception.camera.CameraDetection`; a missed detection (None) gives an
    event with no valid candidate."""
    if det is None:
        return camera_event(t, math.nan, math.nan, math.nan, s)
    return camera_event(t, det.r_yolo, det.bearing, det.depth, s)
