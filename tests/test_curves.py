"""The closed-curve kit (jaxrace.curves): definitions on hand-made curves and invariants."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrace.curves import (
    PeriodicSpline,
    arc_resample,
    curvature,
    lap_time,
    loop_length,
    resample_closed,
    resample_polyline,
    right_normals,
    self_intersection,
    signed_area,
)


def circle(r=3.0, n=120, phase=0.0):
    a = phase + np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([r * np.cos(a), r * np.sin(a)], 1)


def figure8(n=100, scale=5.0):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return scale * np.stack([np.sin(t), np.sin(t) * np.cos(t)], 1)


def test_spline_matches_scipy_periodic_spline():
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(0)
    th = np.sort(rng.uniform(0, 2 * np.pi, 25))
    xy = np.stack([4 * np.cos(th) + 0.5 * np.cos(3 * th), 2 * np.sin(th)], 1)
    spl = PeriodicSpline(xy)
    ref = CubicSpline(spl.knots, np.vstack([xy, xy[:1]]), bc_type="periodic")
    x = np.linspace(0, spl.period, 501)
    for nu in (0, 1, 2):
        assert np.allclose(spl(x, nu), ref(x, nu), atol=1e-9)
    assert np.allclose(spl(x + spl.period), spl(x), atol=1e-9)  # periodic evaluation
    uni = PeriodicSpline(xy, knots="uniform")
    assert np.allclose(uni.knots, np.arange(len(xy) + 1))
    assert np.allclose(uni(uni.knots[:-1]), xy)


@pytest.mark.parametrize("method", ["spline", "diff"])
def test_circle_curvature_is_one_over_radius(method):
    for r in (0.8, 3.0, 20.0):
        c = circle(r, 200)
        assert np.allclose(curvature(c, method=method), 1.0 / r, rtol=1e-3)
        assert np.allclose(curvature(c[::-1], method=method), -1.0 / r, rtol=1e-3)  # clockwise: right turns
    with pytest.raises(ValueError, match="method"):
        curvature(circle(), method="menger")


def test_right_normals_point_right_of_travel():
    c = circle(3.0, 90)
    n = right_normals(c)
    assert np.allclose(np.hypot(*n.T), 1.0)
    assert np.allclose(n, c / 3.0, atol=1e-6)  # counter-clockwise: right is outward
    assert np.allclose(right_normals(c[::-1]), -c[::-1] / 3.0, atol=1e-6)


def test_arc_resample_invariants():
    rng = np.random.default_rng(1)
    th = np.sort(rng.uniform(0, 2 * np.pi, 40))  # unevenly spaced input
    xy = np.stack([6 * np.cos(th), 3 * np.sin(th)], 1)
    r = arc_resample(xy, spacing=0.1)
    assert len(r.points) == round(r.length / 0.1) and r.spacing == pytest.approx(r.length / len(r.points))
    seg = np.hypot(*np.diff(np.vstack([r.points, r.points[:1]]), axis=0).T)
    assert seg.std() / seg.mean() < 1e-3
    assert np.allclose(r.s, np.arange(len(r.points)) * r.spacing)
    assert np.all(np.diff(r.t) > 0)
    # a resample of the resample keeps the length and the curve
    r2 = arc_resample(r.points, n=len(r.points))
    assert r2.length == pytest.approx(r.length, rel=1e-5)
    c = arc_resample(circle(2.0, 30), spacing=0.05)
    assert c.length == pytest.approx(2 * np.pi * 2.0, rel=1e-4)
    assert np.allclose(np.hypot(*c.points.T), 2.0, atol=1e-3)
    assert np.allclose(c.curvature, 0.5, rtol=1e-2)
    with pytest.raises(ValueError, match="spacing"):
        arc_resample(xy, spacing=0.0)
    with pytest.raises(ValueError, match="exactly one"):
        arc_resample(xy)


def test_resample_closed_and_polyline():
    pts, length, knot_s = resample_closed(circle(3.0, 37), 256, return_knot_s=True)
    assert length == pytest.approx(2 * np.pi * 3, rel=1e-3)
    assert knot_s[0] == 0.0 and np.all(np.diff(knot_s) > 0) and knot_s[-1] < length
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    sq = resample_polyline(square, 0.1)
    assert len(sq) == 80 and loop_length(sq) == pytest.approx(8.0)
    with pytest.raises(ValueError):
        resample_polyline(square, -1.0)


def test_lap_time_and_length():
    c = circle(5.0, 400)
    length = loop_length(c)
    v = np.full(len(c), 2.5)
    assert lap_time(v, length / len(c)) == pytest.approx(length / 2.5)
    ramp = np.linspace(1.0, 3.0, 11)  # open line: constant acceleration between points
    assert lap_time(ramp, 0.2, closed=False) == pytest.approx(np.sum(0.4 / (ramp[1:] + ramp[:-1])))
    with pytest.raises(ValueError, match="standstill"):
        lap_time(np.r_[0.0, 0.0, v[2:]], 0.1)
    with pytest.raises(ValueError, match="positive"):
        lap_time(v, 0.0)


def test_signed_area_orientation():
    c = circle(2.0, 400)
    assert signed_area(c) == pytest.approx(np.pi * 4.0, rel=1e-3)
    assert signed_area(c[::-1]) == pytest.approx(-np.pi * 4.0, rel=1e-3)


def test_self_intersection():
    assert self_intersection(circle(3.0, 200)) is None
    assert self_intersection(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)) is None
    assert self_intersection(figure8()) is not None  # crosses at a vertex
    assert self_intersection(figure8(101)) is not None  # crosses between vertices
    swapped = circle(3.0, 200)
    swapped[[50, 51]] = swapped[[51, 50]]
    i, j = self_intersection(swapped)
    assert {i, j} <= {49, 50, 51}
    # a loop that doubles back along itself (collinear overlap)
    back = np.array([[0, 0], [4, 0], [4, 2], [2, 2], [2, 0.0], [1, 0.0], [1, -1], [0, -1]], float)
    assert self_intersection(back) is not None
