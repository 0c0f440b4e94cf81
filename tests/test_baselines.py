"""Baselines and metrics: the batched KF equals filterpy run window by window."""

import numpy as np
import pytest

from particlepred.evaluation.baselines import constant_velocity
from particlepred.kinematics import MAX_CURVATURE, KFConfig, _kalman, ctra, kf_ca, kf_state, tune_kf
from particlepred.evaluation.metrics import collision_rate, min_ade_fde, rmse_table


def test_batched_kf_matches_plain_filterpy_loop():
    rng = np.random.default_rng(0)
    hist = np.cumsum(rng.normal(1.0, 0.3, (4, 6, 2)), axis=1)
    v0 = rng.normal(5.0, 1.0, (4, 2))
    cfg = KFConfig(q=3.0, r=0.05)
    batched = kf_ca(hist, v0, 5, cfg)
    for w in range(4):
        kf = _kalman(cfg)
        kf.x = np.array([hist[w, 0, 0], v0[w, 0], 0.0, hist[w, 0, 1], v0[w, 1], 0.0])
        for k in range(1, 6):
            kf.predict()
            kf.update(hist[w, k])
        out = []
        for _ in range(5):
            kf.predict()
            out.append(kf.x[[0, 3]].copy())
        np.testing.assert_allclose(batched[w], np.array(out), atol=1e-9)


def test_constant_velocity_and_exact_ca_case():
    cv = constant_velocity(np.zeros((1, 2)), np.array([[2.0, 1.0]]), 3)
    np.testing.assert_allclose(cv[0], [[0.4, 0.2], [0.8, 0.4], [1.2, 0.6]])
    # noise-free constant acceleration: a well-tuned CA filter extrapolates it closely
    t = 0.2 * np.arange(11)
    x = 1.0 * t + 0.5 * 2.0 * t**2
    hist = np.stack([np.column_stack([x[:6], np.zeros(6)])])
    pred = kf_ca(hist, np.array([[1.0, 0.0]]), 5, KFConfig(q=1.0, r=0.005))
    assert np.abs(pred[0, :, 0] - x[6:]).max() < 0.1


def test_tune_kf_picks_the_grid_minimum():
    rng = np.random.default_rng(1)
    hist = np.cumsum(rng.normal(1.0, 0.1, (50, 11, 2)), axis=1)
    best, table = tune_kf(hist[:, :6], np.full((50, 2), 5.0), hist[:, 6:], grid_q=(0.1, 10.0), grid_r=(0.01, 0.5))
    assert table[(best.q, best.r)] == min(table.values())


def test_metrics_on_hand_cases():
    gt = np.zeros((2, 2, 2))
    pred = np.array([[[3.0, 4.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]])
    rmse, std = rmse_table(pred, gt)
    np.testing.assert_allclose(rmse, [np.sqrt(12.5), 0.0])
    np.testing.assert_allclose(std, [2.5, 0.0])
    samples = np.stack([pred, gt], axis=1)  # (W, 2, F, 2)
    assert min_ade_fde(samples, gt, k=2) == (0.0, 0.0)
    assert min_ade_fde(samples, gt, k=1) == pytest.approx((1.25, 0.0))


def test_collision_rate_counts_overlapping_joint_samples():
    # two joint samples: in the first both cars drive into the same spot, in the second they stay 20 m apart
    t = np.arange(4)[None, :, None] * np.array([1.0, 0.0])
    pred = np.stack([np.array([[0.0, 0.0]]) + t[0], np.array([[0.0, 0.0]]) + t[0]])[None]
    ego = np.stack([np.array([[6.0, 0.0]]) - t[0], np.array([[6.0, 20.0]]) + 0 * t[0]])[None]
    dims = np.array([[4.5, 2.0]])
    rate = collision_rate(pred, np.zeros(1), dims, ego, np.zeros(1), dims)
    assert rate == 0.5


def _ctra_by_integration(x, F, dt=0.2, sub=2000):
    """CTRA by small midpoint steps, a vehicle that would reverse held where it stops; speed,
    heading and turn rate read from the state by rotating it into the velocity's frame."""
    vel, acc = x[:, [1, 4]], x[:, [2, 5]]
    v = np.hypot(*vel.T)
    th = np.arctan2(vel[:, 1], vel[:, 0])
    c, s = np.cos(th), np.sin(th)
    a = c * acc[:, 0] + s * acc[:, 1]  # along the heading
    om = np.clip((-s * acc[:, 0] + c * acc[:, 1]) / v, -MAX_CURVATURE * v, MAX_CURVATURE * v)  # sideways / v
    p, out, h = x[:, [0, 3]].copy(), [], dt / sub
    for k in range(F * sub):
        vm, tm = np.maximum(v + a * h / 2, 0.0), th + om * h / 2
        p = p + h * np.where(v > 0, vm, 0.0)[:, None] * np.stack([np.cos(tm), np.sin(tm)], 1)
        v = np.maximum(v + a * h, 0.0)
        th = np.where(v > 0, th + om * h, th)
        if (k + 1) % sub == 0:
            out.append(p.copy())
    return np.stack(out, 1)


def test_ctra_closed_form_matches_integration():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, 6)) * [5, 4, 2, 5, 4, 2]
    x[:10, [2, 5]] = 0.0  # straight at constant speed
    x[10:20, [2, 5]] = 0.3 * x[10:20, [1, 4]] + 1e-5 * x[10:20, [4, 1]] * [1, -1]  # |ω| < 1e-4: the series
    x[20:30, [2, 5]] = -2.0 * x[20:30, [1, 4]]  # braking to a stop within the horizon
    np.testing.assert_allclose(ctra(x, 15), _ctra_by_integration(x, 15), atol=1e-6)


