"""Tests for particlepred.geometry.footprint.

Most cases use a 4.5 m x 2.0 m car: L/6 = 0.75 and W/2 = 1.0 give r = 1.25 exactly, and the
circle centres sit at -1.5, 0, +1.5 m along the heading, so the expected gaps are exact in
binary floating point whenever the headings are 0.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from particlepred.geometry.footprint import (
    circle_centres,
    circle_radius,
    min_gap,
    overlaps,
    per_step_gap,
)

L, W, R = 4.5, 2.0, 1.25


def pose(x, y, psi=0.0):
    """A single-step trajectory: xy (1, 2), psi (1,)."""
    return np.array([[x, y]], dtype=float), np.array([psi], dtype=float)


def gap_between(a, b, dims_a=(L, W), dims_b=(L, W)):
    return float(min_gap(*a, *dims_a, *b, *dims_b))


def test_radius_is_exact_for_the_reference_car():
    assert circle_radius(L, W) == R


def test_radius_broadcasts():
    r = circle_radius(np.array([[4.5], [3.0]]), np.array([2.0, 1.0]))
    assert r.shape == (2, 2)
    expected = [[1.25, np.hypot(0.75, 0.5)], [np.hypot(0.5, 1.0), np.hypot(0.5, 0.5)]]
    np.testing.assert_allclose(r, expected)


def test_circles_cover_the_rectangle_and_touch_its_corners():
    length, width = 4.0, 1.8
    r = circle_radius(length, width)
    centres = circle_centres([0.0, 0.0], 0.0, length)
    # A dense grid over the rectangle, edges included, must lie inside the union of circles.
    gx, gy = np.meshgrid(np.linspace(-2.0, 2.0, 81), np.linspace(-0.9, 0.9, 37))
    pts = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    dist = np.linalg.norm(pts[:, None, :] - centres[None], axis=-1).min(axis=1)
    assert dist.max() <= r + 1e-12
    # The outer corner of the front third is exactly on the front circle, so r is tight.
    assert np.linalg.norm(np.array([2.0, 0.9]) - centres[2]) == pytest.approx(r, abs=1e-12)


def test_centres_heading_zero_and_rotated_90_degrees():
    np.testing.assert_array_equal(
        circle_centres([1.0, 2.0], 0.0, L), [[-0.5, 2.0], [1.0, 2.0], [2.5, 2.0]]
    )
    np.testing.assert_allclose(
        circle_centres([1.0, 2.0], np.pi / 2, L), [[1.0, 0.5], [1.0, 2.0], [1.0, 3.5]], atol=1e-12
    )
    np.testing.assert_allclose(
        circle_centres([0.0, 0.0], np.pi, 3.0), [[1.0, 0.0], [0.0, 0.0], [-1.0, 0.0]], atol=1e-12
    )


def test_centres_broadcast_shape():
    xy = np.zeros((5, 7, 2))
    assert circle_centres(xy, np.zeros((5, 7)), np.full((5, 1), L)).shape == (5, 7, 3, 2)


def test_touching_in_line_is_exactly_zero_and_not_an_overlap():
    # Front circle of a at x = 1.5, rear circle of b at 5.5 - 1.5 = 4.0: distance 2.5 = 2r.
    a, b = pose(0.0, 0.0), pose(5.5, 0.0)
    assert abs(gap_between(a, b)) <= 1e-12
    assert gap_between(a, b) == 0.0
    assert not overlaps(*a, L, W, *b, L, W)


def test_overlapping_in_line_has_exact_negative_gap():
    # Centre distance 5.0 - 3.0 = 2.0, so the gap is 2.0 - 2.5 = -0.5.
    a, b = pose(0.0, 0.0), pose(5.0, 0.0)
    assert gap_between(a, b) == -0.5
    assert overlaps(*a, L, W, *b, L, W)


@pytest.mark.parametrize("dy, expect_overlap", [(1e-9, False), (-1e-9, True)])
def test_side_by_side_just_above_and_below_two_radii(dy, expect_overlap):
    # Parallel cars side by side: the circles pair up, centre distance is the lateral offset.
    a, b = pose(0.0, 0.0), pose(0.0, 2 * R + dy)
    assert gap_between(a, b) == pytest.approx(dy, abs=1e-14)
    assert bool(overlaps(*a, L, W, *b, L, W)) is expect_overlap


def test_rotated_90_degrees_changes_the_gap():
    a = pose(0.0, 0.0)
    # b crosswise at x = 4: its middle circle (4, 0) meets a's front circle (1.5, 0): 2.5 = 2r.
    assert gap_between(a, pose(4.0, 0.0, np.pi / 2)) == pytest.approx(0.0, abs=1e-12)
    assert gap_between(a, pose(3.5, 0.0, np.pi / 2)) == pytest.approx(-0.5, abs=1e-12)
    # Aligned instead, b's rear circle would be at 2.5: 1.0 - 2.5 = -1.5.
    assert gap_between(a, pose(4.0, 0.0)) == -1.5
    # T-bone from the side: b's rear circle (0, 5 - 1.5) vs a's middle circle: 3.5 - 2.5 = 1.0.
    assert gap_between(a, pose(0.0, 5.0, np.pi / 2)) == pytest.approx(1.0, abs=1e-12)


def test_different_sizes_use_each_radius():
    # a: 6 m x 2 m -> r = hypot(1, 1); b: reference car. In line, a front circle at x = 2.
    a, b = pose(0.0, 0.0), pose(8.0, 0.0)
    expected = (8.0 - 1.5 - 2.0) - (np.sqrt(2.0) + R)
    assert gap_between(a, b, dims_a=(6.0, 2.0)) == pytest.approx(expected, abs=1e-12)


def _drive_into_parked(stop_at=None):
    # a is parked at x = 20; b drives 1 m per step from x = 0 along the same line. Stopping
    # at k = 15 keeps the rear-to-front circle pair the closest one throughout.
    t = 16
    xb = np.arange(t, dtype=float)
    if stop_at is not None:
        xb = np.minimum(xb, stop_at)
    xy_a = np.tile([20.0, 0.0], (t, 1))
    xy_b = np.column_stack([xb, np.zeros(t)])
    return xy_a, np.zeros(t), xy_b, np.zeros(t)


def test_vehicle_driving_into_a_parked_one_overlaps_at_known_step():
    xy_a, psi_a, xy_b, psi_b = _drive_into_parked()
    gaps = per_step_gap(xy_a, psi_a, L, W, xy_b, psi_b, L, W)
    # Nearest circles: a's rear at 18.5, b's front at k + 1.5 -> gap 17 - k - 2.5 = 14.5 - k.
    np.testing.assert_array_equal(gaps, 14.5 - np.arange(16))
    assert int(np.argmax(gaps < 0)) == 15
    assert overlaps(xy_a, psi_a, L, W, xy_b, psi_b, L, W)


def test_vehicle_stopping_short_does_not_overlap():
    xy_a, psi_a, xy_b, psi_b = _drive_into_parked(stop_at=14.0)
    assert min_gap(xy_a, psi_a, L, W, xy_b, psi_b, L, W) == 0.5
    assert not overlaps(xy_a, psi_a, L, W, xy_b, psi_b, L, W)


def _reference_gap(xy_a, psi_a, la, wa, xy_b, psi_b, lb, wb):
    """Loop-based gap for one pair of (T, 2) trajectories, written independently."""
    ra, rb = np.hypot(la / 6, wa / 2), np.hypot(lb / 6, wb / 2)
    best = np.inf
    for k in range(len(xy_a)):
        for i in (-1, 0, 1):
            ca = xy_a[k] + i * la / 3 * np.array([np.cos(psi_a[k]), np.sin(psi_a[k])])
            for j in (-1, 0, 1):
                cb = xy_b[k] + j * lb / 3 * np.array([np.cos(psi_b[k]), np.sin(psi_b[k])])
                best = min(best, np.linalg.norm(ca - cb) - ra - rb)
    return best


def test_n_particles_against_one_ego_broadcast():
    rng = np.random.default_rng(0)
    n, t = 40, 15
    ego_xy = np.cumsum(rng.normal(size=(1, t, 2)), axis=1)
    ego_psi = rng.uniform(-np.pi, np.pi, (1, t))
    # A fixed offset per particle, so some particles stay clear for all 15 steps.
    xy = ego_xy + rng.normal(scale=6.0, size=(n, 1, 2)) + rng.normal(scale=0.3, size=(n, t, 2))
    psi = rng.uniform(-np.pi, np.pi, (n, t))
    lengths, widths = rng.uniform(3.5, 5.5, n), rng.uniform(1.6, 2.1, n)

    steps = per_step_gap(ego_xy, ego_psi, L, W, xy, psi, lengths, widths)
    gaps = min_gap(ego_xy, ego_psi, L, W, xy, psi, lengths, widths)
    hits = overlaps(ego_xy, ego_psi, L, W, xy, psi, lengths, widths)
    assert steps.shape == (n, t) and gaps.shape == (n,) and hits.shape == (n,)
    expected = [_reference_gap(ego_xy[0], ego_psi[0], L, W, xy[i], psi[i], lengths[i], widths[i])
                for i in range(n)]
    np.testing.assert_allclose(gaps, expected, atol=1e-12)
    np.testing.assert_array_equal(hits, np.asarray(expected) < 0)
    assert 0 < hits.sum() < n  # the sample really mixes both outcomes


def test_single_trajectory_gives_a_0d_result():
    xy = np.zeros((4, 2))
    assert min_gap(xy, np.zeros(4), L, W, xy + [0.0, 3.0], np.zeros(4), L, W).shape == ()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"xy_b": np.zeros((3, 3))}, "xy_b"),
        ({"xy_a": np.zeros(2)}, "xy_a"),
        ({"psi_a": np.full(3, np.nan)}, "psi_a"),
        ({"xy_b": np.full((3, 2), np.inf)}, "xy_b"),
        ({"len_b": 0.0}, "len_b"),
        ({"wid_a": -1.0}, "wid_a"),
        ({"psi_b": np.zeros(4)}, "psi_b"),
        ({"xy_b": np.zeros((4, 2)), "psi_b": np.zeros(4)}, "do not broadcast"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    args = dict(xy_a=np.zeros((3, 2)), psi_a=np.zeros(3), len_a=L, wid_a=W,
                xy_b=np.ones((3, 2)), psi_b=np.zeros(3), len_b=L, wid_b=W)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        per_step_gap(**args)


def test_zero_time_steps_rejected():
    with pytest.raises(ValueError, match="T = 0"):
        min_gap(np.zeros((0, 2)), np.zeros(0), L, W, np.zeros((0, 2)), np.zeros(0), L, W)


coord = st.floats(-50.0, 50.0, allow_nan=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
vehicle = st.tuples(coord, coord, angle, st.floats(2.0, 6.0), st.floats(1.0, 2.5))


def _gap(va, vb):
    (xa, ya, pa, la, wa), (xb, yb, pb, lb, wb) = va, vb
    return gap_between(pose(xa, ya, pa), pose(xb, yb, pb), (la, wa), (lb, wb))


@settings(max_examples=200, deadline=None)
@given(vehicle, vehicle)
def test_gap_is_symmetric(va, vb):
    g = _gap(va, vb)
    # Near contact, where decisions are made, the expanded squared distance is exact to 1e-12;
    # in deep overlap with almost coinciding circle centres it loses digits to cancellation
    # (documented in footprint.py: ~1e-8 m), which cannot change an overlap decision.
    tol = 1e-12 if g > -1.0 else 1e-7
    assert g == pytest.approx(_gap(vb, va), abs=tol)


@settings(max_examples=200, deadline=None)
@given(vehicle, vehicle, coord, coord, angle)
def test_gap_is_invariant_under_rigid_motion(va, vb, tx, ty, phi):
    c, s = np.cos(phi), np.sin(phi)

    def moved(v):
        x, y, p, length, width = v
        return (c * x - s * y + tx, s * x + c * y + ty, p + phi, length, width)

    g = _gap(va, vb)
    # the same precision as above: exact near contact, ~1e-8 m lost to cancellation only in deep
    # overlaps where circle centres nearly coincide (hypothesis found one: centres 1e-7 m apart)
    tol = 1e-9 if g > -1.0 else 1e-7
    assert _gap(moved(va), moved(vb)) == pytest.approx(g, abs=tol)
