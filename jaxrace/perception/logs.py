"""Real-car opponent-pose logs: reader, causal replay through the tracker, scoring, smoother,
calibration and plots (numpy; scipy only for calibration, matplotlib only for plots).

Log format (CRTA-Lab roborace_stack ``UKF_logger``; see ``shared/reference/real_logs/README.md``):
one CSV row per measurement update of the paper's UKF; ``flag`` 1 = LiDAR detection
(``lidar_x, lidar_y`` [m], ego base frame), 2 = camera (``rgb`` = YOLO range [m], ``depth`` [m],
``theta`` = bearing [rad], left positive); ``gt_x, gt_y`` = OptiTrack opponent position in the
ego frame [m]; ``UKF_px, UKF_py`` = the paper's estimate [m]. Rows where ``depth == rgb``
exactly carry no depth reading (the YOLO range was repeated) and are used as YOLO-only.

Row numbering follows the README: *data rows* are numbered from 1 (data row ``i`` is file line
``i + 1``; line 1 is the header) and ranges ``A:B`` are inclusive, so the paper's table uses
``9:246`` = file lines 10-247 = 0-based indices ``8..245`` (238 rows). Arrays in
:class:`PoseLog` are 0-based as usual; :func:`parse_rows` converts.

The tracker consumes events (``Event``: time, sensor, candidate measurements, masks).
:func:`log_events` turns a log into events (:mod:`jaxrace.perception.events`, the builders
the simulated sensors use too) and :func:`run_events` feeds them to the tracker. Replays are
causal: the estimate after an event uses that event and earlier ones only. The RTS smoother
(:func:`rts_smooth`) is offline and reported separately, never as the filter.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxrace.geometry import wrap_angle

from . import ukf
from .events import Event, camera_event, depth_is_valid, lidar_event
from .settings import REAL_CAR, PoseSettings

__all__ = [
    "CALIB_GRID",
    "LOG_COLUMNS",
    "PAPER_ROWS",
    "PAPER_TABLE",
    "PoseLog",
    "Replay",
    "calibrate",
    "cross_validate",
    "evaluate_log",
    "log_events",
    "parse_rows",
    "plot_log",
    "read_log",
    "replay_log",
    "rmse",
    "rts_smooth",
    "run_events",
    "sensor_fit",
    "single_sensor_rmse",
]

LOG_COLUMNS = (
    "flag", "timestamp", "UKF_px", "UKF_py", "rgb", "depth", "yaw", "theta",
    "lidar_x", "lidar_y", "gt_x", "gt_y", "gt_yaw",
)
PAPER_ROWS = (9, 246)  # README data rows (1-based, inclusive) reproducing the paper's table
PAPER_TABLE = {  # paper Table: RMSE x, y [m]
    "lidar": (0.0430, 0.0652), "depth": (0.1164, 0.0628),
    "yolo": (0.1106, 0.0575), "paper_ukf": (0.0816, 0.0531),
}


# --------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class PoseLog:
    """A parsed log; all arrays have one entry per data row (0-based). Units m, rad, s."""

    path: str
    t: np.ndarray          # Unix time [s]
    flag: np.ndarray       # 1 LiDAR, 2 camera
    lidar: np.ndarray      # (N, 2) LiDAR detection [m]
    rgb: np.ndarray        # YOLO range [m]
    depth: np.ndarray      # depth range [m]
    theta: np.ndarray      # camera bearing [rad]
    cam_yaw: np.ndarray    # camera yaw estimate [rad] (not evaluated)
    gt: np.ndarray         # (N, 2) OptiTrack opponent position [m]
    gt_yaw: np.ndarray     # [rad]
    paper_ukf: np.ndarray  # (N, 2) the paper's UKF estimate [m]

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def has_gt(self) -> np.ndarray:
        """Rows with ground truth (all-zero gt = none had arrived yet)."""
        return ~((self.gt[:, 0] == 0) & (self.gt[:, 1] == 0))

    @property
    def is_lidar(self) -> np.ndarray:
        return self.flag == 1

    @property
    def is_camera(self) -> np.ndarray:
        return self.flag == 2

    @property
    def depth_fallback(self) -> np.ndarray:
        """Camera rows whose depth is the repeated YOLO range (no depth reading)."""
        return self.is_camera & (self.depth == self.rgb)


def read_log(path) -> PoseLog:
    """Read a ``UKF_logger`` CSV. Raises ``ValueError`` naming the problem for a missing
    file, missing columns, non-numeric values, unknown flags or non-increasing timestamps."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"pose log not found: {path}")
    with open(path, newline="") as fh:
        header = fh.readline().strip().split(",")
    header = [h.strip() for h in header]
    missing = [c for c in LOG_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing} (have {header})")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=float)
    except ValueError as e:
        raise ValueError(f"{path}: non-numeric or ragged data ({e})") from None
    if data.shape[0] == 0:
        raise ValueError(f"{path}: no data rows")
    if data.shape[1] != len(header):
        raise ValueError(f"{path}: {data.shape[1]} values per row but {len(header)} columns")
    col = {h: data[:, i] for i, h in enumerate(header)}
    if not np.all(np.isfinite(data[:, [header.index(c) for c in LOG_COLUMNS]])):
        raise ValueError(f"{path}: non-finite values in the data")
    flag = col["flag"].astype(int)
    bad = ~np.isin(flag, (1, 2))
    if bad.any():
        raise ValueError(f"{path}: unknown flag value(s) {sorted(set(flag[bad]))} "
                         f"(1 = LiDAR, 2 = camera), first at data row {np.argmax(bad) + 1}")
    t = col["timestamp"]
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        raise ValueError(f"{path}: timestamps not strictly increasing at data rows "
                         f"{i + 1}-{i + 2} ({t[i]!r} -> {t[i + 1]!r})")
    return PoseLog(
        path=str(path), t=t, flag=flag, lidar=np.c_[col["lidar_x"], col["lidar_y"]],
        rgb=col["rgb"], depth=col["depth"], theta=col["theta"], cam_yaw=col["yaw"],
        gt=np.c_[col["gt_x"], col["gt_y"]], gt_yaw=col["gt_yaw"],
        paper_ukf=np.c_[col["UKF_px"], col["UKF_py"]])


