"""The numpy and numba costs equal the torch reference (values, and the interaction gradient)."""

import numpy as np
import pytest
import torch

from particlepred.geometry.routeset import RouteSet
from particlepred.planning import fastcost
from particlepred.planning.demos import problems
from particlepred.planning.features import _path_point, cost, rollout
from particlepred.planning.irl import CostModel
from particlepred.resources import data_dir, models_dir, routeset_path
from particlepred.scenes.build import build_scenes


@pytest.fixture(scope="module")
def setup():
    rs = RouteSet.load(routeset_path("DR_USA_Roundabout_FT"))
    scenes = build_scenes([str(data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv")], rs)
    P, U = problems(scenes, rs, windows=np.arange(0, scenes.n_windows, 25))
    return P, U, CostModel.load(models_dir() / "irl-ft" / "cost.json")


def test_cost_and_rollout_match_torch(setup):
    P, U, cm = setup
    rng = np.random.default_rng(0)
    w = cm.theta / cm.scales
    for p, u in zip(P, U):
        uu = u + rng.normal(0, 0.7, (8,) + u.shape)  # a batch around the demonstration
        ref = cost(torch.as_tensor(uu), p, cm.theta, cm.scales, cm.v_limit).numpy()
        np.testing.assert_allclose(fastcost.control_cost(uu, p, w, cm.v_limit), ref, rtol=1e-10, atol=1e-10)
        v, s, d = fastcost.rollout(uu, p)
        vt, st, dt = (x.numpy() for x in rollout(torch.as_tensor(uu), p))
        np.testing.assert_allclose(np.stack([v, s, d]), np.stack([vt, st, dt]), atol=1e-12)
        xy_t = _path_point(p, torch.as_tensor(s), torch.as_tensor(d)).numpy()
        np.testing.assert_allclose(fastcost.path_point(p, s, d)[0], xy_t, atol=1e-10)


def _autograd_interaction(u, p, cm):
    th = np.zeros(5)
    th[0] = cm.theta[0]
    t = torch.as_tensor(u).clone().requires_grad_(True)
    cost(t, p, th, cm.scales, cm.v_limit).backward()
    return t.grad.numpy()


def _kernel(u, p, cm):
    from particlepred.planning import _kernels
    from particlepred.planning.features import GAP_SCALE_M

    return _kernels.cost_and_grad(np.ascontiguousarray(u, float), p.s0, p.v0, p.d0, p.a0, p.dt,
                                  np.asarray(p.path_s, float), np.asarray(p.path_xy, float),
                                  np.asarray(p.path_heading, float), np.asarray(p.ego_xy, float), p.r_sum,
                                  cm.theta / cm.scales, cm.v_limit, GAP_SCALE_M)


def test_interaction_gradient_matches_autograd(setup):
    P, U, cm = setup
    checked = 0
    for p, u in zip(P, U):
        _, g = _kernel(u, p, cm)
        np.testing.assert_allclose(g, _autograd_interaction(u, p, cm), rtol=1e-8, atol=1e-12)
        checked += np.abs(g).max() > 1e-6  # some windows are close enough for a real gradient
    assert checked >= 1


def test_state_cost_of_a_rollout_equals_the_control_cost(setup):
    P, U, cm = setup
    w = cm.theta / cm.scales
    for p, u in zip(P, U):
        _, s, d = fastcost.rollout(u, p)
        assert fastcost.state_cost(s, d, p, w, cm.v_limit) == pytest.approx(fastcost.control_cost(u, p, w, cm.v_limit), rel=1e-12)


def test_numba_kernel_matches_the_numpy_mirror(setup):
    P, U, cm = setup
    w = cm.theta / cm.scales
    rng = np.random.default_rng(1)
    for p, u in zip(P, U):
        uu = u + rng.normal(0, 0.5, u.shape)
        c, g = _kernel(uu, p, cm)
        assert c == pytest.approx(fastcost.control_cost(uu, p, w, cm.v_limit), rel=1e-11)
        np.testing.assert_allclose(g, _autograd_interaction(uu, p, cm), rtol=1e-9, atol=1e-13)


def test_batched_numba_state_costs_match_the_numpy_mirror(setup):
    from particlepred.planning import _kernels
    from particlepred.planning.features import GAP_SCALE_M

    P, U, cm = setup
    w = cm.theta / cm.scales
    rng = np.random.default_rng(2)
    for p, u in zip(P, U):
        _, s, d = fastcost.rollout(u + rng.normal(0, 0.5, (50,) + u.shape), p)
        got = _kernels.state_costs(s, d, p.s0, p.v0, p.a0, p.dt, np.asarray(p.path_s, float),
                                   np.asarray(p.path_xy, float), np.asarray(p.path_heading, float),
                                   np.asarray(p.ego_xy, float), p.r_sum, w, cm.v_limit, GAP_SCALE_M)
        np.testing.assert_allclose(got, fastcost.state_cost(s, d, p, w, cm.v_limit), rtol=1e-11)
