"""Room to pass: where a car fits beside an opponent that drives the raceline.

At every raceline point (the opponent's centre) the free distance to the wall is marched along
the line's normal on each side through the track's distance field. The passer fits on a side
where that distance is at least the opponent's half width + the passer's width + two
clearances (one to the opponent, one to the wall). A pass needs such room over a stretch of
the lap long enough to draw level and get ahead on one side, so the report gives the
stretches (m of raceline, per side) besides the share of the lap.

`pass_gains` adds the speeds: over each stretch, the distance (m) a passer driving the
raceline's speed profile gains on an opponent at a fixed speed (capped by the same profile, as
the scripted opponents are). A pass from close behind to clear ahead gains 2 car lengths plus
two clearances (`PASS_GAIN_M`); a stretch that cannot give that is too short at those speeds,
however wide. Both are optimistic bounds: the passer beside the line is no faster than on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxrace.tracks.registry import TrackData
from jaxrace.vehicle import CAR_LENGTH, CAR_WIDTH

__all__ = ["PASS_GAIN_M", "PassingRoom", "pass_gains", "passing_room"]

PASS_GAIN_M = 2.0 * CAR_LENGTH + 2.0 * 0.15  # m gained from 0.15 m behind to 0.15 m ahead


@dataclass(frozen=True)
class PassingRoom:
    """`share`: fraction of raceline points with room on at least one side; `stretches_m`:
    lengths (m) of the runs of consecutive points with room on the left, then on the right
    (a run over the lap's start counts once); `need_m`: the free distance asked for; `spans`:
    the same runs as (first raceline point, points), for `pass_gains`."""

    share: float
    stretches_m: tuple[float, ...]
    need_m: float
    spans: tuple[tuple[int, int], ...]

    @property
    def longest_m(self) -> float:
        return max(self.stretches_m, default=0.0)

    def count_at_least(self, length_m: float) -> int:
        """Stretches of at least `length_m` (m)."""
        return sum(x >= length_m for x in self.stretches_m)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first index, count) of the circular runs of True in `mask` (a run over the end counts
    once and may start near the end)."""
    n = len(mask)
    if mask.all():
        return [(0, n)]
    shift = int(np.argmin(mask))  # start on a False point: no run is split
    m = np.roll(mask, -shift)
    edges = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [((int(a) + shift) % n, int(b - a)) for a, b in zip(starts, ends)]


def passing_room(track: TrackData, clearance: float = 0.03,
                 passer_width: float = CAR_WIDTH, opponent_width: float = CAR_WIDTH) -> PassingRoom:
    """Where a `passer_width` car fits beside an `opponent_width` car on `track`'s raceline,
    `clearance` (m) from both the opponent and the wall."""
    if clearance < 0:
        raise ValueError(f"clearance must be >= 0 m, got {clearance}")
    need = 0.5 * opponent_width + passer_width + 2.0 * clearance
    room = track.room >= need
    room_l, room_r = room[:, 0], room[:, 1]
    ds = track.length / len(room)
    spans = tuple(_runs(room_l) + _runs(room_r))
    return PassingRoom(float(np.mean(room_l | room_r)), tuple(k * ds for _, k in spans), need,
                       spans)


def pass_gains(track: TrackData, room: PassingRoom, opponent_speed: float,
               speed_cap: float = 3.0) -> tuple[float, ...]:
    """Distance (m) gained over each stretch of `room` by a passer on `track`'s speed profile
    (capped at `speed_cap` m/s) on an opponent at `opponent_speed` m/s (capped by the same
    profile): the integral over the stretch of (1 - v_opp / v_pass) ds. Compare with
    PASS_GAIN_M."""
    if not opponent_speed > 0 or not speed_cap > 0:
        raise ValueError(f"speeds must be > 0 m/s, got opponent {opponent_speed}, cap {speed_cap}")
    v = np.minimum(track.line[:, 5], speed_cap)
    if not np.all(v > 0):
        raise ValueError(f"track {track.name!r} has a non-positive raceline speed")
    n = len(v)
    gain = (1.0 - np.minimum(opponent_speed, v) / v) * (track.length / n)
    return tuple(float(gain[(a + np.arange(k)) % n].sum()) for a, k in room.spans)
