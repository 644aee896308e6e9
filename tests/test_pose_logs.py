"""Real-car logs (issue 9): reader, the paper's table, causal replay, gating, targets, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, shared_path

from jaxrace.perception import logs
from jaxrace.perception.settings import CALIBRATED_FIELDS, REAL_CAR

OUTLIER_FILE_LINES = (183, 193, 194, 195, 197, 198)  # LiDAR rows > 0.5 m off (README)


@pytest.fixture(scope="module")
def bad():
    return logs.read_log(shared_path("reference", "real_logs", "logged_data.csv"))


@pytest.fixture(scope="module")
def good():
    return logs.read_log(shared_path("reference", "real_logs", "logged_data_good.csv"))


@pytest.fixture(scope="module")
def good_eval(good):
    return logs.evaluate_log(good, REAL_CAR, "9:246", smoother=True, skip_first_s=1.0)


@pytest.fixture(scope="module")
def bad_eval(bad):
    return logs.evaluate_log(bad, REAL_CAR, None, smoother=True, skip_first_s=1.0)


def test_reader(bad, good):
    for log, n, n1, n2, nfb in ((bad, 198, 53, 145, 21), (good, 254, 74, 180, 26)):
        assert log.n == n and log.is_lidar.sum() == n1 and log.is_camera.sum() == n2
        assert log.depth_fallback.sum() == nfb
        assert np.all(np.diff(log.t) > 0) and 1.7e9 < log.t[0] < 1.8e9  # Unix seconds
        assert np.all(np.abs(log.gt) < 5.0)  # metres
        assert np.all(np.abs(log.theta) < 1.0)  # radians (camera FOV)
        assert np.all(log.rgb[log.is_lidar] == 0) and np.all(log.lidar[log.is_camera] == 0)
    assert not bad.has_gt[0] and bad.has_gt[1:].all() and good.has_gt.all()
    assert bad.t[-1] - bad.t[0] == pytest.approx(81.796, abs=1e-3)
    assert good.t[-1] - good.t[0] == pytest.approx(106.514, abs=1e-3)


def test_row_ranges(good):
    idx = logs.parse_rows("9:246", good.n)
    assert idx[0] == 8 and idx[-1] == 245 and len(idx) == 238
    with pytest.raises(ValueError, match="row range"):
        logs.parse_rows("0:10", good.n)
    with pytest.raises(ValueError, match="A:B"):
        logs.parse_rows("9-246", good.n)


def test_paper_table_reproduced(good):
    t = logs.single_sensor_rmse(good, logs.parse_rows("9:246", good.n))
    for k, ref in logs.PAPER_TABLE.items():
        assert round(t[k][0], 4) == ref[0] and round(t[k][1], 4) == ref[1], k
    assert (t["lidar"][2], t["depth"][2], t["yolo"][2], t["paper_ukf"][2]) == (66, 172, 172, 238)


def test_replay_deterministic_and_causal(good):
    a = logs.replay_log(good, REAL_CAR)
    b = logs.replay_log(good, REAL_CAR)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
    part = logs.replay_log(good, REAL_CAR, upto=100)  # later rows cannot change earlier output
    assert np.array_equal(part.x, a.x[:100])


def test_outlier_lidar_rows_rejected(bad, bad_eval):
    rep = bad_eval["replay"]
    rejected = np.flatnonzero(bad.is_lidar & ~rep.accepted & ~rep.reinit)
    assert tuple(rejected + 2) == OUTLIER_FILE_LINES  # exactly these, by file line
    err = np.hypot(*(bad.lidar - bad.gt).T)
    assert np.all(err[rejected] > 0.5)


def test_targets_good(good_eval):
    r = good_eval["rmse"]
    assert good_eval["rows"] == 238
    ux, uy = r["ukf"]
    assert ux < 0.0816 and uy < 0.0531  # below the paper's UKF
    assert ux < 0.0430 and uy < 0.0575  # below the best single sensor per axis
    assert r["smoother"] != r["ukf"]    # reported separately


def test_targets_bad(bad_eval):
    assert bad_eval["max_error"] < 0.3  # no estimate > 0.3 m off after the first second
    assert bad_eval["rows"] == 197


def test_smoother_is_offline(good):
    rep = logs.replay_log(good, REAL_CAR)
    xs, Ps = logs.rts_smooth(rep)
    assert np.allclose(xs[-1], rep.x[-1])  # last sample: nothing later to use
    assert not np.allclose(xs[:-1], rep.x[:-1])
    assert np.all(np.diagonal(Ps, axis1=1, axis2=2) <= np.diagonal(rep.P, axis1=1, axis2=2)
                  + 1e-12)


def test_calibration_reproduces_defaults(bad):
    """The defaults in settings.py are what calibrate() returns on logged_data.csv (grid cut
    to the chosen point to keep the test short; the full search is --calibrate)."""
    grid = {"lidar_mount": ("yaw",), "bias_states": (True,), "range_inflation": (0.0,),
            "q_acc": (REAL_CAR.q_acc,), "q_bias": (REAL_CAR.q_bias,)}
    s, _ = logs.calibrate(bad, REAL_CAR, grid=grid)
    for k in CALIBRATED_FIELDS:
        a, b = getattr(s, k), getattr(REAL_CAR, k)
        assert np.allclose(a, b, rtol=1e-5, atol=1e-9), (k, a, b)


def _write(path: Path, header: str, rows):
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")


HEADER = ("flag,timestamp,UKF_px,UKF_py,UKF_pz,UKF_qx,UKF_qy,UKF_qz,UKF_qw,UKF_vx,UKF_vy,"
          "UKF_vz,UKF_wx,UKF_wy,UKF_wz,rgb,depth,yaw,theta,lidar_x,lidar_y,gt_x,gt_y,gt_yaw")


def _row(flag, t):
    r = [flag, t] + [0.0] * 22
    if flag == 2:
        r[15], r[16], r[18] = 1.0, 0.9, 0.1
    else:
        r[19], r[20] = 1.0, 0.1
    r[21], r[22] = 1.0, 0.1
    return r


def test_bad_files_raise(tmp_path):
    ok = tmp_path / "ok.csv"
    _write(ok, HEADER, [_row(2, 1.0), _row(1, 2.0)])
    assert logs.read_log(ok).n == 2
    p = tmp_path / "missing.csv"
    _write(p, HEADER.replace(",depth", ""), [_row(2, 1.0)[:16] + _row(2, 1.0)[17:]])
    with pytest.raises(ValueError, match="missing column.*depth"):
        logs.read_log(p)
    p = tmp_path / "time.csv"
    _write(p, HEADER, [_row(2, 1.0), _row(1, 2.0), _row(2, 2.0)])
    with pytest.raises(ValueError, match="timestamps not strictly increasing"):
        logs.read_log(p)
    p = tmp_path / "flag.csv"
    _write(p, HEADER, [_row(3, 1.0)])
    with pytest.raises(ValueError, match="flag"):
        logs.read_log(p)
    with pytest.raises(ValueError, match="not found"):
        logs.read_log(tmp_path / "nope.csv")


def test_script_json_last_line(tmp_path):
    log = shared_path("reference", "real_logs", "logged_data_good.csv")
    png = tmp_path / "good.png"
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "estimate_pose.py"), "--log",
                        str(log), "--rows", "9:246", "--smoother", "--plot", str(png), "--json"],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["rows"] == 238 and out["file"] == "logged_data_good.csv"
    assert set(out["rmse"]) == {"lidar", "depth", "yolo", "ukf", "paper_ukf", "smoother"}
    assert out["rmse"]["paper_ukf"] == pytest.approx([0.0816, 0.0531], abs=5e-5)
    assert png.stat().st_size > 10_000
