"""Room to pass, on a hand-made corridor: wall distances, the fit rule and the stretches."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrace.tracks.maps import OccupancyMap
from jaxrace.tracks.passing import PASS_GAIN_M, pass_gains, passing_room
from jaxrace.tracks.registry import TrackData
from jaxrace.tracks.room import side_room

RES = 0.02


def _corridor(width: float, offsets: np.ndarray, speed=3.0) -> TrackData:
    """A 10 m straight corridor along x, `width` m wide about y = 1, and a "raceline" heading +x
    at lateral offsets `offsets` (m, + left) of its evenly spaced points, speed profile
    `speed` (m/s)."""
    rows, cols = int(2.0 / RES), int(10.0 / RES)
    y = (np.arange(rows) + 0.5) * RES
    sdf = np.repeat((0.5 * width - np.abs(y - 1.0))[:, None], cols, axis=1)
    m = OccupancyMap(free=sdf > 0, resolution=RES, origin=(0.0, 0.0, 0.0))
    n = len(offsets)
    s = np.arange(n) * (10.0 / n)
    line = np.zeros((n, 7))
    line[:, 0], line[:, 1], line[:, 2] = s, s, 1.0 + offsets
    line[:, 5] = speed
    return TrackData("corridor", m, sdf, line, 10.0, np.zeros((0, 4)), line)


def test_side_room_is_the_wall_distance_along_the_normal():
    t = _corridor(1.0, np.array([0.0, 0.2, -0.3]))
    xy = t.line[:, 1:3]
    up = np.tile([0.0, 1.0], (3, 1))
    assert np.allclose(side_room(t.sdf, t.map.world_to_cell, xy, up), [0.5, 0.3, 0.8], atol=0.011)
    assert np.allclose(side_room(t.sdf, t.map.world_to_cell, xy, -up), [0.5, 0.7, 0.2], atol=0.011)


def test_a_pass_fits_where_one_side_holds_half_the_opponent_the_passer_and_two_clearances():
    # 1.0 m corridor: need = 0.155 + 0.31 + 2 * 0.03 = 0.525 m of free distance on a side.
    # first half of the lap on the centre (0.5 m each side: no room), second half 0.2 m
    # right of it (0.7 m on the left: room) -> share 0.5, one 5 m stretch on the left
    off = np.where(np.arange(100) < 50, 0.0, -0.2)
    room = passing_room(_corridor(1.0, off), clearance=0.03)
    assert room.need_m == pytest.approx(0.525)
    assert room.share == pytest.approx(0.5)
    assert room.stretches_m == pytest.approx((5.0,))
    assert room.count_at_least(4.0) == 1 and room.count_at_least(6.0) == 0
    # wide enough everywhere: one run the length of the lap, on each side
    wide = passing_room(_corridor(1.6, np.zeros(100)))
    assert wide.share == 1.0 and wide.stretches_m == pytest.approx((10.0, 10.0))
    # a run over the lap's start counts once
    wrap = passing_room(_corridor(1.0, np.where((np.arange(100) < 20) | (np.arange(100) >= 90),
                                                -0.2, 0.0)))
    assert wrap.stretches_m == pytest.approx((3.0,))
    with pytest.raises(ValueError, match="clearance"):
        passing_room(_corridor(1.0, off), clearance=-0.1)


def test_pass_gain_is_what_the_passer_gains_over_each_stretch_at_the_profile_speeds():
    # the 5 m stretch of the test above; passer at 3 m/s, opponent at 1.5: gains 2.5 m
    off = np.where(np.arange(100) < 50, 0.0, -0.2)
    t = _corridor(1.0, off)
    room = passing_room(t)
    assert pass_gains(t, room, 1.5) == pytest.approx((2.5,))
    assert pass_gains(t, room, 1.5)[0] > PASS_GAIN_M
    # an opponent as fast as the profile allows is never gained on; a 2.5 m/s one by 1/6
    assert pass_gains(t, room, 3.0) == pytest.approx((0.0,))
    assert pass_gains(t, room, 2.5) == pytest.approx((5.0 / 6.0,))
    # the passer's cap: at 2 m/s on a 3 m/s profile it gains 5 * (1 - 1.5 / 2)
    assert pass_gains(t, room, 1.5, speed_cap=2.0) == pytest.approx((1.25,))
    # the opponent is capped by the profile too: where the profile is 1 m/s nobody gains
    v = np.where(np.arange(100) < 75, 1.0, 3.0)  # the stretch's last 2.5 m at 3 m/s
    slow = _corridor(1.0, off, speed=v)
    assert pass_gains(slow, passing_room(slow), 1.5) == pytest.approx((1.25,))
    # a stretch over the lap's start is summed over its own points
    wrap_off = np.where((np.arange(100) < 20) | (np.arange(100) >= 90), -0.2, 0.0)
    wv = np.where(np.arange(100) < 20, 3.0, 1.0)  # 2 m of the 3 m stretch at 3 m/s
    w = _corridor(1.0, wrap_off, speed=wv)
    wroom = passing_room(w)
    assert wroom.spans == ((90, 30),) and pass_gains(w, wroom, 1.5) == pytest.approx((1.0,))
    with pytest.raises(ValueError, match="speeds"):
        pass_gains(t, room, 0.0)


def test_script_reports_the_passable_stretches_of_a_shipped_track(capsys):
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "passing_room.py"
    spec = importlib.util.spec_from_file_location("passing_room_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["lab_loop", "--opponent-speed", "1.5"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["opponent_speed"] == 1.5 and doc["pass_gain_m"] == pytest.approx(PASS_GAIN_M)
    (row,) = doc["tracks"]
    assert row["track"] == "lab_loop" and row["best_gain_m"] > 0
    # gain <= half a stretch at 1.5 of 3 m/s, so a passable stretch is >= 2 * 1.46 m long
    assert 1 <= row["passable_stretches"] <= row["stretches_2m"]
    with pytest.raises(SystemExit):
        mod.main(["lab_loop", "--opponent-speed", "0"])
    assert "--opponent-speed must be > 0" in capsys.readouterr().err


def test_side_room_equals_the_march_over_every_step():
    """The skipping march returns what sampling every multiple of `step` returns, also past
    one-cell walls and specks (a random map, its distance field, rays in all directions)."""
    from scipy.ndimage import map_coordinates

    from jaxrace.tracks.maps import distance_field

    rng = np.random.default_rng(0)
    free = rng.random((120, 160)) > 0.02  # scattered one-cell specks
    free[60, 20:140] = False  # a one-cell wall
    free[[0, -1], :] = free[:, [0, -1]] = False
    m = OccupancyMap(free=free, resolution=RES, origin=(0.0, 0.0, 0.0))
    sdf = distance_field(m)
    xy = rng.uniform([0.2, 0.2], [3.0, 2.2], (300, 2))
    th = rng.uniform(-np.pi, np.pi, 300)
    nrm = np.stack([np.cos(th), np.sin(th)], 1)
    want = np.full(300, 1.5)
    open_ = np.ones(300, bool)
    for r in np.arange(0.0, 1.5, 0.01):
        cr = m.world_to_cell(xy + r * nrm) - 0.5
        hit = open_ & (map_coordinates(sdf, [cr[:, 1], cr[:, 0]], order=1, mode="nearest") <= 0)
        want[hit], open_ = r, open_ & ~hit
    np.testing.assert_array_equal(side_room(sdf, m.world_to_cell, xy, nrm, reach=1.5), want)