def parse_rows(rows, n: int) -> np.ndarray:
    """0-based indices for a README-style row range ``"A:B"`` / ``(A, B)`` (1-based data rows,
    inclusive) or ``None`` (all rows)."""
    if rows is None:
        return np.arange(n)
    if isinstance(rows, str):
        try:
            a, b = (int(v) for v in rows.split(":"))
        except ValueError:
            raise ValueError(f"row range must look like 'A:B' (1-based, inclusive), "
                             f"got {rows!r}") from None
    else:
        a, b = rows
    if not 1 <= a <= b <= n:
        raise ValueError(f"row range {a}:{b} outside 1..{n} (1-based data rows, inclusive)")
    return np.arange(a - 1, b)


# --------------------------------------------------------------------------- events
def log_events(log: PoseLog, s: PoseSettings = REAL_CAR, upto: int | None = None) -> list:
    """Events of data rows ``0..upto-1`` in timestamp order, times relative to the first row."""
    t0 = log.t[0]
    n = log.n if upto is None else upto
    ev = []
    for i in range(n):
        t = float(log.t[i] - t0)
        if log.flag[i] == 1:
            ev.append(lidar_event(t, log.lidar[i:i + 1], row=i))
        else:
            ev.append(camera_event(t, log.rgb[i], log.theta[i], log.depth[i], s, row=i))
    return ev


# --------------------------------------------------------------------------- replay
@dataclass
class Replay:
    """Causal replay output, one entry per event: time ``t`` [s], posterior ``x`` (N, 4),
    ``P`` (N, 4, 4), the prior ``x_prior``/``P_prior`` and ``F`` (transition) used to reach
    it (for the smoother), ``accepted``/``reinit`` flags, gate distance ``d2``, ``row``.
    ``out_t``/``out_x``/``out_P``: predictions at the requested output times (if any)."""

    t: np.ndarray
    x: np.ndarray
    P: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray
    F: np.ndarray
    accepted: np.ndarray
    reinit: np.ndarray
    d2: np.ndarray
    depth_used: np.ndarray
    row: np.ndarray
    out_t: np.ndarray | None = None
    out_x: np.ndarray | None = None
    out_P: np.ndarray | None = None


