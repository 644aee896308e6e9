"""Evaluation metric definitions on hand-made trajectories (synthetic car states, no env)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.eval import metrics as M
from jaxrace.vehicle import CAR_LENGTH

DT = 0.05
_fold = jax.jit(M.fold_step)


def episode(ego, opp, crash_at=None, wall=(False, False), contact=False, nonfinite=None,
            laps_at=()):
    """The record of one episode whose cars' race positions (m) are the arrays ego, opp.

    crash_at: step index of a crash (the episode ends there) with wall flags per car and/or
    car contact; nonfinite: (T, 2) bool of non-finite actions; laps_at: steps completing a lap
    of the ego (its lap time = time since the previous one).
    """
    ego, opp = np.asarray(ego, np.float32), np.asarray(opp, np.float32)
    n = len(ego)
    rec = M.init_record(jnp.asarray([ego[0], opp[0]]))
    laps, last = 0, 0.0
    for t in range(1, n):
        crash = crash_at == t
        w = np.asarray(wall) & crash
        c = np.asarray([contact, contact]) & crash
        new_lap = t in laps_at
        if new_lap:
            laps += 1
        lap_time = t * DT - last if new_lap else 0.0
        last = t * DT if new_lap else last
        v = {"race_pos": jnp.asarray([ego[t], opp[t]]), "crashed": jnp.asarray(w | c),
             "wall": jnp.asarray(w), "car": jnp.asarray(c),
             "timeout": jnp.asarray(t == n - 1), "time": jnp.float32(t * DT),
             "new_lap": jnp.asarray([new_lap, False]), "lap_time": jnp.float32([lap_time, 0]),
             "laps": jnp.asarray([laps, 0]), "lat": jnp.zeros(2), "speed": jnp.ones(2),
             "dsteer": jnp.zeros(2),
             "nonfinite": jnp.asarray(nonfinite[t] if nonfinite is not None else [False] * 2)}
        done = jnp.asarray(bool(crash) or t == n - 1)
        rec = _fold(rec, v, done, CAR_LENGTH)
    return {k: np.asarray(x) for k, x in rec.items()}


def batch(*recs):
    return {k: np.stack([r[k] for r in recs]) for k in recs[0]}


def line(a, b, n=101):
    return np.linspace(a, b, n)


def test_clean_pass_is_a_success_with_its_time():
    # ego from 3 m behind to 2 m ahead at constant relative speed: lead = -3 + 5 t / 5 s
    r = episode(line(0, 15), line(3, 13))
    m = M.summarize(batch(r), DT)
    assert m["overtake_success"] == 1.0 and m["overtake_rate"] == 1.0
    lead = line(0, 15) - line(3, 13)
    t_pass = np.argmax(lead >= CAR_LENGTH) * DT
    assert m["time_to_overtake_s"] == pytest.approx(t_pass, abs=1e-5)
    assert m["collision_rate"] == 0 and m["timeout_rate"] == 1.0


def test_opponent_solo_crash_is_not_a_success():
    # the opponent hits a wall while the ego is still behind
    r1 = episode(line(0, 5), line(3, 6), crash_at=60, wall=(False, True))
    # ... or after the ego already leads by two car lengths
    r2 = episode(line(0, 15), line(3, 13), crash_at=90, wall=(False, True))
    m = M.summarize(batch(r1, r2), DT)
    assert m["overtake_success"] == 0.0
    assert m["opponent_solo_crash_rate"] == 1.0 and m["collision_rate"] == 0.0
    assert m["time_to_overtake_s"] is None


def test_pass_then_repass_is_not_a_success():
    ego = np.concatenate([line(0, 10, 51), line(10.05, 12, 50)])
    opp = np.concatenate([line(3, 8, 51), line(8.1, 14, 50)])  # opponent back ahead at the end
    r = episode(ego, opp)
    assert r["lead_final"] < 0
    m = M.summarize(batch(r), DT)
    assert m["overtake_success"] == 0.0 and m["overtake_rate"] == 1.0
    # pass, re-pass, pass again and keep it: a success, timed at the last pass
    ego2 = np.concatenate([ego, line(12.2, 20, 40)])
    opp2 = np.concatenate([opp, line(14.05, 16, 40)])
    r2 = episode(ego2, opp2)
    m2 = M.summarize(batch(r2), DT)
    assert m2["overtake_success"] == 1.0
    lead = ego2 - opp2
    last_behind = np.nonzero(lead <= 0)[0].max()
    t_last = (last_behind + np.argmax(lead[last_behind:] >= CAR_LENGTH)) * DT
    assert m2["time_to_overtake_s"] == pytest.approx(t_last, abs=1e-5)


def test_half_a_car_length_is_not_a_pass():
    r = episode(line(0, 10), line(3, 10 - CAR_LENGTH / 2))
    m = M.summarize(batch(r), DT)
    assert r["lead_final"] == pytest.approx(CAR_LENGTH / 2, abs=1e-4)
    assert m["overtake_success"] == 0.0 and m["overtake_rate"] == 0.0


def test_contact_during_a_pass_is_not_a_success():
    # side by side at step 60 (lead ~0), contact; both cars crash, the episode ends
    r = episode(line(0, 15), line(3, 13), crash_at=70, contact=True)
    m = M.summarize(batch(r), DT)
    assert m["overtake_success"] == 0.0
    assert m["collision_rate"] == 1.0 and m["car_collision_rate"] == 1.0
    assert m["opponent_solo_crash_rate"] == 0.0 and m["timeout_rate"] == 0.0


def test_starting_ahead_is_not_an_overtake():
    r = episode(line(3, 15), line(0, 10))
    m = M.summarize(batch(r), DT)
    assert m["overtake_success"] == 0.0 and m["overtake_rate"] == 0.0


def test_nonfinite_actions_counted_per_driver_and_flagged():
    nf = np.zeros((101, 2), bool)
    nf[[5, 6, 7], 0] = True
    nf[9, 1] = True
    m = M.summarize(batch(episode(line(0, 5), line(3, 6), nonfinite=nf)), DT)
    assert m["nonfinite_actions_ego"] == 3 and m["nonfinite_actions_opponent"] == 1
    assert m["nonfinite_actions_flag"] is True
    clean = M.summarize(batch(episode(line(0, 5), line(3, 6))), DT)
    assert clean["nonfinite_actions_flag"] is False


def test_laps_references_and_traffic_loss():
    # laps at steps 40 (2.0 s from the start) and 70 (flying lap 1.5 s)
    r = episode(line(0, 5), line(3, 6), laps_at=(40, 70))
    solo = M.summarize_solo(batch(r))
    assert solo["start_lap_time_s"] == pytest.approx(2.0) and solo["lap_time_s"] == pytest.approx(1.5)
    race = M.summarize(batch(episode(line(0, 5), line(3, 6), laps_at=(50,))), DT)
    assert race["race_lap_time_s"] == pytest.approx(2.5)
    row = M.with_references(race, solo, {"lap_time_s": 1.2})
    assert row["solo_lap_ratio"] == pytest.approx(1.5 / 1.2)
    assert row["solo_flying_lap_rate"] == 1.0
    slow = M.summarize_solo(batch(episode(line(0, 5), line(3, 6), laps_at=(40,))))
    assert slow["flying_lap_rate"] == 0.0 and slow["lap_time_s"] is None
    assert M.with_references(race, slow, {"lap_time_s": 1.2})["solo_lap_ratio"] is None
    assert row["time_lost_to_traffic_s"] == pytest.approx(0.5)  # 2.5 - 2.0, both standing starts
    assert M.with_references(race, None, None)["solo_lap_ratio"] is None


def test_rank_key():
    rows = [{"overtake_success": 0.5, "collision_rate": 0.2},
            {"overtake_success": 0.5, "collision_rate": 0.1},
            {"overtake_success": None, "collision_rate": 0.0},
            {"overtake_success": 0.4, "collision_rate": 0.0}]
    assert max(rows, key=M.rank_key) is rows[1]
    assert max(rows, key=lambda r: M.rank_key(r, "collision_rate"))["collision_rate"] == 0.0
    with pytest.raises(ValueError, match="rank"):
        M.rank_key(rows[0], "return")
