"""Tests for particlepred.geometry.feasibility.

The hand-solvable scene: two straight roads crossing at right angles at the origin, A driving
along +x (heading 0), B along +y (heading pi/2), s = 0 at the crossing on both. Both cars are
4.5 m x 2.0 m, so r = 1.25 m, r_a + r_b = 2.5 m and the circle centres sit at s - 1.5, s,
s + 1.5 on their own road. A's centres lie on the x axis and B's on the y axis, so the squared
distance of a pair is x_i**2 + y_j**2, minimised by the circle of each car nearest the origin.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from particlepred.geometry.feasibility import (
    Feasibility,
    braking_profile,
    check_feasibility,
    constant_speed_profile,
)
from particlepred.geometry.footprint import min_gap

CAR = (4.5, 2.0)


class Line:
    """Straight reference path through the origin; d is positive to the left."""

    def __init__(self, heading):
        self.psi = heading
        self.u = np.array([np.cos(heading), np.sin(heading)])
        self.n = np.array([-self.u[1], self.u[0]])
        self.calls = []

    def to_cartesian(self, s, d):
        s, d = np.asarray(s, dtype=float), np.asarray(d, dtype=float)
        self.calls.append(s.shape)
        return s[..., None] * self.u + d[..., None] * self.n, np.full(s.shape, self.psi)


def roads():
    return Line(0.0), Line(np.pi / 2)


def test_braking_profile_exact_piecewise():
    # v = 10, a = 4: stops at t = 2.5 s after 10**2 / 8 = 12.5 m, then stays at -7.5.
    np.testing.assert_allclose(
        braking_profile(-20.0, 10.0, 4.0, 0.5, 7),
        [-20.0, -15.5, -12.0, -9.5, -8.0, -7.5, -7.5, -7.5],
        atol=1e-12,
    )
    fine = braking_profile(-20.0, 10.0, 4.0, 0.05, 120)
    assert fine.shape == (121,)
    assert fine[-1] == -7.5
    assert np.all(np.diff(fine) >= 0.0)
    np.testing.assert_array_equal(fine[50:], -7.5)


def test_braking_profile_broadcasts_and_standing_start():
    s = braking_profile([0.0, 5.0, 1.0], [0.0, 2.0, 8.0], 4.0, 0.25, 8)
    assert s.shape == (3, 9)
    np.testing.assert_array_equal(s[0], 0.0)
    assert s[1, -1] == pytest.approx(5.5, abs=1e-12)  # 2**2 / 8 = 0.5 m
    assert s[2, -1] == pytest.approx(9.0, abs=1e-12)  # 8**2 / 8 = 8 m


def test_constant_speed_profile():
    np.testing.assert_allclose(constant_speed_profile(-20.0, 10.0, 0.5, 4), [-20, -15, -10, -5, 0])
    assert constant_speed_profile(3.0, 0.0, 0.1, 0).tolist() == [3.0]


@settings(max_examples=100, deadline=None)
@given(st.floats(-100, 100), st.floats(0, 40), st.floats(0.5, 9), st.floats(0.01, 0.5))
def test_braking_never_reverses_nor_overshoots(s0, v0, decel, dt):
    s = braking_profile(s0, v0, decel, dt, 200)
    stop = s0 + v0**2 / (2 * decel)
    assert np.all(np.diff(s) >= -1e-12)
    assert s.max() <= stop + 1e-9
    assert np.all(s <= constant_speed_profile(s0, v0, dt, 200) + 1e-9)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: braking_profile(0.0, -1.0, 4.0, 0.1, 5), "v0"),
        (lambda: braking_profile(0.0, 1.0, 0.0, 0.1, 5), "decel"),
        (lambda: braking_profile(np.nan, 1.0, 4.0, 0.1, 5), "s0"),
        (lambda: braking_profile(0.0, 1.0, 4.0, -0.1, 5), "dt"),
        (lambda: braking_profile(0.0, 1.0, 4.0, 0.1, -1), "n_steps"),
        (lambda: constant_speed_profile(0.0, 1.0, 0.1, 2.5), "n_steps"),
        (lambda: constant_speed_profile(0.0, np.inf, 0.1, 2), "v0"),
    ],
)
def test_profile_validation_names_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_feasible_is_either_case():
    assert Feasibility(True, False, 1.0, -1.0).feasible
    assert Feasibility(False, True, -1.0, 1.0).feasible
    assert not Feasibility(False, False, -1.0, -1.0).feasible


def test_nobody_braking_collides():
    # Both at -20 m with 10 m/s reach the origin together at t = 2 s: every centre pair
    # coincides pairwise on the axes, middle circles both at (0, 0): gap 0 - 2.5 = -2.5.
    a, b = roads()
    s = constant_speed_profile(-20.0, 10.0, 0.05, 120)
    xy_a, psi_a = a.to_cartesian(s, 0 * s)
    xy_b, psi_b = b.to_cartesian(s, 0 * s)
    assert min_gap(xy_a, psi_a, *CAR, xy_b, psi_b, *CAR) == pytest.approx(-2.5, abs=1e-12)


def test_braking_in_time_avoids_the_crossing_car():
    # A brakes: s_a(t) = -20 + 10 t - 2 t**2 until t = 2.5 s, stopping at -7.5 (front circle at
    # -6). B passes at constant speed; its rear circle y_r = s_b - 1.5 = 10 t - 21.5 is the
    # one nearest the origin for t >= 2.0. A's front circle x_f = s_a + 1.5. On the 0.05 s grid:
    #   t = 2.15: x_f = -6.245, y_r =  0.0 -> dist 6.245
    #   t = 2.20: x_f = -6.18,  y_r =  0.5 -> dist sqrt(38.1924 + 0.25) = 6.20019...
    #   t = 2.25: x_f = -6.125, y_r =  1.0 -> dist sqrt(37.515625 + 1.0) = 6.20610...
    # so the minimum gap is sqrt(38.4424) - 2.5 = 3.70019... The scene is symmetric, so the
    # case with B braking gives the same number.
    res = check_feasibility(Line(0.0), -20.0, 10.0, CAR, Line(np.pi / 2), -20.0, 10.0, CAR)
    expected = np.sqrt(38.4424) - 2.5
    assert res.a_brakes_ok and res.b_brakes_ok and res.feasible
    assert res.min_gap_a_brakes == pytest.approx(expected, abs=1e-9)
    assert res.min_gap_b_brakes == pytest.approx(expected, abs=1e-9)


def test_braking_too_late_fails_but_the_other_car_can_brake():
    # A at -8 m, 10 m/s, B at -20 m, 10 m/s.
    # Case A brakes: A stops at -8 + 12.5 = 4.5, inside the crossing, while B (constant) passes.
    # A's rear circle x_r = s_a - 1.5 is nearest the origin; B's front y_f = 10 t - 18.5:
    #   t = 1.75: s_a = 3.375, x_r = 1.875, y_f = -1.0 -> dist sqrt(3.515625 + 1) = 2.1250
    #   t = 1.80: s_a = 3.52,  x_r = 2.02,  y_f = -0.5 -> dist sqrt(4.0804 + 0.25) = 2.0809
    #   t = 1.85: s_a = 3.655, x_r = 2.155, y_f =  0.0 -> dist 2.155
    # so min_gap_a_brakes = sqrt(4.3304) - 2.5 = -0.41904...
    # Case B brakes: A clears the crossing at constant speed (x_r = 10 t - 9.5) while B
    # stops at -7.5; B's front y_f = -18.5 + 10 t - 2 t**2. At t = 1.35: x_r = 4.0 and
    # y_f = -8.645; the neighbours t = 1.30 (3.5, -8.88) and 1.40 (4.5, -8.42) are farther,
    # so min_gap_b_brakes = sqrt(16 + 74.736025) - 2.5 = 7.02554...
    a, b = roads()
    res = check_feasibility(a, -8.0, 10.0, CAR, b, -20.0, 10.0, CAR)
    assert not res.a_brakes_ok
    assert res.b_brakes_ok and res.feasible
    assert res.min_gap_a_brakes == pytest.approx(np.sqrt(4.3304) - 2.5, abs=1e-9)
    assert res.min_gap_b_brakes == pytest.approx(np.sqrt(90.736025) - 2.5, abs=1e-9)


def test_too_close_for_either_to_brake_is_infeasible():
    # Both at -6 m, 10 m/s: clear at t = 0 (front circles at (-4.5, 0) and (0, -4.5)), but
    # braking stops the braking car at +6.5 m, beyond the crossing. With A braking, at t = 0.6
    # B's middle circle is at the origin and A's middle at -6 + 6 - 0.72 = -0.72, so the gap
    # is at most 0.72 - 2.5 = -1.78; by symmetry the same holds with B braking.
    a, b = roads()
    res = check_feasibility(a, -6.0, 10.0, CAR, b, -6.0, 10.0, CAR)
    assert not res.feasible
    assert res.min_gap_a_brakes <= -1.78 + 1e-12
    assert res.min_gap_a_brakes == pytest.approx(res.min_gap_b_brakes, abs=1e-12)


def test_touching_is_not_collision_free():
    # Parked side by side on parallel roads 2.5 m apart: gap exactly 0 -> not ok.
    a = Line(0.0)
    b = Line(0.0)
    b.to_cartesian = lambda s, d: (np.stack([s, np.full(s.shape, 2.5)], -1), np.zeros(s.shape))
    res = check_feasibility(a, 0.0, 0.0, CAR, b, 0.0, 0.0, CAR)
    assert res.min_gap_a_brakes == 0.0 and res.min_gap_b_brakes == 0.0
    assert not res.feasible


def test_horizon_and_dt_set_the_number_of_samples():
    a, b = roads()
    check_feasibility(a, -50.0, 5.0, CAR, b, -50.0, 5.0, CAR)
    assert a.calls == [(121,), (121,)] and b.calls == [(121,), (121,)]
    a, b = roads()
    check_feasibility(a, -50.0, 5.0, CAR, b, -50.0, 5.0, CAR, horizon=1.0, dt=0.3)
    assert a.calls == [(5,), (5,)]  # ceil(1 / 0.3) = 4 steps past t = 0


@pytest.mark.parametrize(
    "change, match",
    [
        ({"v_a": -1.0}, "v_a"),
        ({"v_b": np.nan}, "v_b"),
        ({"s_b": np.nan}, "s_b"),
        ({"s_a": [1.0, 2.0]}, "s_a"),
        ({"decel": 0.0}, "decel"),
        ({"decel": -4.0}, "decel"),
        ({"horizon": 0.0}, "horizon"),
        ({"dt": np.inf}, "dt"),
        ({"dims_a": (4.5,)}, "dims_a"),
        ({"dims_b": (4.5, -2.0)}, "dims_b"),
        ({"dims_b": (np.nan, 2.0)}, "dims_b"),
    ],
)
def test_check_feasibility_validation_names_the_argument(change, match):
    a, b = roads()
    args = dict(path_a=a, s_a=-20.0, v_a=10.0, dims_a=CAR, path_b=b, s_b=-20.0, v_b=10.0,
                dims_b=CAR)
    args.update(change)
    with pytest.raises(ValueError, match=match):
        check_feasibility(**args)


def test_bad_paths_are_reported():
    a, b = roads()
    with pytest.raises(TypeError, match="path_a"):
        check_feasibility(object(), 0.0, 1.0, CAR, b, 0.0, 1.0, CAR)
    b.to_cartesian = lambda s, d: (np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="path_b"):
        check_feasibility(a, 0.0, 1.0, CAR, b, 0.0, 1.0, CAR)
    b.to_cartesian = lambda s, d: (np.full(s.shape + (2,), np.nan), np.zeros(s.shape))
    with pytest.raises(ValueError, match="path_b"):
        check_feasibility(a, 0.0, 1.0, CAR, b, 0.0, 1.0, CAR)
