"""Opponent pose estimation: UKF over numpy / jax.numpy, LiDAR L-shape detector, simulated
camera detector, and replay/scoring on the real-car logs.

Importing this package needs numpy only (no JAX, scipy or matplotlib at import time).
"""

from .camera import CameraParams, simulate_detection
from .lidar_detect import DetectorParams, detect_cars
from .logs import (
    Event,
    camera_event,
    evaluate_log,
    lidar_event,
    log_events,
    read_log,
    run_events,
)
from .settings import CALIBRATED_FIELDS, REAL_CAR, PoseSettings
from .ukf import (
    CAMERA,
    LIDAR,
    NX,
    NZ,
    StepInfo,
    TrackState,
    init_state,
    state_dim,
    tracker_predict,
    tracker_step,
    ukf_predict,
    ukf_update,
)

__all__ = [
    "CALIBRATED_FIELDS",
    "CAMERA",
    "LIDAR",
    "NX",
    "NZ",
    "REAL_CAR",
    "CameraParams",
    "DetectorParams",
    "Event",
    "PoseSettings",
    "StepInfo",
    "TrackState",
    "camera_event",
    "detect_cars",
    "evaluate_log",
    "init_state",
    "lidar_event",
    "log_events",
    "read_log",
    "run_events",
    "simulate_detection",
    "state_dim",
    "tracker_predict",
    "tracker_step",
    "ukf_predict",
    "ukf_update",
]
