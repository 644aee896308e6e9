#!/usr/bin/env python
"""Score the opponent-pose estimator on a real-car log (causal replay), or calibrate it.

  python scripts/estimate_pose.py --log FILE.csv [--rows 9:246] [--plot OUT.png] [--smoother] --json
  python scripts/estimate_pose.py --calibrate --log logged_data.csv

``--rows A:B``: 1-based data rows, inclusive, as the log README counts them (9:246 = the paper's
rows, file lines 10-247). The filter is fed every row from the first up to B; rows A..B are
scored with the estimate right after their own update. The last line printed is one JSON
object (with --json): {"rmse": {"lidar", "depth", "yolo", "ukf", "paper_ukf"[, "smoother"]}:
[x, y], "rows", "file"}; "ukf" is always the causal filter, "smoother" the offline RTS pass.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxrace.perception import logs as L
from jaxrace.perception.settings import CALIBRATED_FIELDS, REAL_CAR


def _resolve(path: str) -> Path:
    p = Path(path)
    if p.exists():
        return p
    alt = Path(__file__).resolve().parents[2] / "shared" / "reference" / "real_logs" / p.name
    return alt if alt.exists() else p


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--log", required=True, help="UKF_logger CSV (name alone: looked up in "
                    "../shared/reference/real_logs too)")
    ap.add_argument("--rows", default=None, help="A:B, 1-based inclusive data rows to score")
    ap.add_argument("--plot", default=None, help="write a PNG of estimate/sensors/truth")
    ap.add_argument("--smoother", action="store_true", help="also score the offline RTS smoother")
    ap.add_argument("--json", action="store_true", help="print the JSON summary as last line")
    ap.add_argument("--calibrate", action="store_true",
                    help="re-run the calibration on this log and print the chosen settings")
    a = ap.parse_args(argv)
    try:
        log = L.read_log(_resolve(a.log))
    except ValueError as e:
        ap.error(str(e))

    if a.calibrate:
        s, rep = L.calibrate(log, verbose=False)
        print(f"calibrated on {Path(log.path).name}: hyperparameters {rep['hyperparameters']}, "
              f"CV RMSE x {rep['cv_rmse'][0]:.4f} y {rep['cv_rmse'][1]:.4f} m")
        for name in CALIBRATED_FIELDS:
            print(f"    {name} = {getattr(s, name)!r}")
        chosen = {k: getattr(s, k) for k in CALIBRATED_FIELDS}
        diff = {k: (getattr(REAL_CAR, k), v) for k, v in chosen.items()
                if (v != getattr(REAL_CAR, k) and not _close(v, getattr(REAL_CAR, k)))}
        print("differs from settings.py defaults:" if diff else "matches settings.py defaults",
              diff if diff else "")
        if a.json:
            print(json.dumps({"calibrated": chosen, "hyperparameters": rep["hyperparameters"],
                              "cv_rmse": rep["cv_rmse"], "file": Path(log.path).name}))
        return 0

    try:
        ev = L.evaluate_log(log, REAL_CAR, a.rows, smoother=a.smoother, skip_first_s=1.0)
    except ValueError as e:
        ap.error(str(e))
    r = ev["rmse"]
    print(f"{ev['file']}: {ev['rows']} scored rows" + (f" (rows {a.rows})" if a.rows else ""))
    print("single sensors, paper method (no offsets), RMSE x / y [m]:")
    for k in ("lidar", "depth", "yolo", "paper_ukf"):
        print(f"  {k:10s} {r[k][0]:.4f} / {r[k][1]:.4f}")
    print(f"this UKF (causal)      {r['ukf'][0]:.4f} / {r['ukf'][1]:.4f}   "
          f"max error after 1 s {ev['max_error']:.3f} m, LiDAR rows gated out "
          f"{ev['n_rejected_lidar']}")
    if a.smoother:
        print(f"RTS smoother (offline) {r['smoother'][0]:.4f} / {r['smoother'][1]:.4f}")
    if a.plot:
        L.plot_log(log, ev, a.plot, a.rows)
        print(f"plot written to {a.plot}")
    if a.json:
        keys = ("lidar", "depth", "yolo", "ukf", "paper_ukf") + (("smoother",) if a.smoother
                                                                   else ())
        out = {"rmse": {k: [round(v, 6) for v in r[k]] for k in keys},
               "rows": ev["rows"], "file": ev["file"]}
        print(json.dumps(out))
    return 0


def _close(a, b) -> bool:
    try:
        if isinstance(a, tuple):
            return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
        return abs(float(a) - float(b)) <= 1e-5 * max(1.0, abs(float(b)))
    except (TypeError, ValueError):
        return False


if __name__ == "__main__":
    raise SystemExit(main())
