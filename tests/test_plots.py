"""Pictures: existence, size and non-blank content (synthetic traces; no env rollouts)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from jaxrace.eval import plots
from jaxrace.tracks.registry import load_trackset


@pytest.fixture(scope="module")
def track():
    return load_trackset(["default"])[1][0]


def _nonblank(path, min_bytes=2000):
    assert path.is_file() and path.stat().st_size > min_bytes
    im = Image.open(path)
    im.seek(0)
    a = np.asarray(im.convert("RGB"), float)
    assert a.shape[0] > 50 and a.shape[1] > 50
    assert a.std() > 0
    return im


def _trace(track, t=40):
    line = track.line
    k = np.arange(t)
    i0, i1 = (3 * k) % len(line), (3 * k + 20) % len(line)
    pose = np.stack([line[i0][:, [1, 2, 3]], line[i1][:, [1, 2, 3]]], 1)  # (T, 2, 3)
    speed = np.stack([np.linspace(0, 2.5, t), np.full(t, 1.5)], 1)
    ot = (k > 25).astype(int)
    crashed = np.zeros((t, 2), bool)
    crashed[-1, 0] = True
    scan = np.full((t, 1080), 4.0)
    scan[:, ::7] = np.inf
    est = pose[:, 1] + 0.1
    est[:5] = np.nan
    return {"pose": pose, "speed": speed, "overtakes": ot, "crashed": crashed, "live": np.ones(t, bool),
                "time": k * 0.05, "scan": scan, "est_pose": est}


def test_trajectory_png(track, tmp_path):
    p = plots.plot_trajectory(track, _trace(track), tmp_path / "traj.png", title="t")
    _nonblank(p)


def test_replay_gif(track, tmp_path):
    files = plots.make_replay(track, _trace(track), tmp_path / "replay", stride=5, mp4=False)
    im = _nonblank(files[0])
    assert files[0].suffix == ".gif" and im.n_frames >= 5


def test_replay_bad_trace(track, tmp_path):
    with pytest.raises(ValueError, match="lacks"):
        plots.make_replay(track, {"pose": np.zeros((3, 2, 3))}, tmp_path / "x")


def test_training_curves(tmp_path):
    f = tmp_path / "metrics.csv"
    with f.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["update", "agent_steps", "return", "ahead",
                                           "collisions", "entropy"])
        w.writeheader()
        for u in range(1, 41):
            w.writerow({"update": u, "agent_steps": u * 2048, "return": np.log(u) + 0.1 * (u % 3),
                        "ahead": "nan" if u < 3 else u / 40, "collisions": 1 - u / 40,
                        "entropy": 1.0 / u})
    _nonblank(plots.plot_training_curves(f, tmp_path / "curves.png"))
    with pytest.raises(FileNotFoundError):
        plots.plot_training_curves(tmp_path / "missing.csv", tmp_path / "x.png")


def test_sweep_comparison_and_bars(tmp_path):
    rows = [{"setting": i, "lr": lr, "final_return_mean": 1.0 + i, "final_return_std": 0.2,
             "final_ahead_mean": 0.1 * i, "final_ahead_std": 0.05} for i, lr in
            enumerate([1e-4, 3e-4, 1e-3])]
    f = tmp_path / "results.json"
    f.write_text(json.dumps({"results": rows}))
    _nonblank(plots.plot_sweep_comparison(f, tmp_path / "sweep.png"))
    ev = [{"label": "a", "overtake_success": 0.5, "collision_rate": 0.1, "lap_rate": 1.0},
          {"label": "b", "overtake_success": 0.0, "collision_rate": None}]
    _nonblank(plots.plot_metric_bars(ev, tmp_path / "bars.png"))
