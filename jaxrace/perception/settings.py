"""Opponent-pose estimator settings: one frozen dataclass, defaults = the real car (calibrated).

No JAX, no scipy: imported by the car. Units: m, rad, s; variances as noted.

How the defaults were obtained (CALIBRATION)
-------------------------------------------
Calibrated on ``shared/reference/real_logs/logged_data.csv`` ONLY (``logged_data_good.csv``, the
paper's run, is kept for scoring), by ``jaxrace.perception.logs.calibrate``; re-run with
``python scripts/estimate_pose.py --calibrate --log logged_data.csv`` (about a minute):

1. Sensor models by least squares against the OptiTrack ground truth (``logs.sensor_fit``):
   LiDAR mount yaw (``z = R(-yaw) p``; the six LiDAR rows > 0.5 m off excluded), camera mount
   (x, yaw) from the bearings, depth offset / YOLO bias as mean range residuals from the camera
   mount (depth only on rows with a real depth reading), range noise ``sigma0 + sigma_r2 r^2``
   by maximum likelihood, LiDAR and bearing noise as residual RMS.
2. Structure and noise hyperparameters by grid search (``logs.CALIB_GRID``, 72 points)
   minimising the causal filter's RMSE x + y under 2-fold blocked cross-validation in time
   (fit on one half of the run, score the other). The in-sample RMSE prefers trusting the
   camera ranges fully; cross-validation shows their bias drifts between the near and far half
   and picks online range-bias states and a rotation-only LiDAR mount instead
   (chosen: lidar_mount "yaw", bias_states True, range_inflation 0, q_acc 3e-4, q_bias 1e-4;
   CV RMSE 0.0504 / 0.0493 m).
3. Sensor models refitted on the whole log with those choices.
Not calibrated (engineering defaults): sigma-point parameters, initial covariance, gates
(chi-square 99 %), depth validity rules (the paper's), recovery parameters, ``q_pos``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["CALIBRATED_FIELDS", "REAL_CAR", "PoseSettings"]


@dataclass(frozen=True)
class PoseSettings:
    """Settings of the opponent tracker (UKF + gating + sensor models)."""

    # --- scaled sigma points (alpha = 1 keeps all weights >= 0: safe in float32) -----------
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    # --- process model ----------------------------------------------------------------------
    q_acc: float = 3e-4      # white-noise acceleration spectral density [m^2/s^3]  (calibrated)
    q_pos: float = 1e-4      # position random walk (uncompensated ego motion) [m^2/s]
    v_damping: float = 0.0   # velocity decay rate [1/s]; 0 = constant velocity (the paper's)
    motion_model: str = "cv"  # "cv" constant velocity (the paper's) | "ct" coordinated turn
    q_omega: float = 0.5     # "ct": turn-rate random walk [rad^2/s^3]
    omega0_sigma: float = 0.5  # "ct": initial turn-rate std [rad/s]
    omega_max: float = 3.2   # "ct": turn-rate bound [rad/s] (the env's yaw-rate scale)
    p0_sigma: float = 0.3    # initial position std [m]
    v0_sigma: float = 0.2    # initial velocity std [m/s]
    bias_states: bool = True  # online YOLO / depth range-bias states (state length 6) (calib.)
    q_bias: float = 1e-4     # bias random walk [m^2/s]  (calibrated)
    bias0_sigma: float = 0.1  # initial bias std [m]
    # --- LiDAR (calibrated except gate/init) -------------------------------------------------
    lidar_mount: tuple = (0.0, 0.0, -0.0376596)  # LiDAR pose in base frame (x, y [m], yaw)
    lidar_sigma: float = 0.0511439         # std of the detected centre per axis [m]
    lidar_gate: float = 9.21               # chi-square gate, 2 dof (9.21 = 99 %)
    lidar_can_init: bool = True            # LiDAR may (re-)initialise a lost track
    # --- camera: YOLO range + bearing, depth range; ranges from the camera mount (calibrated) --
    camera_mount: tuple = (-0.198077, 0.0, -0.0449394)  # camera pose in base frame (x, y, yaw)
    yolo_bias: float = -0.136278           # mean YOLO range error, measured - true [m]
    yolo_sigma0: float = 1.39142e-07       # YOLO range std = sigma0 + sigma_r2 * r^2 [m]
    yolo_sigma_r2: float = 0.0372840       # [1/m]
    depth_offset: float = 0.342171         # near face in front of the centre: true - depth [m]
    depth_sigma0: float = 0.0468858        # depth range std = sigma0 + sigma_r2 * r^2 [m]
    depth_sigma_r2: float = 0.00386483     # [1/m]
    bearing_sigma: float = 0.0134999       # bearing std [rad]
    component_gate: float = 6.63           # per-component gate, 1 dof (6.63 = 99 %)
    camera_gate: tuple = (6.63, 9.21, 11.34)  # joint gate for 1, 2, 3 dof (99 %)
    # --- depth validity (log convention: depth == rgb exactly means "no depth") ---------------
    depth_min: float = 0.3                 # shorter depth readings are invalid [m]
    depth_ratio: tuple = (0.5, 1.5)        # valid if depth / r_yolo within these bounds
    # --- recovery ---------------------------------------------------------------------------
    max_rejections: int = 5                # consecutive rejected detections => lost
    camera_max_rejections: int = 3         # consecutive rejected camera detections => lost
    reinit_pos_std: float = 0.5            # a camera frame restarts a track this vague [m]
    lost_timeout: float = 6.0              # no accepted update for this long => lost [s]

    def __post_init__(self):
        if self.motion_model not in ("cv", "ct"):
            raise ValueError(f"PoseSettings.motion_model must be 'cv' or 'ct', "
                             f"got {self.motion_model!r}")
        for name in ("q_acc", "q_pos", "q_bias", "q_omega", "v_damping", "lidar_sigma",
                     "yolo_sigma0",
                     "yolo_sigma_r2", "depth_sigma0", "depth_sigma_r2", "bearing_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)):
                raise ValueError(f"PoseSettings.{name} must be a finite number >= 0, got {v!r}")
        for name in ("p0_sigma", "v0_sigma", "bias0_sigma", "omega0_sigma", "omega_max",
                     "reinit_pos_std", "alpha"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PoseSettings.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("lidar_mount", "camera_mount"):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"PoseSettings.{name} must be (x, y, yaw), "
                                 f"got {getattr(self, name)!r}")
        for name in ("max_rejections", "camera_max_rejections"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"PoseSettings.{name} must be an int >= 1, "
                                 f"got {getattr(self, name)!r}")
        if len(self.camera_gate) != 3:
            raise ValueError("PoseSettings.camera_gate must give thresholds for 1, 2, 3 dof")
        if self.lidar_sigma == 0 or self.bearing_sigma == 0:
            raise ValueError("lidar_sigma and bearing_sigma must be > 0")

    def replace(self, **kw) -> PoseSettings:
        """Copy with some fields changed (validated)."""
        return dataclasses.replace(self, **kw)


# Fields set by logs.calibrate (the rest are engineering defaults).
CALIBRATED_FIELDS = (
    "q_acc", "bias_states", "q_bias", "lidar_mount", "lidar_sigma", "camera_mount",
    "yolo_bias", "yolo_sigma0", "yolo_sigma_r2", "depth_offset", "depth_sigma0",
    "depth_sigma_r2", "bearing_sigma",
)

REAL_CAR = PoseSettings()
