"""The observation layout: a versioned contract between the JAX env and the car (numpy).

This module holds plain constants only (it imports neither numpy nor JAX). Both
`jaxrace.observation.build_observation` (used by the env under JAX and by the car module under
numpy) and the export file read them, so the trainer and the car cannot drift apart. Any change
to a slot, scale or parameter below is a new version (`VERSIONS`, `SIZES`): a policy file names
its version, and the car builds that one, so files of every listed version keep working.

Version 1 is the paper's 162 inputs (the default). Version 2 appends 20 slots: the room beside
the raceline at the ego's waypoints (the reason is in docs/decisions.md).

All quantities are in the ego car's frame (x forward, y left), scaled to about [-1, 1]:

| slots     | count | content                                                     | scale          |
|-----------|-------|-------------------------------------------------------------|----------------|
| 0-107     | 108   | LiDAR ranges, beams 0, 10, ..., 1070 of 1080 over 4.7 rad;   | clip [0, 30] / 30 |
|           |       | no return (inf, NaN, 0) reads as the 30 m clip              |                |
| 108-110   | 3     | ego velocity vx, vy (m/s, body frame), yaw rate (rad/s)     | /3, /3, /3.2   |
| 111-112   | 2     | ego lateral error to the raceline (m, left +), heading error | /2, /pi        |
|           |       | (rad, ego yaw - raceline heading, wrapped)                  |                |
| 113-115   | 3     | opponent position dx, dy (m) and relative yaw (rad)         | /10, /10, /pi  |
| 116-118   | 3     | opponent velocity minus ego velocity, ego frame (m/s), and  | /3, /3, /3.2   |
|           |       | yaw-rate difference (rad/s)                                 |                |
| 119-138   | 20    | ego's next 10 raceline points, 1 m apart ahead of its       | /10            |
|           |       | projection, as (x, y) pairs                                 |                |
| 139-158   | 20    | the same 10 points ahead of the opponent's projection, in   | /10            |
|           |       | the EGO frame                                               |                |
| 159-160   | 2     | previous command: steering (rad), speed (m/s)               | /0.34, /3      |
| 161       | 1     | race gap: opponent's lead along the raceline (m, + ahead)    | /10, clip +-3  |
| 162-181   | 20    | version 2 only: free room (m) left and right of the raceline | clip [0, 2] / 2 |
|           |       | at the ego's 10 waypoints (slots 119-138), as (left, right)  |                |
|           |       | pairs, marched along the line's normal to the wall           |                |

With no opponent (single-car racing) slots 113-118, 139-158 and 161 are 0. With more than two
cars the opponent is the nearest other car. Fixes relative to the paper's code: the opponent's
y is read from its y, and the ego and opponent waypoint blocks are both in the ego frame.
"""

OBS_VERSION = 1  # the default layout (the paper's 162 inputs)
OBS_SIZE = 162  # its size
VERSIONS = (1, 2)  # layouts this code builds

# LiDAR
NUM_BEAMS_FULL = 1080  # beams of the raw scan
FOV = 4.7  # rad, first beam at -FOV/2
BEAM_STRIDE = 10  # every 10th beam goes into the observation
NUM_SCAN = 108  # NUM_BEAMS_FULL // BEAM_STRIDE
RANGE_CLIP = 30.0  # m

# waypoints
NUM_WAYPOINTS = 10
WAYPOINT_SPACING = 1.0  # m along the raceline

# version 2: room beside the raceline ahead
ROOM_CLIP = 2.0  # m

# scales
VEL_SCALE = 3.0  # m/s
YAW_RATE_SCALE = 3.2  # rad/s
LAT_ERR_SCALE = 2.0  # m
POS_SCALE = 10.0  # m
GAP_SCALE = 10.0  # m
GAP_CLIP = 3.0  # in scaled units
STEER_SCALE = 0.34  # rad
SPEED_SCALE = 3.0  # m/s

# index ranges (start, stop)
SCAN = (0, 108)
EGO_VEL = (108, 111)
EGO_ERR = (111, 113)
OPP_POSE = (113, 116)
OPP_VEL = (116, 119)
EGO_WPTS = (119, 139)
OPP_WPTS = (139, 159)
PREV_ACTION = (159, 161)
RACE_GAP = (161, 162)
ROOM = (162, 182)  # version 2
SIZES = {1: OBS_SIZE, 2: ROOM[1]}  # observation length of each version

SLOTS = {
    "scan": SCAN,
    "ego_vel": EGO_VEL,
    "ego_err": EGO_ERR,
    "opp_pose": OPP_POSE,
    "opp_vel": OPP_VEL,
    "ego_waypoints": EGO_WPTS,
    "opp_waypoints": OPP_WPTS,
    "prev_action": PREV_ACTION,
    "race_gap": RACE_GAP,
}


def check_version(version) -> int:
    """`version` as an int, ValueError naming the known ones unless this code builds it."""
    if isinstance(version, bool) or version not in VERSIONS:
        raise ValueError(f"unknown observation layout version {version!r}; this jaxrace builds "
                         f"versions {', '.join(map(str, VERSIONS))}")
    return int(version)


def obs_size(version: int = OBS_VERSION) -> int:
    """Length of an observation of layout `version`."""
    return SIZES[check_version(version)]


def slots(version: int = OBS_VERSION) -> dict:
    """Slot name -> (start, stop) of layout `version`."""
    return dict(SLOTS, room=ROOM) if check_version(version) >= 2 else dict(SLOTS)


def slot_of(i: int, version: int = OBS_VERSION) -> str:
    """Name of the slot holding observation index `i` in layout `version` ("?" outside)."""
    for name, (a, b) in slots(version).items():
        if a <= i < b:
            return name
    return "?"


def layout_dict(version: int = OBS_VERSION) -> dict:
    """The layout's version and parameters, as stored in exported policy files."""
    extra = {"room_clip": ROOM_CLIP} if check_version(version) >= 2 else {}
    return {
        "obs_version": version,
        "obs_size": obs_size(version),
        **extra,
        "num_beams_full": NUM_BEAMS_FULL,
        "fov": FOV,
        "beam_stride": BEAM_STRIDE,
        "num_scan": NUM_SCAN,
        "range_clip": RANGE_CLIP,
        "num_waypoints": NUM_WAYPOINTS,
        "waypoint_spacing": WAYPOINT_SPACING,
    }
