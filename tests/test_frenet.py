"""Frenet conversions: exact round trips, ends, NaN, and the shipped FT paths."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from particlepred.geometry.refpath import ReferencePath, resample_polyline


def arc(radius=15.0, sweep=1.5 * np.pi, n=300):
    t = np.linspace(0.0, sweep, n)
    return ReferencePath.from_polyline(np.column_stack([radius * np.cos(t), radius * np.sin(t)]), sigma_m=0)


def test_straight_line_is_exact():
    path = ReferencePath(np.column_stack([np.linspace(0, 10, 21), np.zeros(21)]))
    s, d = path.to_frenet(np.array([[3.0, 2.0], [7.5, -1.0]]))
    np.testing.assert_allclose(s, [3.0, 7.5], atol=1e-12)
    np.testing.assert_allclose(d, [2.0, -1.0], atol=1e-12)  # d > 0 on the left


def test_arc_length_heading_curvature_of_a_circle():
    path = arc(radius=10.0, sweep=np.pi, n=2000)
    assert path.length == pytest.approx(np.pi * 10.0, rel=2e-4)  # chords of a 0.5 m polyline
    np.testing.assert_allclose(path.curvature[5:-5], 0.1, rtol=1e-3)
    np.testing.assert_allclose(np.diff(path.heading) > 0, True)


@settings(max_examples=60, deadline=None)
@given(
    s=st.floats(0.0, 70.0),
    d=st.floats(-10.0, 10.0),
)
def test_frenet_to_cartesian_round_trip(s, d):
    path = arc()
    xy, _ = path.to_cartesian(np.array([s]), np.array([d]))
    s2, d2 = path.to_frenet(xy)
    assert abs(s2[0] - s) < 1e-8 and abs(d2[0] - d) < 1e-8


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-25.0, 25.0), y=st.floats(-25.0, 25.0))
def test_cartesian_round_trip_is_exact_everywhere_near_the_path(x, y):
    path = arc()
    pt = np.array([[x, y]])
    s, d = path.to_frenet(pt)
    back, _ = path.to_cartesian(s, d)
    if abs(d[0]) <= 10.0:
        assert np.hypot(*(back - pt)[0]) < 1e-9


def test_beyond_the_ends_extends_straight():
    path = ReferencePath(np.column_stack([np.linspace(0, 10, 21), np.zeros(21)]))
    s, d = path.to_frenet(np.array([[-3.0, 1.0], [14.0, -2.0]]))
    np.testing.assert_allclose(s, [-3.0, 14.0], atol=1e-12)
    np.testing.assert_allclose(d, [1.0, -2.0], atol=1e-12)
    xy, h = path.to_cartesian(np.array([-3.0, 14.0]), np.array([1.0, -2.0]))
    np.testing.assert_allclose(xy, [[-3.0, 1.0], [14.0, -2.0]], atol=1e-12)


def test_nan_in_nan_out_and_batch_shapes():
    path = arc()
    pts = np.full((4, 3, 2), 5.0)
    pts[1, 2] = np.nan
    s, d = path.to_frenet(pts)
    assert s.shape == (4, 3) and np.isnan(s[1, 2]) and np.isfinite(s[0]).all()
    xy, h = path.to_cartesian(s, d)
    assert xy.shape == (4, 3, 2) and h.shape == (4, 3)


def test_bad_vertices_are_rejected_with_the_path_name():
    with pytest.raises(ValueError, match="'r1'"):
        ReferencePath(np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]), name="r1")
    with pytest.raises(ValueError, match="finite"):
        ReferencePath(np.array([[0.0, 0.0], [np.nan, 1.0]]), name="r2")


def test_resample_polyline_spacing():
    xy = resample_polyline([[0, 0], [3, 4], [3, 10]], ds=0.5)
    seg = np.hypot(*np.diff(xy, axis=0).T)
    np.testing.assert_allclose(seg.sum(), 11.0, rtol=1e-3)
    assert seg.max() <= 0.5 + 1e-9


def test_round_trip_on_shipped_ft_paths(ft_routes):
    rng = np.random.default_rng(0)
    worst = 0.0
    for path in ft_routes.paths:
        s = rng.uniform(0, path.length, 500)
        d = rng.uniform(-3, 3, 500)
        xy, _ = path.to_cartesian(s, d)
        s2, d2 = path.to_frenet(xy)
        back, _ = path.to_cartesian(s2, d2)
        worst = max(worst, np.hypot(*(back - xy).T).max())
    assert worst < 1e-9


def test_the_foot_point_is_the_nearest_point_of_the_path(ft_routes):
    """A round trip is exact for any root; this checks that the root found is the closest one."""
    rng = np.random.default_rng(2)
    for path in ft_routes.paths[::7]:
        dense, _ = path.to_cartesian(np.linspace(0, path.length, int(path.length / 0.01)))
        s = rng.uniform(1, path.length - 1, 300)
        d = rng.uniform(-2.5, 2.5, 300)
        pts, _ = path.to_cartesian(s, d)
        _, d2 = path.to_frenet(pts)
        nearest = np.sqrt(((pts[:, None] - dense[None]) ** 2).sum(-1)).min(1)
        np.testing.assert_allclose(np.abs(d2), nearest, atol=0.02)


def _loop():
    """Three quarters of a circle of radius 10 m: a path that comes back near its own start."""
    t = np.linspace(0.0, 1.5 * np.pi, 400)
    return ReferencePath.from_polyline(np.column_stack([10 * np.cos(t), 10 * np.sin(t)]), sigma_m=0)


def test_along_the_path_a_trajectory_leaving_it_is_not_read_on_another_part():
    loop = _loop()
    # straight down from the path's start: after 4 points it is nearer the path's end than its start
    line = np.column_stack([np.full(8, 10.0), 0.5 - 2.5 * np.arange(1, 9)])
    s_near, d_near = loop.to_frenet(line)
    s_along, d_along = loop.to_frenet_along(line, np.array([10.0, 0.5]))
    assert np.abs(np.diff(s_near)).max() > 20  # the nearest foot point jumps to the far end
    assert np.allclose(np.diff(s_along), -2.5, atol=0.1) and np.abs(d_along).max() < 1.0  # continuous
    x, _ = loop.to_cartesian(s_along, d_along)  # and still the same points
    assert np.abs(x - line).max() < 1e-6
    assert np.array_equal(s_along[:4], s_near[:4]) and np.array_equal(d_along[:4], d_near[:4])


def test_along_the_path_keeps_every_continuous_trajectory_bit_for_bit(ft_routes):
    rng = np.random.default_rng(0)
    path = ft_routes.paths[0]
    s0 = rng.uniform(10.0, path.length - 40.0, 50)
    steps = np.cumsum(rng.uniform(0.0, 2.5, (50, 6)), 1)
    xy, _ = path.to_cartesian(s0[:, None] + steps, rng.normal(0.0, 1.0, (50, 6)))
    start, _ = path.to_cartesian(s0, np.zeros(50))
    xy[3, 2] = np.nan  # a missing point stays missing, the next is judged from the last one seen
    s, d = path.to_frenet(xy)
    sa, da = path.to_frenet_along(xy, start)
    assert np.array_equal(s, sa, equal_nan=True) and np.array_equal(d, da, equal_nan=True)
    sb, db = path.to_frenet_along(xy.reshape(5, 10, 6, 2), start.reshape(5, 10, 2),
                                  sd=(s.reshape(5, 10, 6), d.reshape(5, 10, 6)), start_s=path.to_frenet(start)[0])
    assert np.array_equal(sb.reshape(50, 6), s, equal_nan=True) and sb.shape == (5, 10, 6)


def test_along_the_path_every_reading_goes_back_to_its_point(ft_routes):
    """Lines leaving every FT route at an angle, at any speed: where the nearest foot point is
    replaced, the new one still reads back to the point (on the inside of a tight curve a step
    can move s by 3x its length, and no foot point near the last one may exist)."""
    rng = np.random.default_rng(1)
    n_mended = 0
    for path in ft_routes.paths:
        s0 = rng.uniform(0.0, path.length, 40)
        start, head = path.to_cartesian(s0, rng.normal(0.0, 1.5, 40))
        ang = head + rng.uniform(-0.6, 0.6, 40)
        step = rng.uniform(0.0, 2.5, 40)[:, None] * np.arange(1, 9)
        xy = start[:, None] + step[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)[:, None]
        s_near, d_near = path.to_frenet(xy)
        s, d = path.to_frenet_along(xy, start)
        back, _ = path.to_cartesian(s, d)
        changed = (s != s_near) | (d != d_near)
        n_mended += int(changed.sum())
        assert np.abs(back - xy)[changed].max(initial=0.0) < 1e-6
    assert n_mended > 0  # the lines did leave the routes where they pass near themselves


def test_along_the_path_an_ambiguous_start_or_a_missing_one_changes_nothing():
    loop = _loop()
    line = np.column_stack([np.full(8, 10.0), 0.5 - 2.5 * np.arange(1, 9)])
    s_near, d_near = loop.to_frenet(line[4:])  # from the far end on: continuous among itself
    # its start read on the path's start (40 m away along it): the start is the odd one out
    s, d = loop.to_frenet_along(line[4:], np.array([10.0, 0.5]))
    assert np.array_equal(s, s_near) and np.array_equal(d, d_near)
    # no start: the first point stands, and the rest is judged from it
    s, d = loop.to_frenet_along(line, np.array([np.nan, np.nan]))
    assert np.array_equal(s, loop.to_frenet_along(line, np.array([10.0, 0.5]))[0])
    s, d = loop.to_frenet_along(np.full((3, 2), np.nan), np.array([10.0, 0.5]))
    assert np.isnan(s).all() and np.isnan(d).all()