def _transition_matrix(dt: float, s: PoseSettings) -> np.ndarray:
    """Linear transition (the constant-velocity model; the RTS smoother needs it)."""
    if s.motion_model != "cv":
        raise ValueError(f"the RTS smoother needs the linear motion_model 'cv', got "
                         f"{s.motion_model!r}")
    return ukf.cv_transition(np.eye(ukf.state_dim(s)), dt, s.v_damping).T


def _nan_state(s):
    n = ukf.state_dim(s)
    return np.full(n, np.nan), np.full((n, n), np.nan)


def run_events(events: Iterable[Event], s: PoseSettings = REAL_CAR, output_times=None,
               egos: Sequence | None = None) -> Replay:
    """Feed events (sorted by time) through the tracker, causally (numpy path).

    ``output_times`` [s]: extra times at which to report the prediction from the events
    before them (e.g. a 10 Hz grid); ``egos``: optional per-event ego displacement
    ``(dx, dy, dyaw)`` since the previous event (None = absorbed by process noise).
    """
    events = list(events)
    if not events:
        raise ValueError("run_events: no events")
    ts = np.array([e.t for e in events])
    if np.any(np.diff(ts) < 0):
        raise ValueError("run_events: events are not in time order")
    state = ukf.init_state(s)
    n_x = ukf.state_dim(s)
    out = {k: [] for k in ("x", "P", "xp", "Pp", "F", "acc", "re", "d2", "du")}
    outq = [] if output_times is None else np.asarray(output_times, dtype=float)
    oi = 0
    ox, oP = [], []
    for i, e in enumerate(events):
        while output_times is not None and oi < len(outq) and outq[oi] < e.t:
            if bool(state.initialized):
                xo, Po = ukf.tracker_predict(state, outq[oi], s)
            else:
                xo, Po = _nan_state(s)
            ox.append(xo)
            oP.append(Po)
            oi += 1
        ego = None if egos is None else egos[i]
        xpr, Ppr = (ukf.tracker_predict(state, e.t, s, ego) if bool(state.initialized)
                    else (_nan_state(s)))
        F = (_transition_matrix(max(e.t - float(state.t), 0.0), s) if s.motion_model == "cv"
             else np.full((n_x, n_x), np.nan))  # for the smoother (linear models only)
        if ego is not None:
            F = F @ ukf.ego_transform(np.asarray(ego, float), ukf.state_dim(s))
        state, x, P, info = ukf.tracker_step(state, e.t, e.sensor, e.Z, e.valid, e.mask, s, ego)
        for k, v in (("x", x), ("P", P), ("xp", xpr), ("Pp", Ppr), ("F", F),
                     ("acc", bool(info.accepted)), ("re", bool(info.reinit)),
                     ("d2", float(info.d2)), ("du", bool(info.depth_used))):
            out[k].append(v)
    while output_times is not None and oi < len(outq):
        xo, Po = ukf.tracker_predict(state, outq[oi], s)
        ox.append(xo)
        oP.append(Po)
        oi += 1
    return Replay(
        t=ts, x=np.array(out["x"]), P=np.array(out["P"]), x_prior=np.array(out["xp"]),
        P_prior=np.array(out["Pp"]), F=np.array(out["F"]), accepted=np.array(out["acc"]),
        reinit=np.array(out["re"]), d2=np.array(out["d2"]), depth_used=np.array(out["du"]),
        row=np.array([e.row for e in events]),
        out_t=None if output_times is None else outq,
        out_x=None if output_times is None else np.array(ox).reshape(len(outq), -1),
        out_P=None if output_times is None else np.array(oP).reshape(len(outq), n_x, n_x))


