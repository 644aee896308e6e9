"""Latency of one car-node cycle (scan in, command out) of jaxrace.car.CarController on one core.

    python scripts/bench_car_node.py [policy.npz] [--cycles 4000] [--cpu 0] [--json]

The node's whole logic without ROS: `CarController.on_scan` (watchdogs, scan check, opponent
estimator, observation, policy forward, clipping), fed a synthetic drive at 40 Hz in the
circular corridor of the car tests (tests/car_helpers.py): the ego on the raceline, the
opponent's body box 2.4 m ahead in the scan, ideal camera detections at 10 Hz. Without a
policy file a random 256-256 tanh network (the trainer's default size) is written. numpy is
pinned to one CPU core (BLAS threads 1).

Modes, each timed over the same cycles: "estimator" (the car's configuration: the LiDAR
detector at --lidar-rate, 1.5 Hz by default, and the camera frames, run in `after_command`
once the command is out), "estimator_in_cycle" (the same with defer_estimator off: the
estimator inside the scan-to-command path), "estimator_lidar_every_scan" (deferred, the detector
on every scan) and "no_opponent" (estimator off). Reported per mode: p50 / p90 / p99 / max of
the cycle (on_scan: scan in, command out, ms), the share of cycles within the 1 ms budget, the
after_command times, and the p50 of cycles with and without a LiDAR detection. The last line
printed is one JSON object (cycle_ms_p50 / cycle_ms_p99: mode "estimator"). Contended machines
read high.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the synthetic corridor of the car tests

from car_helpers import (
    ANGLE_INC,
    ANGLE_MIN,
    RADIUS,
    camera_frame,
    wall_scan,
    write_policy,
)

from jaxrace.car import CarController, ControllerConfig, Policy
from jaxrace.car.controller import LaserScan, Odometry

BUDGET_MS = 1.0
SCAN_HZ = 40.0


def drive(n: int, speed: float = 2.0, gap: float = 2.4, n_distinct: int = 400):
    """n cycles of (scan, ego odometry, opponent pose, time); scans repeat every n_distinct."""
    dt = 1.0 / SCAN_HZ
    out, cache = [], {}
    for k in range(n):
        t = k * dt
        th = speed * t / RADIUS
        ego = Odometry(RADIUS * math.cos(th), RADIUS * math.sin(th), th + math.pi / 2, speed,
                       0.0, speed / RADIUS, t)
        tho = th + gap / RADIUS
        opp = (RADIUS * math.cos(tho), RADIUS * math.sin(tho), tho + math.pi / 2)
        j = k % n_distinct
        if j not in cache:
            cache[j] = wall_scan(ego[:3], opp=opp)
        out.append((LaserScan(cache[j], ANGLE_MIN, ANGLE_INC, t), ego, opp, t))
    return out


def run(policy: Policy, cfg: ControllerConfig, cycles, warmup: int) -> dict:
    from jaxrace.perception.settings import REAL_CAR, SIM_SETTINGS

    est_settings = REAL_CAR if cfg.estimator_settings == "real" else SIM_SETTINGS
    ctl = CarController(policy, cfg, log=lambda m: None)
    est = ctl.estimator  # its detector-run counter marks the cycles that run the detector
    fired = lambda: 0 if est is None else est.n_lidar
    times, after, detect, stops = [], [], [], 0
    for k, (scan, ego, opp, t) in enumerate(cycles):
        ctl.on_pose(ego)
        if cfg.opponent == "estimator" and k % 4 == 0:
            ctl.on_detection(camera_frame(ego, opp, est_settings.camera_mount,
                                          est_settings.depth_offset, cfg.range_model, t))
        n_fired = fired()
        t0 = time.perf_counter_ns()
        cmd = ctl.on_scan(scan)
        t1 = time.perf_counter_ns()
        ctl.after_command()  # the node's share after publishing (deferred estimator)
        t2 = time.perf_counter_ns()
        if k >= warmup:
            times.append((t1 - t0) * 1e-6)
            after.append((t2 - t1) * 1e-6)
            detect.append(fired() > n_fired)
            stops += cmd.reason is not None
    a = np.array(times)
    det = np.array(detect)
    res = {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
           "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()),
           "mean_ms": float(a.mean()), "within_budget": float((a <= BUDGET_MS).mean()),
           "cycles": int(len(a)), "stops": int(stops),
           "opponent_tracked": float(ctl.opponent_ok)}
    if ctl.estimator is not None:
        b = np.array(after)
        res["after_command_p50_ms"] = float(np.percentile(b, 50))
        res["after_command_p99_ms"] = float(np.percentile(b, 99))
        res["after_command_max_ms"] = float(b.max())
        res["p50_ms_lidar_detect"] = float(np.median(a[det])) if det.any() else None
        res["p50_ms_predict_only"] = float(np.median(a[~det])) if (~det).any() else None
        res["lidar_detect_cycles"] = int(det.sum())
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("policy", nargs="?", help="policy file (default: random 256-256 network)")
    ap.add_argument("--cycles", type=int, default=4000, help="timed cycles per mode")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--lidar-rate", type=float, default=ControllerConfig().lidar_rate)
    ap.add_argument("--settings", choices=("real", "sim"), default="sim",
                    help="estimator settings (sim: camera-initialised tracks, as simulated)")
    ap.add_argument("--cpu", type=int, default=None, help="core to pin to (default: first)")
    ap.add_argument("--json", action="store_true", help="only the JSON line")
    args = ap.parse_args(argv)
    log = (lambda *a: None) if args.json else print

    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    core = args.cpu if args.cpu is not None else (cpus[0] if cpus else None)
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    with tempfile.TemporaryDirectory() as tmp:
        path = args.policy or write_policy(Path(tmp) / "policy.npz", hidden=(256, 256))
        policy = Policy.load(path)
    cycles = drive(args.cycles + args.warmup)
    base = dict(estimator_settings=args.settings)
    modes = {
        "estimator": ControllerConfig(opponent="estimator", lidar_rate=args.lidar_rate, **base),
        "estimator_in_cycle": ControllerConfig(opponent="estimator", lidar_rate=args.lidar_rate,
                                               defer_estimator=False, **base),
        "estimator_lidar_every_scan": ControllerConfig(opponent="estimator",
                                                       lidar_rate=SCAN_HZ, **base),
        "no_opponent": ControllerConfig(opponent="none"),
    }
    out = {"budget_ms": BUDGET_MS, "core": core, "scan_hz": SCAN_HZ,
           "hidden": policy.meta.get("hidden"), "lidar_rate_hz": args.lidar_rate,
           "settings": args.settings, "numpy": np.__version__,
           "python": ".".join(map(str, sys.version_info[:3]))}
    for name, cfg in modes.items():
        r = run(policy, cfg, cycles, args.warmup)
        out[name] = r
        log(f"{name:28s} p50 {r['p50_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms  max "
            f"{r['max_ms']:.3f} ms  within {BUDGET_MS} ms: {100 * r['within_budget']:.1f} %")
    out["cycle_ms_p50"] = out["estimator"]["p50_ms"]
    out["cycle_ms_p99"] = out["estimator"]["p99_ms"]
    out["meets_budget_p99"] = bool(out["estimator"]["p99_ms"] <= BUDGET_MS)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
