"""IRL cost, Laplace objective, MPC (cvxpy DPP + SCP) against scipy, and the fallback."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from particlepred.errors import DataError
from particlepred.planning.demos import problems, speed_limit
from particlepred.planning.features import FEATURES, controls_from_states, feature_sums, rollout
from particlepred.planning.irl import CostModel, derivatives, fit_theta, laplace_loglik
from particlepred.planning.mpc import MPC, scipy_optimum
from particlepred.resources import models_dir
from particlepred.scenes.build import build_scenes

SHIPPED = models_dir() / "irl-ft" / "cost.json"


@pytest.fixture(scope="module")
def scenes(ft_files, ft_routes):
    return build_scenes(ft_files[:1], ft_routes)


@pytest.fixture(scope="module")
def cost_model():
    return CostModel.load(SHIPPED)


@pytest.fixture(scope="module")
def probs(scenes, ft_routes):
    return problems(scenes, ft_routes, windows=np.arange(0, scenes.n_windows, 10))


def test_recorded_controls_reproduce_the_recorded_future(scenes, ft_routes):
    P, U = problems(scenes, ft_routes, windows=[0, 5])
    for k, w in enumerate([0, 5]):
        v, s, d = rollout(torch.as_tensor(U[k]), P[k])
        path = ft_routes.paths[scenes.pred_route[w]]
        s_true, d_true = path.to_frenet(scenes.pred_xy[w, 6:])
        np.testing.assert_allclose(s.numpy(), s_true, atol=1e-9)
        np.testing.assert_allclose(d.numpy(), d_true, atol=1e-9)
    u = controls_from_states(0.0, 2.0, 0.0, np.array([0.4, 0.8]), np.zeros(2))
    np.testing.assert_allclose(u, 0.0, atol=1e-12)


def test_gradient_and_hessian_match_finite_differences(probs, cost_model):
    P, U = probs
    p, u = P[1], U[1]
    g, h = derivatives([p], [u], cost_model.v_limit)
    x0 = u.ravel()
    eps = 1e-5

    def f(x):
        return feature_sums(torch.as_tensor(x.reshape(-1, 2)), p, cost_model.v_limit).numpy()

    for i in range(len(x0)):
        e = np.zeros_like(x0)
        e[i] = eps
        fd_g = (f(x0 + e) - f(x0 - e)) / (2 * eps)
        np.testing.assert_allclose(g[0, :, i].numpy(), fd_g, rtol=1e-5, atol=1e-7)
        tp = torch.as_tensor(x0 + e).requires_grad_(True)
        tm = torch.as_tensor(x0 - e).requires_grad_(True)
        gp = torch.autograd.functional.jacobian(lambda x: feature_sums(x.reshape(-1, 2), p, cost_model.v_limit), tp)
        gm = torch.autograd.functional.jacobian(lambda x: feature_sums(x.reshape(-1, 2), p, cost_model.v_limit), tm)
        np.testing.assert_allclose(h[0, :, :, i].numpy(), ((gp - gm) / (2 * eps)).numpy(), rtol=1e-4, atol=1e-6)


def test_laplace_objective_matches_its_formula(probs, cost_model):
    P, U = probs
    g, h = derivatives(P[:3], U[:3], cost_model.v_limit)
    theta = cost_model.theta
    th = theta / cost_model.scales
    vals = []
    for i in range(3):
        G = np.einsum("k,ki->i", th, g[i].numpy())
        H = np.einsum("k,kij->ij", th, h[i].numpy())
        lam, V = np.linalg.eigh(0.5 * (H + H.T))
        lam = np.maximum(lam, 1e-6)
        Hinv = V @ np.diag(1 / lam) @ V.T
        vals.append(-0.5 * G @ Hinv @ G + 0.5 * np.log(lam).sum() - 0.5 * len(G) * np.log(2 * np.pi))
    assert float(laplace_loglik(theta, g, h, cost_model.scales)) == pytest.approx(np.mean(vals), rel=1e-9)


@pytest.mark.parametrize("backend", ["osqp", "cvxpy"])
def test_mpc_agrees_with_scipy(probs, cost_model, backend):
    mpc = MPC(cost_model, backend=backend)
    if backend == "cvxpy":
        assert mpc.sub.problem.is_dpp()
    P, _ = probs
    for p in P[:6]:
        r = mpc.optimum(p)
        _, c_ref = scipy_optimum(mpc, p)
        assert not r.fallback
        assert r.cost == pytest.approx(c_ref, rel=5e-3, abs=1e-4)
        assert (r.u[:, 0] >= -4.0 - 1e-6).all() and (r.v >= -1e-6).all()


def test_osqp_and_cvxpy_backends_reach_the_same_optimum(probs, cost_model):
    fast, ref = MPC(cost_model), MPC(cost_model, backend="cvxpy")
    P, _ = probs
    for p in P[:10]:
        a, b = fast.optimum(p), ref.optimum(p)
        assert not a.fallback and not b.fallback
        assert a.cost == pytest.approx(b.cost, rel=1e-3, abs=1e-4)
        assert np.abs(a.xy - b.xy).max() < 0.05


def test_warm_start_from_an_infeasible_guess_still_returns_a_feasible_optimum(probs, cost_model):
    mpc = MPC(cost_model)
    p = probs[0][0]
    r = mpc.optimum(p, u0=np.full((mpc.F, 2), 3.0))  # a > A_MAX, |w| > W_MAX
    assert (r.u[:, 0] <= 2.5 + 1e-6).all() and (np.abs(r.u[:, 1]) <= 1 + 1e-6).all()


def test_unknown_backend_is_refused(cost_model):
    with pytest.raises(ValueError, match="backend"):
        MPC(cost_model, backend="gurobi")


def test_optimum_is_cheaper_than_the_recorded_future(probs, cost_model):
    mpc = MPC(cost_model)
    P, U = probs
    ok = [mpc.optimum(p).cost <= mpc.true_cost(u, p) + 1e-9 for p, u in zip(P, U)]
    assert np.mean(ok) >= 0.95


@pytest.mark.parametrize("change", [{"v0": -8.0}, {"s0": float("nan")}])
def test_infeasible_or_bad_problem_takes_the_fallback(probs, cost_model, change):
    p = dataclasses.replace(probs[0][0], **change)
    r = MPC(cost_model).optimum(p)
    assert r.fallback and r.status.startswith("fallback")
    if np.isfinite(p.s0):
        # documented fallback: constant speed max(v0, 0), lateral offset held
        assert np.all(r.v >= -1e-9) and r.u[1:, 0].tolist() == [0.0] * (len(r.u) - 1)


def test_recover_a_known_theta_from_synthetic_demonstrations(probs, cost_model):
    """Demonstrations drawn from the Laplace model of a known θ (the MPC optimum plus
    Gaussian noise with covariance H⁻¹) give back that θ."""
    P, _ = probs
    true = np.array([1.0, 0.5, 2.0, 1.0, 0.5])
    model = CostModel(true, cost_model.scales, cost_model.v_limit, {})
    mpc = MPC(model)
    rng = np.random.default_rng(0)
    probs_rep, demos = [], []
    for p in P * 4:
        u_opt = mpc.optimum(p).u
        _, h = derivatives([p], [u_opt], model.v_limit)
        H = np.einsum("k,kij->ij", true / model.scales, h[0].numpy())
        lam, V = np.linalg.eigh(0.5 * (H + H.T))
        z = V @ (rng.standard_normal(len(lam)) / np.sqrt(np.maximum(lam, 1e-6)))
        probs_rep.append(p)
        demos.append(u_opt + z.reshape(-1, 2))
    g, h = derivatives(probs_rep, np.array(demos), model.v_limit)
    est, _ = fit_theta(g, h, model.scales, theta0=np.ones(5))
    quad = [1, 2, 3, 4]  # the quadratic features; the interaction is near zero in these windows
    np.testing.assert_allclose(est[quad], true[quad], rtol=0.35)


def test_cost_file_round_trip_and_errors(tmp_path, cost_model):
    path = tmp_path / "c.json"
    cost_model.save(path)
    back = CostModel.load(path)
    np.testing.assert_array_equal(back.theta, cost_model.theta)
    obj = json.loads(path.read_text())
    obj["theta"]["jerk"] = -1.0
    path.write_text(json.dumps(obj))
    with pytest.raises(DataError, match=">= 0"):
        CostModel.load(path)
    path.write_text("{")
    with pytest.raises(DataError, match="corrupt"):
        CostModel.load(path)
    with pytest.raises(DataError, match="not found"):
        CostModel.load(tmp_path / "none.json")


def test_shipped_theta_beats_both_references():
    obj = json.loads(SHIPPED.read_text())
    assert set(obj["theta"]) == set(FEATURES)
    assert obj["heldout_loglik"] > obj["heldout_loglik_handset"]
    assert obj["heldout_loglik"] > obj["heldout_loglik_shuffled"]
    assert obj["train_files"][-1] == "vehicle_tracks_027"


def test_speed_limit_is_the_85th_percentile_of_pred_speeds(scenes):
    v = np.hypot(*scenes.pred_v[:, 5].T)
    assert speed_limit(scenes) == pytest.approx(np.quantile(v, 0.85))


def test_shipped_theta_explains_unseen_demonstrations_better_than_hand_set(ft_files, ft_routes, cost_model):
    """Recomputed on both embedded test recordings (every 3rd window), not read from the file."""
    both = build_scenes(ft_files, ft_routes)
    P, U = problems(both, ft_routes, windows=np.arange(0, both.n_windows, 3))
    g, h = derivatives(P, U, cost_model.v_limit)
    fitted = float(laplace_loglik(cost_model.theta, g, h, cost_model.scales))
    handset = float(laplace_loglik(np.ones(len(FEATURES)), g, h, cost_model.scales))
    assert fitted > handset


def _parked_ego_problems(probs):
    """Each problem with the ego parked on the pred's path v0·1 s + 3 m ahead: the
    interaction term dominates and the optimum must brake (its gradient matters)."""
    out = []
    for p in probs[0][:6]:
        i = np.searchsorted(p.path_s, p.s0 + max(p.v0, 2.0) * 1.0 + 3.0)
        out.append(dataclasses.replace(p, ego_xy=np.repeat(p.path_xy[min(i, len(p.path_xy) - 1)][None], len(p.ego_xy), 0)))
    return out


def test_backends_agree_where_the_interaction_term_matters(probs, cost_model):
    fast, ref = MPC(cost_model), MPC(cost_model, backend="cvxpy")
    braked = 0
    for p in _parked_ego_problems(probs):
        a, b = fast.optimum(p), ref.optimum(p)
        assert a.cost == pytest.approx(b.cost, rel=1e-3, abs=1e-3)
        assert np.abs(a.u - b.u).max() < 0.05
        braked += a.u[:, 0].min() < -1.0
    assert braked >= 4  # the parked ego really shapes the optimum


def test_a_feasible_warm_start_reaches_the_cold_start_optimum(probs, cost_model):
    mpc = MPC(cost_model)
    checked = 0
    for p in _parked_ego_problems(probs) + list(probs[0][:10]):
        cold = mpc.optimum(p)
        shifted = np.concatenate([cold.u[1:], cold.u[-1:]], 0)  # what the filter passes next step
        if not mpc.feasible(shifted, p):
            continue
        warm = mpc.optimum(p, u0=shifted)
        assert not warm.fallback and warm.cost <= cold.cost + 1e-3 * max(1.0, abs(cold.cost))
        checked += 1
    assert checked >= 6