def test_ctra_equals_ca_without_turning_and_is_finite_at_rest():
    hist = np.stack([np.column_stack([3 * t + 0.5 * t**2, 2 * t]) for t in [0.2 * np.arange(6)]])
    x = kf_state(hist, np.array([[3.0, 2.0]]))
    x[:, [2, 5]] = 0.4 * x[:, [1, 4]]  # acceleration along the velocity: no turn
    np.testing.assert_allclose(ctra(x, 5), x[:, [0, 3]][:, None] + np.arange(1, 6)[None, :, None] * 0.2
                               * x[:, [1, 4]][:, None] * (1 + 0.5 * 0.4 * 0.2 * np.arange(1, 6))[None, :, None], atol=1e-12)
    rest = np.zeros((1, 6))
    assert np.array_equal(ctra(rest, 5), np.zeros((1, 5, 2)))


def test_ctra_caps_the_curvature_at_a_crawl_and_turns_left_for_a_left_acceleration():
    # 0.2 m/s with 1 m/s² to the left: uncapped, ω = 5 rad/s would spin it on the spot
    x = np.array([[0.0, 0.2, 0.0, 0.0, 0.0, 1.0]])
    p = ctra(x, 5)[0]
    assert np.all(np.diff(p[:, 0]) > 0) and np.all(p[:, 1] > 0)  # forward, drifting left
    assert np.allclose(p[-1], [0.2 * np.sin(MAX_CURVATURE * 0.2) / (MAX_CURVATURE * 0.2),
                               0.2 * (1 - np.cos(MAX_CURVATURE * 0.2)) / (MAX_CURVATURE * 0.2)])
    # from rest, the acceleration sets the heading: 1 m/s² north-east for 1 s covers 0.5 m
    r = ctra(np.array([[0.0, 0.0, 0.6, 0.0, 0.0, 0.8]]), 5)[0, -1]
    assert np.allclose(r, [0.3, 0.4])


def test_ctra_refuses_a_misshapen_state():
    with pytest.raises(ValueError, match=r"\(W, 6\)"):
        ctra(np.zeros(6), 5)


def test_bound_turn_clips_only_the_lateral_acceleration_of_moving_states():
    from particlepred.kinematics import bound_turn

    x = np.array([[0.0, 2.0, 1.0, 0.0, 0.0, 5.0],   # 2 m/s, 5 m/s² across: a 0.8 m turning radius
                  [0.0, 2.0, 1.0, 0.0, 0.0, -0.5],  # 0.5 m/s² across: within 0.2 · 2² = 0.8
                  [0.0, 0.3, 0.0, 0.0, 0.0, 3.0],   # 0.3 m/s: below the speed the bound applies at
                  [0.0, 0.0, 1.0, 0.0, 0.0, 1.0]])  # at rest
    out = bound_turn(x, MAX_CURVATURE)
    np.testing.assert_array_equal(out[0], [0.0, 2.0, 1.0, 0.0, 0.0, MAX_CURVATURE * 4.0])  # along kept, across clipped
    np.testing.assert_array_equal(out[1:], x[1:])  # bit for bit where the bound does not bind
    # the same in any direction: a rotated state is clipped to the rotated bound, sign kept
    c, s = np.cos(2.0), np.sin(2.0)
    R = np.array([[c, -s], [s, c]])
    v, a = R @ [2.0, 0.0], R @ [1.0, -5.0]
    got = bound_turn(np.array([[0.0, v[0], a[0], 0.0, v[1], a[1]]]), MAX_CURVATURE)[0, [2, 5]]
    np.testing.assert_allclose(got, R @ [1.0, -MAX_CURVATURE * 4.0], atol=1e-12)


def test_kf_ca_with_a_turn_bound_stays_on_a_car_path_and_changes_nothing_else():
    t = 0.2 * np.arange(6)
    straight = np.column_stack([3 * t, 0 * t])
    # a history that swerves at the end: its filtered state turns far tighter than a car can
    swerve = straight + np.array([[0, 0]] * 4 + [[0, 0.15], [0, 0.6]])
    hist = np.stack([straight, swerve])
    v0 = np.array([[3.0, 0.0], [3.0, 0.0]])
    cfg = KFConfig(q=100.0, r=0.005)
    free, bounded = kf_ca(hist, v0, 5, cfg), kf_ca(hist, v0, 5, cfg, max_curvature=MAX_CURVATURE)
    np.testing.assert_array_equal(bounded[0], free[0])  # the straight one is within the bound
    x = kf_state(hist, v0, cfg)[1]
    across = (x[1] * x[5] - x[4] * x[2]) / np.hypot(x[1], x[4])
    assert abs(across) / (x[1] ** 2 + x[4] ** 2) > 1.5 * MAX_CURVATURE  # the filter's own state: tighter than a car turns
    # the bounded prior is the CA extrapolation of the bounded state, whose turn is a car's
    from particlepred.kinematics import bound_turn

    xb = bound_turn(x[None], MAX_CURVATURE)[0]
    across_b = (xb[1] * xb[5] - xb[4] * xb[2]) / np.hypot(xb[1], xb[4])
    np.testing.assert_allclose(abs(across_b) / (xb[1] ** 2 + xb[4] ** 2), MAX_CURVATURE, rtol=1e-12)
    dt = 1.0
    np.testing.assert_allclose(bounded[1, -1], [xb[0] + xb[1] * dt + 0.5 * xb[2] * dt**2,
                                                xb[3] + xb[4] * dt + 0.5 * xb[5] * dt**2], atol=1e-9)
    assert abs(bounded[1, -1, 1] - free[1, -1, 1]) > 0.5  # the swerve no longer carries on