def replay_log(log: PoseLog, s: PoseSettings = REAL_CAR, upto: int | None = None) -> Replay:
    """Causal replay of data rows ``0..upto-1`` (all by default); entry ``i`` = row ``i``."""
    return run_events(log_events(log, s, upto), s)


# --------------------------------------------------------------------------- smoother
def rts_smooth(rep: Replay):
    """Rauch-Tung-Striebel smoother over a replay (offline; uses future events).

    The process model is linear, so the UKF prior equals ``F x``, ``F P F^T + Q`` and the
    standard RTS recursion applies. Segments are smoothed independently across
    re-initialisations. Returns ``(xs, Ps)`` shaped like ``rep.x``, ``rep.P``.
    """
    if len(rep.F) and not np.all(np.isfinite(rep.F)):
        raise ValueError("the RTS smoother needs the linear motion_model 'cv' (this replay "
                         "used a nonlinear one)")
    xs = rep.x.copy()
    Ps = rep.P.copy()
    n = len(xs)
    for k in range(n - 2, -1, -1):
        if rep.reinit[k + 1] or not np.all(np.isfinite(rep.x_prior[k + 1])):
            continue
        F = rep.F[k + 1]
        C = rep.P[k] @ F.T @ np.linalg.inv(rep.P_prior[k + 1])
        xs[k] = rep.x[k] + C @ (xs[k + 1] - rep.x_prior[k + 1])
        Ps[k] = rep.P[k] + C @ (Ps[k + 1] - rep.P_prior[k + 1]) @ C.T
    return xs, Ps


# --------------------------------------------------------------------------- scoring
def rmse(est, gt) -> tuple:
    """Per-axis RMSE ``(x, y)`` [m] of (N, 2) estimates against (N, 2) ground truth."""
    e = np.asarray(est, float)[:, :2] - np.asarray(gt, float)
    return tuple(float(v) for v in np.sqrt(np.mean(e ** 2, axis=0)))


def single_sensor_rmse(log: PoseLog, idx=None) -> dict:
    """The paper's single-sensor figures over rows ``idx`` (0-based; rows without ground
    truth skipped): LiDAR on flag-1 rows, YOLO/depth ``r (cos theta, sin theta)`` on flag-2 rows
    (no offsets), the paper's UKF on all rows. Values ``(x, y, n)``."""
    idx = np.arange(log.n) if idx is None else np.asarray(idx)
    idx = idx[log.has_gt[idx]]
    li = idx[log.is_lidar[idx]]
    ci = idx[log.is_camera[idx]]
    cs = np.c_[np.cos(log.theta[ci]), np.sin(log.theta[ci])]
    out = {
        "lidar": rmse(log.lidar[li], log.gt[li]) + (len(li),),
        "depth": rmse(log.depth[ci, None] * cs, log.gt[ci]) + (len(ci),),
        "yolo": rmse(log.rgb[ci, None] * cs, log.gt[ci]) + (len(ci),),
        "paper_ukf": rmse(log.paper_ukf[idx], log.gt[idx]) + (len(idx),),
    }
    return out


def evaluate_log(log: PoseLog, s: PoseSettings = REAL_CAR, rows=None, smoother=False,
                 skip_first_s: float = 0.0) -> dict:
    """Score the causal filter (and optionally the RTS smoother) on ``rows`` (README
    convention, see :func:`parse_rows`). The filter is fed every row from the first one up
    to the last scored row; each scored row uses the estimate right after its own update.

    Returns a dict with ``rmse`` {lidar, depth, yolo, paper_ukf, ukf[, smoother]: [x, y]},
    ``rows`` (number scored), ``file``, ``max_error`` (largest filter error [m] after
    ``skip_first_s``), ``n_rejected_lidar`` and the replay itself under ``"replay"``.
    """
    idx = parse_rows(rows, log.n)
    rep = replay_log(log, s, upto=int(idx[-1]) + 1)
    sc = idx[log.has_gt[idx]]
    single = single_sensor_rmse(log, idx)
    res = {k: list(v[:2]) for k, v in single.items()}
    res["ukf"] = list(rmse(rep.x[sc], log.gt[sc]))
    err = np.hypot(*(rep.x[sc, :2] - log.gt[sc]).T)
    late = (log.t[sc] - log.t[0]) > skip_first_s
    out = {"rmse": res, "rows": len(sc), "file": Path(log.path).name,
           "max_error": float(err[late].max()) if late.any() else float("nan"),
           "n_rejected_lidar": int(np.sum(log.is_lidar[:len(rep.x)] & ~rep.accepted
                                          & ~rep.reinit)),
           "replay": rep}
    if smoother:
        xs, _ = rts_smooth(rep)
        res["smoother"] = list(rmse(xs[sc], log.gt[sc]))
        out["smoothed"] = xs
    return out


