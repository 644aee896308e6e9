"""Evaluation: metrics of the baselines (checkpoint none), the report files and the last line."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxrace.eval import evaluate as E


def test_parse_opponent_and_driver_errors():
    assert E.parse_opponent("self") is None
    d = E.parse_opponent("pure_pursuit:2")
    assert d.kind == "pure_pursuit" and d.speed == 2.0
    assert E.parse_opponent("follow_the_gap").speed == 1.5
    for bad in ("bogus", "pure_pursuit:fast", "pure_pursuit:-1"):
        with pytest.raises(ValueError):
            E.parse_opponent(bad)
    with pytest.raises(ValueError, match="driver kind"):
        E.Driver("teleport")


def test_summarize_ranges():
    n = 5
    z = np.zeros(n)
    rec = {"crashed": np.array([1, 0, 0, 0, 0.]), "wall": np.array([1, 0, 0, 0, 0.]), "car": z,
               "opp_crashed": z, "timeout": np.array([0, 1, 1, 1, 1.]), "ahead": np.array([0, 1, 0, 0, 0.]),
               "overtakes": np.array([0, 1, 0, 0, 0.]), "laps": np.array([0, 1, 1, 0, 0.]),
               "lap_time": np.array([0, 30, 34, 0, 0.]), "best_lap_time": np.array([0, 30, 34, 0, 0.]),
               "t_overtake": np.array([-1, 4.0, -1, -1, -1]), "distance": z + 10, "time": z + 40,
               "steps": z + 800, "lat_sum": z + 80, "dsteer_sum": z + 4, "speed_sum": z + 1600}
    m = E.summarize(rec, 28.0, 0.05)
    assert m["episodes"] == 5 and m["overtake_success"] == pytest.approx(0.2)
    assert m["collision_rate"] == pytest.approx(0.2) and m["wall_collision_rate"] == 0.2
    assert m["time_to_overtake_s"] == 4.0 and m["lap_time_s"] == 32.0
    assert m["lap_time_ratio"] == pytest.approx(32 / 28)
    assert m["lateral_dev_m"] == pytest.approx(0.1)
    assert m["steer_rate_rad_s"] == pytest.approx(4 / (800 * 0.05))
    assert set(E.METRIC_KEYS) <= set(m)


def test_script_baselines_report(tmp_path, capsys):
    from jaxrace.cli import evaluate

    out = tmp_path / "ev"
    rc = evaluate.main(["none", "--episodes", "6", "--max-time", "4", "--track", "default",
                        "--out", str(out), "--replay-frames", "6"])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    last = json.loads(lines[-1])
    for k in ("overtake_success", "collision_rate", "time_to_overtake_s", "lap_time_s",
              "lap_time_ratio", "episodes", "per_track"):
        assert k in last
    assert last["episodes"] == 6 and len(last["per_track"]) == 2
    doc = json.loads((out / "report.json").read_text())
    assert {r["label"] for r in doc["rows"]} == {"pure_pursuit:2.5", "follow_the_gap:2"}
    for r in doc["rows"]:
        for k in ("overtake_success", "collision_rate", "wall_collision_rate",
                  "car_collision_rate", "lap_rate", "timeout_rate"):
            assert 0.0 <= r[k] <= 1.0
        assert r["lap_time_ref_s"] > 0 and r["lateral_dev_m"] >= 0
        assert r["steer_rate_rad_s"] >= 0 and 0 < r["mean_speed_m_s"] <= 3.0
        # a 4 s episode cannot complete a lap of the default track
        assert r["laps"] == 0 and r["lap_time_s"] is None
    pp = next(r for r in doc["rows"] if r["label"].startswith("pure"))
    assert pp["lateral_dev_m"] < 0.1  # pure pursuit tracks the raceline closely
    md = (out / "report.md").read_text()
    assert "| driver |" in md and "trajectory_" in md
    pics = doc["pictures"][0]
    for f in [pics["trajectory"], pics["bars"], *pics["replay"]]:
        p = out / f
        assert p.is_file() and p.stat().st_size > 1000


def test_make_episodes_needs_policy(tmp_path):
    from jaxrace.tracks.registry import load_trackset

    ts, _ = load_trackset(["default"])
    env, envp = E.eval_env(ts, max_time=1.0)
    with pytest.raises(ValueError, match="policy"):
        E.make_episodes(env, envp, E.Driver("policy"), None)
    run = E.make_episodes(env, envp, E.Driver("pure_pursuit", 1.0), E.Driver("pure_pursuit"))
    with pytest.raises(ValueError, match="keys"):
        run(None, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="start_gap"):
        E.eval_env(ts, start_gap=(5.0, 1.0))
