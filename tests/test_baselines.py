"""Baselines and metrics: the batched KF equals filterpy run window by window."""

import numpy as np
import pytest

from particlepred.evaluation.baselines import constant_velocity
from particlepred.kinematics import KFConfig, _kalman, kf_ca, tune_kf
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