# --------------------------------------------------------------------------- calibration
def sensor_fit(log: PoseLog, s: PoseSettings = REAL_CAR, use=None,
               lidar_mount="full", camera_mount=None) -> dict:
    """Least-squares calibration of the sensor models against ground truth (rows with
    ground truth; LiDAR rows more than 0.5 m off are outliers and excluded):

    * LiDAR mount (x, y, yaw) from ``z = R(-yaw)(p - t)``; ``lidar_sigma`` = residual RMS.
    * Camera mount (x, yaw) (y fixed 0: not observable separately) from the bearings;
      ``bearing_sigma`` = residual RMS.
    * ``depth_offset`` (true - depth, on rows with a real depth reading) and ``yolo_bias``
      (measured - true) with ranges taken from the fitted camera mount; range noise
      ``sigma0 + sigma_r2 r^2`` by maximum likelihood of the residuals (YOLO residuals beyond
      0.5 m are excluded as detector failures; the filter gates those).

    ``use``: optional boolean row mask (fit on those rows only); ``lidar_mount``: ``"full"``
    (x, y, yaw), ``"yaw"`` (rotation only, the LiDAR at the base origin) or a known
    ``(x, y, yaw)`` (not fitted); ``camera_mount``: a known ``(x, y, yaw)`` (not fitted; the
    bearing noise is still the residual RMS) or None (fit x and yaw).
    Returns a dict of PoseSettings fields.
    """
    from scipy.optimize import least_squares, minimize

    fixed_lidar = not isinstance(lidar_mount, str)
    if fixed_lidar and len(lidar_mount) != 3:
        raise ValueError(f"lidar_mount must be 'full', 'yaw' or (x, y, yaw), got {lidar_mount!r}")
    if not fixed_lidar and lidar_mount not in ("full", "yaw"):
        raise ValueError(f"lidar_mount must be 'full', 'yaw' or (x, y, yaw), got {lidar_mount!r}")
    if camera_mount is not None and len(camera_mount) != 3:
        raise ValueError(f"camera_mount must be None or (x, y, yaw), got {camera_mount!r}")
    g = log.has_gt if use is None else (log.has_gt & np.asarray(use, bool))
    li = np.flatnonzero(g & log.is_lidar)
    z, p = log.lidar[li], log.gt[li]
    li_in = np.hypot(*(z - p).T) < 0.5
    z, p = z[li_in], p[li_in]

    def lres(m):
        m = tuple(lidar_mount) if fixed_lidar else (m if lidar_mount == "full"
                                                   else (0.0, 0.0, m[0]))
        return (ukf.to_sensor_frame(p, m) - z).ravel()

    if fixed_lidar:
        ml = tuple(lidar_mount)
    else:
        ml = least_squares(lres, np.zeros(3 if lidar_mount == "full" else 1)).x
    lsig = float(np.sqrt(np.mean(lres(ml) ** 2)))
    if not fixed_lidar:
        ml = ml if lidar_mount == "full" else (0.0, 0.0, ml[0])

    ci = np.flatnonzero(g & log.is_camera)
    pc, th = log.gt[ci], log.theta[ci]

    def bres(q):
        m = tuple(camera_mount) if camera_mount is not None else (q[0], 0.0, q[1])
        qq = ukf.to_sensor_frame(pc, m)
        return wrap_angle(np.arctan2(qq[:, 1], qq[:, 0]) - th)

    if camera_mount is None:
        qb = least_squares(bres, np.zeros(2)).x
        cm = (float(qb[0]), 0.0, float(qb[1]))
    else:
        qb = None
        cm = tuple(float(v) for v in camera_mount)
    bsig = float(np.sqrt(np.mean(bres(qb) ** 2)))
    rc = np.hypot(*ukf.to_sensor_frame(pc, cm).T)
    rd = np.array([depth_is_valid(a, b, s) for a, b in zip(log.rgb[ci], log.depth[ci])])
    d_res = rc[rd] - log.depth[ci][rd]
    depth_offset = float(np.mean(d_res))
    y_res = log.rgb[ci] - rc
    y_in = np.abs(y_res - np.median(y_res)) < 0.5
    yolo_bias = float(np.mean(y_res[y_in]))

    def sig_ml(res, r):
        def nll(q):
            sg = np.abs(q[0]) + np.abs(q[1]) * r ** 2 + 1e-4
            return np.sum(np.log(sg) + 0.5 * (res / sg) ** 2)
        q = minimize(nll, [0.05, 0.01], method="Nelder-Mead").x
        return float(abs(q[0])), float(abs(q[1]))

    ds0, ds2 = sig_ml(d_res - depth_offset, rc[rd])
    ys0, ys2 = sig_ml(y_res[y_in] - yolo_bias, rc[y_in])
    return {"lidar_mount": tuple(float(v) for v in ml), "lidar_sigma": lsig,
            "camera_mount": cm, "bearing_sigma": bsig, "depth_offset": depth_offset,
            "depth_sigma0": ds0, "depth_sigma_r2": ds2, "yolo_bias": yolo_bias,
            "yolo_sigma0": ys0, "yolo_sigma_r2": ys2}


