"""LiDAR detector on analytically ray-cast scans, and the simulated camera detector."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jaxrace.perception import camera, events, lidar_detect

INC = math.radians(0.25)
AMIN = -math.radians(135.0)
NBEAMS = 1081


def _segments_of_box(cx, cy, yaw, length=0.58, width=0.31):
    c, s = math.cos(yaw), math.sin(yaw)
    loc = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [length / 2, width / 2]
    pts = loc @ np.array([[c, s], [-s, c]]) + [cx, cy]
    return [(pts[i], pts[(i + 1) % 4]) for i in range(4)]


def _raycast(segments, sigma=0.01, seed=0, max_range=10.0):
    """Exact ray/segment intersections for a 270 deg, 0.25 deg scan from the origin."""
    ang = AMIN + INC * np.arange(NBEAMS)
    d = np.c_[np.cos(ang), np.sin(ang)]
    r = np.full(NBEAMS, np.inf)
    for a, b in segments:
        a, b = np.asarray(a, float), np.asarray(b, float)
        e = b - a
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (a[0] * (-e[1]) - a[1] * (-e[0])) / den
            u = (d[:, 0] * a[1] - d[:, 1] * a[0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        r = np.where(hit & (t < r), t, r)
    rng = np.random.default_rng(seed)
    noisy = r + sigma * rng.standard_normal(NBEAMS)
    return np.where(np.isfinite(r) & (r < max_range), noisy, np.inf)


def _yaw_err_mod90(a, b):
    d = (a - b) % (math.pi / 2)
    return min(d, math.pi / 2 - d)


POSES = [(2.0, 0.0), (3.0, 0.4), (4.0, -0.3), (2.5, 0.2), (3.5, -0.5)]


@pytest.mark.parametrize("criterion", ["variance", "closeness"])
@pytest.mark.parametrize("dist,bearing", POSES)
def test_box_pose_recovered(criterion, dist, bearing):
    """Box 0.58 x 0.31 m at yaw 30 deg, 2-4 m, 0.25 deg beams, range noise 0.01 m."""
    yaw = math.radians(30.0)
    cx, cy = dist * math.cos(bearing), dist * math.sin(bearing)
    for seed in range(3):
        ranges = _raycast(_segments_of_box(cx, cy, yaw), seed=seed * 100 + int(dist * 10))
        dets = lidar_detect.detect_cars(ranges, AMIN, INC, lidar_detect.DetectorParams(criterion=criterion))
        assert len(dets) == 1
        det = dets[0]
        assert np.hypot(det.centre[0] - cx, det.centre[1] - cy) < 0.05
        # variance (the default) must hold 2 deg everywhere. Closeness is noisier at 1:10
        # scale (sigma ~ d0): 3 deg, and 8 deg at (3.0, 0.4), seen almost head-on (7 deg),
        # i.e. nearly one face, where closeness is known to be weak.
        tol = 2.0
        if criterion == "closeness":
            tol = 8.0 if (dist, bearing) == (3.0, 0.4) else 3.0
        assert math.degrees(_yaw_err_mod90(det.box.theta, yaw)) < tol
        assert math.degrees(_yaw_err_mod90(det.yaw, yaw)) < tol


def test_area_criterion_is_minimal_bounding_box():
    """Area is ambiguous for an L (leg- and hypotenuse-aligned boxes tie), so only check it
    returns the smallest enclosing rectangle over the searched angles."""
    ranges = _raycast(_segments_of_box(2.5, 0.3, math.radians(30.0)), seed=1)
    pts, _, _ = lidar_detect.scan_to_points(ranges, AMIN, INC)
    box = lidar_detect.lshape_fit(pts, "area", refine=False)
    area = box.extents[0] * box.extents[1]
    for th in np.radians(np.arange(0.0, 90.0, 1.0)):
        e1 = np.array([math.cos(th), math.sin(th)])
        e2 = np.array([-math.sin(th), math.cos(th)])
        assert area <= np.ptp(pts @ e1) * np.ptp(pts @ e2) + 1e-12
    inside = pts @ np.array([math.cos(box.theta), math.sin(box.theta)])
    assert inside.min() >= box.c1[0] - 1e-12 and inside.max() <= box.c1[1] + 1e-12


def test_walls_rejected_car_kept():
    yaw = math.radians(30.0)
    segs = _segments_of_box(2.5, 0.3, yaw)
    segs += [((-1.0, 1.2), (6.0, 1.2)), ((-1.0, -1.0), (6.0, -1.0))]  # corridor walls
    ranges = _raycast(segs, seed=3)
    dets = lidar_detect.detect_cars(ranges, AMIN, INC)
    assert len(dets) == 1
    assert np.hypot(*(dets[0].centre - [2.5, 0.3])) < 0.06


def test_no_returns_and_bad_input():
    r = np.full(NBEAMS, np.inf)
    r[::7] = np.nan
    r[::11] = 0.0
    assert lidar_detect.detect_cars(r, AMIN, INC) == []
    with pytest.raises(ValueError, match="angle_increment"):
        lidar_detect.scan_to_points(np.ones(5), 0.0, 0.0)
    with pytest.raises(ValueError, match="criterion"):
        lidar_detect.DetectorParams(criterion="bogus")
    with pytest.raises(ValueError, match="points"):
        lidar_detect.lshape_fit(np.zeros((1, 2)))


def test_breakpoints_split_two_cars():
    segs = _segments_of_box(2.0, 0.5, 0.2) + _segments_of_box(2.0, -0.5, -0.1)
    ranges = _raycast(segs, seed=5)
    dets = lidar_detect.detect_cars(ranges, AMIN, INC)
    assert len(dets) == 2
    ys = sorted(d.centre[1] for d in dets)
    assert abs(ys[0] + 0.5) < 0.06 and abs(ys[1] - 0.5) < 0.06


def test_head_on_rear_face():
    ranges = _raycast(_segments_of_box(3.0, 0.0, 0.0), seed=7)
    det = lidar_detect.detect_cars(ranges, AMIN, INC)[0]
    assert np.hypot(*(det.centre - [3.0, 0.0])) < 0.04
    assert abs(det.yaw) < math.radians(3.0)


# ----------------------------------------------------------------------------- camera
def test_camera_projection_geometry():
    p = camera.CameraParams()
    fx, _ = camera.focal_lengths(p)
    assert fx == pytest.approx(320 / math.tan(math.radians(p.hfov_deg / 2)))
    box = camera.true_bbox((2.0, 0.0, 0.0), p)
    assert box is not None
    u0, _, u1, _ = box
    assert (u0 + u1) / 2 == pytest.approx(p.width / 2, abs=1e-6)  # straight ahead: centred
    assert camera.true_bbox((-2.0, 0.0, 0.0), p) is None  # behind the camera
    assert camera.true_bbox((1.0, 5.0, 0.0), p) is None  # outside the field of view
    # bearing from the box centre: left positive
    b = camera.true_bbox((2.0, 0.5, 0.0), p)
    assert camera.bearing_from_bbox(b, p) == pytest.approx(math.atan2(0.5, 2.0), abs=0.02)


def test_range_model_fit_and_depth():
    p = camera.CameraParams(pixel_sigma=0.0)
    rng = np.random.default_rng(0)
    d = np.linspace(0.6, 3.0, 40)
    h = np.array([camera.bbox_height(camera.true_bbox((x, 0.0, 0.3), p)) for x in d])
    abc = camera.fit_range_model(h + rng.normal(0, 0.3, len(h)), d)
    pred = camera.range_from_height(h, abc)
    assert np.sqrt(np.mean((pred - d) ** 2)) < 0.03
    # depth at the box centre sees the near face: about half a car length short, head on
    det = camera.simulate_detection((2.0, 0.0, 0.0), p, rng, abc=abc)
    assert det is not None and det.depth == pytest.approx(2.0 - 0.29, abs=0.03)
    with pytest.raises(ValueError, match="samples"):
        camera.fit_range_model([10.0, 20.0], [1.0, 2.0])


def test_range_model_fit_recovers_exact_model():
    """Noise-free samples of d = a / (h + b) + c give back (a, b, c); bounds hold."""
    h = np.linspace(12.0, 220.0, 30)
    for a, b, c in ((120.0, 2.0, 0.3), (300.0, -8.0, -0.5), (90.0, 40.0, 0.0)):
        fit = camera.fit_range_model(h, a / (h + b) + c)
        assert np.allclose(fit, (a, b, c), rtol=1e-5, atol=1e-5), fit
    fit = camera.fit_range_model(h, -1.0 / (h + 1.0))  # decreasing with range: a clamps to 0
    assert fit[0] == 0.0 and abs(fit[2]) <= 5.0


def test_camera_noise_miss_and_dropout():
    p = camera.CameraParams(miss_prob=0.3, depth_dropout=0.5, false_positive_rate=0.0)
    rng = np.random.default_rng(1)
    dets = [camera.simulate_detection((1.5, 0.2, 0.0), p, rng) for _ in range(400)]
    miss = np.mean([x is None for x in dets])
    assert 0.2 < miss < 0.4
    got = [x for x in dets if x is not None]
    fallback = np.mean([x.depth == x.r_yolo for x in got])
    assert 0.4 < fallback < 0.6  # dropout repeats the YOLO range, as in the logs
    fp = camera.CameraParams(false_positive_rate=1.0, miss_prob=1.0)
    d = camera.simulate_detection((1.5, 0.2, 0.0), fp, rng)
    assert d is not None and d.false_positive
    with pytest.raises(ValueError, match="miss_prob"):
        camera.CameraParams(miss_prob=1.5)


def test_simulated_stream_through_tracker():
    """Ray-cast scans and simulated camera frames -> events -> the same tracker as the logs."""
    from jaxrace.perception import logs
    from jaxrace.perception.settings import PoseSettings

    s = PoseSettings(lidar_mount=(0.0, 0.0, 0.0), camera_mount=(0.0, 0.0, 0.0), yolo_bias=0.0,
                     depth_offset=0.2, lidar_sigma=0.03)
    cam = camera.CameraParams(miss_prob=0.1, depth_dropout=0.2)
    rng = np.random.default_rng(4)
    evs = []
    for i in range(30):
        t = 0.1 * i
        pose = (2.5 + 0.1 * t, 0.3, math.radians(20.0))
        if i % 3 == 0:
            segs = _segments_of_box(*pose) + [((-1.0, 1.5), (6.0, 1.5))]
            dets = lidar_detect.detect_cars(_raycast(segs, seed=i), AMIN, INC)
            evs.append(events.lidar_detections_event(dets, t, max_candidates=4))
        else:
            evs.append(events.camera_detection_event(camera.simulate_detection(pose, cam, rng), t,
                                                      s))
    rep = logs.run_events(evs, s)
    assert np.hypot(rep.x[-1, 0] - (2.5 + 0.1 * 2.9), rep.x[-1, 1] - 0.3) < 0.08
    assert rep.accepted[1:].mean() > 0.7
