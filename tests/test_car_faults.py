"""The car runtime refuses what it must not drive on (issue 21): dead scans, non-finite odometry,
policy files with implausible limits, empty or truncated files."""

from __future__ import annotations

import numpy as np
import pytest
from car_helpers import rewrite_meta, wall_scan, write_policy

from jaxrace.car import Driver, ObservationBuilder, Policy, PolicyFormatError, SensorFault
from jaxrace.car.observation import MAX_BAD_BEAM_FRACTION, check_scan
from jaxrace.observation import layout as OL

POSE = [6.0, 0.0, np.pi / 2]  # on the circle, driving counter-clockwise
VEL = [1.0, 0.0, 0.1]


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    return write_policy(tmp_path_factory.mktemp("pol") / "policy.npz")


@pytest.fixture
def driver(policy_file):
    return Driver(Policy.load(policy_file))


# ----------------------------------------------------------------------------- dead sensors


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 0.0, -1.0])
def test_dead_lidar_raises_sensor_fault(driver, value):
    scan = np.full(OL.NUM_BEAMS_FULL, value)
    with pytest.raises(SensorFault, match="unusable LiDAR scan: 1080 of 1080"):
        driver.step(scan, POSE, VEL)
    assert issubclass(SensorFault, ValueError)


def test_bad_beam_threshold(driver):
    """More than half the beams unusable: a fault; up to half: cleaned as in the env."""
    n = OL.NUM_BEAMS_FULL
    limit = int(MAX_BAD_BEAM_FRACTION * n)
    rng = np.random.default_rng(0)
    good = wall_scan(POSE)
    kinds = np.array([np.nan, np.inf, 0.0, -0.5])
    for n_bad, fails in ((limit + 1, True), (limit, False), (37, False)):
        scan = good.copy()
        idx = rng.choice(n, n_bad, replace=False)
        scan[idx] = kinds[np.arange(n_bad) % 4]
        if fails:
            with pytest.raises(SensorFault, match=f"{n_bad} of {n}"):
                check_scan(scan)
            continue
        check_scan(scan)
        driver.reset()
        obs = driver.builder.build(scan, POSE, VEL)
        ref = good.copy()
        ref[idx] = OL.RANGE_CLIP  # no return reads as the clip
        driver.reset()
        np.testing.assert_array_equal(obs, driver.builder.build(ref, POSE, VEL))
        steer, speed = driver.step(scan, POSE, VEL)
        assert np.isfinite([steer, speed]).all()
    # a stricter threshold of the builder
    b = ObservationBuilder.from_policy(driver.policy, max_bad_fraction=0.01)
    scan = good.copy()
    scan[:37] = np.nan
    with pytest.raises(SensorFault):
        b.build(scan, POSE, VEL)
    with pytest.raises(ValueError, match="max_bad_fraction"):
        ObservationBuilder.from_policy(driver.policy, max_bad_fraction=1.0)


@pytest.mark.parametrize("pose, vel, what", [
    ([np.nan, 0.0, 1.57], VEL, "ego_pose"),
    ([6.0, np.inf, 1.57], VEL, "ego_pose"),
    ([6.0, 0.0, -np.inf], VEL, "ego_pose"),
    (POSE, [np.nan, 0.0, 0.0], "ego_vel"),
    (POSE, [1.0, 0.0, np.inf], "ego_vel"),
])
def test_non_finite_pose_or_velocity_raises_sensor_fault(driver, pose, vel, what):
    with pytest.raises(SensorFault, match=what):
        driver.step(wall_scan(POSE), pose, vel)


def test_non_finite_opponent_estimate_is_a_value_error_not_a_sensor_fault(driver):
    with pytest.raises(ValueError, match="opp_pose") as e:
        driver.step(wall_scan(POSE), POSE, VEL, [0.0, 6.0, np.nan], [0.0, 0.0, 0.0])
    assert not isinstance(e.value, SensorFault)


# ----------------------------------------------------------------------------- policy files


@pytest.mark.parametrize("action, match", [
    ({"speed_max": float("inf")}, "finite"),
    ({"speed_max": float("nan")}, "finite"),
    ({"steer_max": float("inf")}, "finite"),
    ({"speed_min": float("-inf")}, "finite"),
    ({"steer_max": 0.0}, "steer_max"),
    ({"steer_max": -0.34}, "steer_max"),
    ({"steer_max": 1.5}, "steer_max"),
    ({"speed_max": 25.0}, "speed_max"),
    ({"speed_min": 3.0}, "speed_min < speed_max"),
    ({"speed_min": -1.0}, "0 <= speed_min"),
    ({"speed_max": "fast"}, "numbers"),
])
def test_implausible_limits_refused_at_load(policy_file, tmp_path, action, match):
    bad = rewrite_meta(policy_file, tmp_path / "bad.npz", action=action)
    with pytest.raises(PolicyFormatError, match=match):
        Policy.load(bad)


def test_limits_at_the_bounds_load(policy_file, tmp_path):
    ok = rewrite_meta(policy_file, tmp_path / "ok.npz",
                      action={"steer_max": 1.0, "speed_min": 0.0, "speed_max": 20.0})
    p = Policy.load(ok)
    assert (p.steer_max, p.speed_max) == (1.0, 20.0)


def test_missing_limit_refused(policy_file, tmp_path):
    bad = rewrite_meta(policy_file, tmp_path / "bad.npz", action={"speed_max": None})
    with pytest.raises(PolicyFormatError):
        Policy.load(bad)


def test_empty_truncated_and_foreign_files(policy_file, tmp_path):
    data = policy_file.read_bytes()
    cases = {
        "empty.npz": b"",
        "half.npz": data[: len(data) // 2],
        "head.npz": data[:10],
        "tail_cut.npz": data[:-30],
        "text.npz": b"this is not a policy\n",
    }
    for name, content in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(PolicyFormatError, match=name):
            Policy.load(p)
    np.save(tmp_path / "array.npy", np.zeros(3))
    with pytest.raises(PolicyFormatError, match="single .npy"):
        Policy.load(tmp_path / "array.npy")
    with pytest.raises(FileNotFoundError):
        Policy.load(tmp_path / "missing.npz")


def test_non_finite_weights_refused(policy_file, tmp_path):
    with np.load(policy_file) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["actor_0.kernel"][3, 4] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    with pytest.raises(PolicyFormatError, match="actor_0 kernel"):
        Policy.load(tmp_path / "nan.npz")