CALIB_GRID = {
    "lidar_mount": ("full", "yaw"),
    "bias_states": (False, True),
    "range_inflation": (0.0, 0.05, 0.1),
    "q_acc": (1e-4, 3e-4, 1e-3),
    "q_bias": (3e-5, 1e-4, 3e-4),
}


def _settings_from(base: PoseSettings, fit: dict, hp: dict) -> PoseSettings:
    s = base.replace(**fit)
    kw = {"q_acc": float(hp["q_acc"]), "bias_states": bool(hp["bias_states"]),
          "depth_sigma0": s.depth_sigma0 + hp["range_inflation"],
          "yolo_sigma0": s.yolo_sigma0 + hp["range_inflation"]}
    if hp["bias_states"]:
        kw["q_bias"] = float(hp["q_bias"])
    return s.replace(**kw)


def _grid_points(grid: dict):
    import itertools

    keys = list(grid)
    seen = set()
    for vals in itertools.product(*(grid[k] for k in keys)):
        hp = dict(zip(keys, vals))
        if not hp["bias_states"]:
            hp["q_bias"] = None  # irrelevant without bias states
        key = tuple(sorted(hp.items(), key=lambda kv: kv[0]))
        if key not in seen:
            seen.add(key)
            yield hp


def cross_validate(log: PoseLog, hp: dict, base: PoseSettings = REAL_CAR, folds: int = 2,
                   skip_first_s: float = 1.0) -> tuple:
    """Blocked (contiguous-in-time) ``folds``-fold cross-validation of hyperparameters ``hp``:
    for each block, the sensor models are fitted on the other blocks, the causal filter is run
    over the whole log and scored on the held-out block only. Returns RMSE ``(x, y)`` [m]."""
    t = log.t - log.t[0]
    edges = np.linspace(0.0, t[-1] + 1e-9, folds + 1)
    errs = []
    for k in range(folds):
        test = (t >= edges[k]) & (t < edges[k + 1])
        fit = sensor_fit(log, base, use=~test, lidar_mount=hp["lidar_mount"])
        rep = replay_log(log, _settings_from(base, fit, hp))
        sc = np.flatnonzero(test & log.has_gt & (t > skip_first_s))
        errs.append(rep.x[sc, :2] - log.gt[sc])
    e = np.concatenate(errs)
    return tuple(float(v) for v in np.sqrt(np.mean(e ** 2, axis=0)))


