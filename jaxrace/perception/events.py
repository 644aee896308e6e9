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


def depth_is_valid(r_yolo: float, depth: float, s: PoseSettings = REAL_CAR) -> bool:
    """Depth reading usable: finite, not the repeated YOLO range (``depth == r_yolo`` exactly
    is the logger's fallback), at least ``s.depth_min`` and within ``s.depth_ratio`` x YOLO."""
    if not (np.isfinite(depth) and depth > 0):
        return False
    if depth == r_yolo or depth < s.depth_min:
        return False
    if np.isfinite(r_yolo) and r_yolo > 0:
        lo, hi = s.depth_ratio
        return bool(lo * r_yolo <= depth <= hi * r_yolo)
    return True


def camera_event(t: float, r_yolo: float, bearing: float, depth: float = math.nan,
                 s: PoseSettings = REAL_CAR, row: int = -1) -> Event:
    """Camera event from one detection: YOLO range [m] (NaN/<=0 = none), bearing [rad] and
    depth at the box centre [m] (NaN = none; validity by :func:`depth_is_valid`). A NaN
    bearing means no detection (``valid`` false)."""
    has_y = bool(np.isfinite(r_yolo) and r_yolo > 0)
    has_d = depth_is_valid(r_yolo, depth, s)
    ok = bool(np.isfinite(bearing)) and (has_y or has_d)
    Z = np.array([[r_yolo if has_y else 0.0, bearing if ok else 0.0, depth if has_d else 0.0]])
    return Event(float(t), ukf.CAMERA, Z, np.array([ok]), np.array([has_y, True, has_d]), row)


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