def calibrate(log: PoseLog, base: PoseSettings = REAL_CAR, grid: dict | None = None,
              folds: int = 2, skip_first_s: float = 1.0, verbose: bool = False) -> tuple:
    """Calibrate the estimator on one log (meant for ``logged_data.csv`` only).

    1. Sensor models by least squares against ground truth (:func:`sensor_fit`).
    2. Model structure and noise hyperparameters (LiDAR mount dof, online camera range-bias
       states, range-noise inflation, ``q_acc``, ``q_bias``) by a grid search minimising the
       blocked cross-validated causal RMSE x + y (:func:`cross_validate`). Cross-validation
       (not the in-sample RMSE) is what exposes an over-confident sensor model: the camera range
       biases drift between the near and the far half of a run.
    3. Sensor models refitted on the whole log with the chosen hyperparameters.

    Returns ``(settings, report)``; ``report`` has the chosen hyperparameters, their CV RMSE,
    the full CV table and the sensor fit. Fields not calibrated are taken from ``base``.
    """
    grid = CALIB_GRID if grid is None else grid
    table = []
    for hp in _grid_points(grid):
        cv = cross_validate(log, hp, base, folds, skip_first_s)
        table.append((cv[0] + cv[1], hp, cv))
        if verbose:
            print(f"  cv {hp} -> x {cv[0]:.4f} y {cv[1]:.4f}", flush=True)
    table.sort(key=lambda r: r[0])
    _, hp, cv = table[0]
    fit = sensor_fit(log, base, lidar_mount=hp["lidar_mount"])
    best = _settings_from(base, fit, hp)
    return best, {"hyperparameters": hp, "cv_rmse": list(cv), "sensor_fit": fit,
                  "table": [(h, list(c)) for _, h, c in table]}


# --------------------------------------------------------------------------- plotting
def plot_log(log: PoseLog, ev: dict, out_path, rows=None) -> None:
    """Plot estimate, each sensor and ground truth over time (x and y panels) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = parse_rows(rows, log.n)
    rep = ev["replay"]
    t = log.t - log.t[0]
    li = idx[log.is_lidar[idx]]
    ci = idx[log.is_camera[idx]]
    cs = np.c_[np.cos(log.theta[ci]), np.sin(log.theta[ci])]
    g = idx[log.has_gt[idx]]
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for a, ax in enumerate(axes):
        ax.plot(t[g], log.gt[g, a], "k-", lw=2, label="ground truth (OptiTrack)")
        ax.plot(t[li], log.lidar[li, a], "o", ms=4, color="tab:green", label="LiDAR")
        ax.plot(t[ci], (log.depth[ci, None] * cs)[:, a], ".", ms=4, color="tab:purple",
                label="depth")
        ax.plot(t[ci], (log.rgb[ci, None] * cs)[:, a], "x", ms=3, color="tab:orange",
                label="YOLO")
        ax.plot(t[idx], log.paper_ukf[idx, a], "-", color="tab:gray", lw=1, label="paper UKF")
        ax.plot(t[idx], rep.x[idx, a], "-", color="tab:red", lw=1.5, label="this UKF (causal)")
        if "smoothed" in ev:
            ax.plot(t[idx], ev["smoothed"][idx, a], "--", color="tab:blue", lw=1.2,
                    label="RTS smoother (offline)")
        ax.set_ylabel(("x", "y")[a] + " [m]")
        ax.grid(alpha=0.3)
    r = ev["rmse"]
    axes[0].set_title(f"{Path(log.path).name}: UKF RMSE x {r['ukf'][0]:.4f} / y "
                      f"{r['ukf'][1]:.4f} m (paper {r['paper_ukf'][0]:.4f} / "
                      f"{r['paper_ukf'][1]:.4f})")
    axes[0].legend(fontsize=7, ncol=4, loc="best")
    axes[1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
