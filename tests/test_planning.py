"""The rational planning model: MPC backends and bounds, the Laplace IRL fit recovering a known θ
from exactly sampled synthetic demonstrations, and the cost file (CostModel) format."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from conftest import hand_made
from particlepred.errors import DataError
from particlepred.geometry.refpath import ReferencePath
from particlepred.kinematics import KFConfig
from particlepred.planning.cost import Cost, from_block, to_block
from particlepred.planning.costmodel import FORMAT, CostModel
from particlepred.planning.demos import problems, speed_limit
from particlepred.planning.features import ALL_FEATURES, PlanProblem, rollout, rollout_matrices
from particlepred.planning.irl import derivatives, fit_theta, laplace_loglik, position_loglik, positive_part
from particlepred.planning.mpc import A_MAX, A_MIN, MPC, W_MAX, bounds, path_xy, scipy_optimum
from particlepred.resources import embedded_scenes, models_dir

torch.set_num_threads(1)

F, DT = 5, 0.2
KF = KFConfig(q=30.0, r=0.005)
# The six features of the first particlepred-irl-2 cost; the registry has grown since
# (ALL_FEATURES), and the recovery test is repeated on all of them.
NAMES = ("interaction", "speed_gap", "accel_change", "jerk", "lateral_rate_change", "lateral")
TRUE = {"interaction": 2.0, "collision": 0.0, "speed_gap": 0.5, "accel_change": 0.3, "jerk": 0.5, "snap": 0.4,
        "lateral_rate_change": 1.0, "lateral_accel": 0.6, "lateral_jerk": 0.4, "lateral": 2.0}
THETA = np.array([TRUE[k] for k in NAMES])  # scales 1
# The SCP needs up to ~20 iterations where a parked ego dominates the cost; the default stops
# short there (it says so: test_an_mpc_stopped_by_max_iter_says_so).
MAX_ITER = 50


def model(theta=THETA, scales=None, names=NAMES, **kw):
    return CostModel(names, theta, np.ones(len(names)) if scales is None else scales, n_steps=F, nominal="kf", kf=KF,
                     v_des="current", **kw)


@pytest.fixture(scope="module")
def embedded():
    return embedded_scenes()


@pytest.fixture(scope="module")
def real(embedded):
    """Every 25th window of the embedded recording: (problems, recorded controls)."""
    rs, scenes = embedded
    return model().problems(scenes, rs, windows=np.arange(0, scenes.n_windows, 25))


def _copy(p, **changes):
    """A fresh PlanProblem (dataclasses.replace would share the offsets cache, and keep the old
    ego_circles when ego_xy changes)."""
    f = {k.name: getattr(p, k.name) for k in dataclasses.fields(p) if k.name != "cache"}
    f.update(changes)
    return PlanProblem(**f)


def parked(p, ahead=1.0):
    """The ego (three circles 1.5 m apart) parked on the pred's path where the pred would be
    ``ahead`` m after 1 s at its current speed (at least 2 m/s): the interaction drives the optimum."""
    i = min(np.searchsorted(p.path_s, p.s0 + max(p.v0, 2.0) * 1.0 + ahead), len(p.path_xy) - 1)
    tan = np.array([np.cos(p.path_heading[i]), np.sin(p.path_heading[i])])
    circles = p.path_xy[i] + 1.5 * np.array([-1.0, 0.0, 1.0])[:, None] * tan
    return _copy(p, ego_xy=np.repeat(p.path_xy[i][None], p.n, 0), ego_circles=np.repeat(circles[None], p.n, 0))


@pytest.fixture(scope="module")
def parked_problems(real):
    return [parked(p) for p in real[0][:6]]


# -- the planning problem -------------------------------------------------------------------------

def test_a_replaced_problem_does_not_inherit_stale_cached_values(real):
    p = _copy(real[0][0])
    _ = p.v_nom, bounds(p), Cost(NAMES, THETA).value_and_grad(np.zeros(2 * F), p)  # fill the caches
    q = dataclasses.replace(p, s_nom=p.s_nom + DT * np.arange(1, F + 1), v_des=p.v_des + 1.0)
    np.testing.assert_allclose(q.v_nom, np.diff(q.s_nom, prepend=q.s0) / DT)
    assert Cost(NAMES, THETA)(np.zeros((F, 2)), q) == pytest.approx(Cost(NAMES, THETA)(np.zeros((F, 2)), _copy(q)))


# -- MPC -----------------------------------------------------------------------------------------

def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend"):
        MPC(model(), backend="gurobi")


def test_cvxpy_subproblem_is_dpp():
    assert MPC(model(), backend="cvxpy").sub.problem.is_dpp()


def _agree(a, b, rel=1e-4):
    assert not a.fallback and not b.fallback
    assert a.cost == pytest.approx(b.cost, rel=rel, abs=1e-9)
    assert np.abs(a.u - b.u).max() < 1e-2


def test_osqp_and_cvxpy_reach_the_same_optimum_on_real_windows(real):
    fast, ref = MPC(model(), max_iter=MAX_ITER), MPC(model(), max_iter=MAX_ITER, backend="cvxpy")
    for p in real[0]:
        _agree(fast.optimum(p), ref.optimum(p))


def test_osqp_and_cvxpy_agree_where_the_interaction_drives_the_optimum(parked_problems):
    fast, ref = MPC(model(), max_iter=MAX_ITER), MPC(model(), max_iter=MAX_ITER, backend="cvxpy")
    blind = MPC(model(THETA * np.r_[0.0, np.ones(5)]))  # the same cost without the interaction
    for p in parked_problems:
        a, b = fast.optimum(p), ref.optimum(p)
        _agree(a, b)
        alone = blind.optimum(p)
        # the parked ego moves the optimum clearly, towards braking
        assert np.abs(a.u - alone.u).max() > 0.3
        assert a.u[:, 0].sum() < alone.u[:, 0].sum() - 0.5
        assert fast.cost.nonlinear(to_block(a.u), p)[0][0] < fast.cost.nonlinear(to_block(alone.u), p)[0][0]
        assert np.abs(a.u).max() > 0.3 and a.cost < fast.true_cost(np.zeros((F, 2)), p) - 0.1


def _min_gap(p, s, d):
    """The smallest circle-pair gap of the two footprints along a future, as the kernels define it
    (the pred's circles along the path's heading at s)."""
    ang = np.interp(s, p.path_s, p.path_heading)
    tan = np.stack([np.cos(ang), np.sin(ang)], -1)
    pred = path_xy(p, s, d)[:, None, :] + p.pred_offsets[None, :, None] * tan[:, None, :]
    return float((np.linalg.norm(pred[:, :, None, :] - p.ego_circles[:, None, :, :], axis=-1) - p.r_sum).min())


def test_the_collision_term_keeps_the_footprints_apart(real):
    """Ego parked 3.5 m beyond the pred's 1 s position: the nominal overlaps it by 1-2 m; the
    interaction alone lets the optimum drive in, the collision penalty (fit.COLLISION_WEIGHT) brakes."""
    from particlepred.planning.fit import COLLISION_WEIGHT

    names = NAMES + ("collision",)
    soft = MPC(model(), max_iter=MAX_ITER)
    hard = MPC(model(np.r_[THETA, COLLISION_WEIGHT], names=names), max_iter=MAX_ITER)
    for p in [parked(p, ahead=3.5) for p in real[0][:6]]:
        assert _min_gap(p, p.s_nom, p.d_nom) < -1.0
        a, b = soft.optimum(p), hard.optimum(p)
        assert not b.fallback and hard.feasible(b.u, p, tol=1e-6)
        assert _min_gap(p, a.s, a.d) < -0.5
        assert _min_gap(p, b.s, b.d) > -0.05  # the penalty is smoothed over ε = 5 cm
        assert hard.cost.nonlinear(to_block(b.u), p)[0][1] < 1e-2


def test_the_mpc_reaches_the_optimum_with_the_collision_term(real):
    from particlepred.planning.fit import COLLISION_WEIGHT

    cm = model(np.r_[THETA, COLLISION_WEIGHT], names=NAMES + ("collision",))
    gaps = []
    for p in [parked(p, ahead=3.5) for p in real[0][:6]]:
        r = MPC(cm).optimum(p)
        _, c_ref = scipy_optimum(MPC(cm), p, u0=r.u)
        gaps.append(r.cost / c_ref - 1)
    assert max(gaps) < 0.01, np.round(gaps, 4)


def test_scipy_reaches_no_lower_cost_than_the_mpc(real, parked_problems):
    mpc = MPC(model(), max_iter=MAX_ITER)
    for p in list(real[0]) + parked_problems:
        r = mpc.optimum(p)
        # SLSQP from the MPC's optimum polishes it by at most 1e-3 (the SCP stops on a relative
        # gain of 1e-5 per step); from zero it may stop in another local optimum, never lower
        for u0 in (r.u, None):
            _, c_ref = scipy_optimum(mpc, p, u0=u0)
            assert c_ref >= r.cost - 1e-3 * max(1.0, abs(r.cost))


def test_a_feasible_warm_start_reaches_the_cold_start_optimum(real, parked_problems):
    """Real windows: the shifted optimum (what the filter passes next step) and zero. Parked egos
    (non-convex, the SCP converges to ~2e-4): the optimum perturbed by 5 cm/s² and zero."""
    mpc = MPC(model(), max_iter=MAX_ITER)
    rng = np.random.default_rng(0)
    checked = 0
    for p, rel in [(p, 1e-4) for p in real[0]] + [(p, 1e-3) for p in parked_problems]:
        cold = mpc.optimum(p)
        shifted = np.concatenate([cold.u[1:], cold.u[-1:]], 0)
        near = cold.u + rng.normal(0.0, 0.05, cold.u.shape)
        for u0 in ((shifted,) if rel == 1e-4 else (near,)) + (np.zeros((F, 2)),):
            if not mpc.feasible(u0, p):
                continue
            warm = mpc.optimum(p, u0=u0)
            assert not warm.fallback
            assert warm.cost == pytest.approx(cold.cost, rel=rel, abs=1e-9)
            checked += 1
    assert checked >= 25


def test_a_shifted_warm_start_on_a_parked_problem_reaches_the_optimum(parked_problems):
    p = parked_problems[3]
    cold = MPC(model(), max_iter=MAX_ITER).optimum(p)
    shifted = np.concatenate([cold.u[1:], cold.u[-1:]], 0)
    mpc = MPC(model(), max_iter=MAX_ITER)
    assert mpc.feasible(shifted, p)
    warm = mpc.optimum(p, u0=shifted)
    assert warm.cost == pytest.approx(cold.cost, rel=1e-3)


def test_an_infeasible_or_non_finite_warm_start_is_ignored(real):
    mpc = MPC(model())
    p = real[0][0]
    cold = mpc.optimum(p)
    for u0 in (np.full((F, 2), 9.0), np.full((F, 2), np.nan), np.zeros((F + 1, 2))):
        r = mpc.optimum(p, u0=u0)
        assert not r.fallback and mpc.feasible(r.u, p, tol=1e-6)
        assert r.cost == pytest.approx(cold.cost, rel=1e-6)


@pytest.mark.parametrize("change", [{"s0": float("nan")}, {"v0": float("inf")}, {"v_des": float("nan")},
                                    {"ego_xy": "nan"}, {"d_nom": "nan"}])
def test_a_non_finite_problem_takes_the_fallback_without_raising(real, change):
    p = real[0][0]
    change = {k: (np.full_like(getattr(p, k), np.nan) if v == "nan" else v) for k, v in change.items()}
    for backend in ("osqp", "cvxpy"):
        r = MPC(model(), backend=backend).optimum(_copy(p, **change))
        assert r.fallback and r.status.startswith("fallback")
        np.testing.assert_array_equal(r.u, 0.0)


def test_the_optimum_respects_the_bounds(real, parked_problems):
    """Up to the solvers' tolerance: OSQP's eps 1e-7 (see the xfail below for MPC.feasible's own
    1e-9), and cvxpy's default OSQP settings for the cvxpy backend (violations up to ~1e-4)."""
    for backend, tol in (("osqp", 1e-6), ("cvxpy", 5e-4)):
        mpc = MPC(model(), max_iter=MAX_ITER, backend=backend)
        for p in list(real[0]) + parked_problems + _active_bound_problems(real[0]):
            r = mpc.optimum(p)
            assert not r.fallback and mpc.feasible(r.u, p, tol=tol)
            lo, hi, vlo = bounds(p)
            a, w = r.u[:, 0] + p.a_nom, r.u[:, 1] + p.w_nom
            # the absolute controls stay in the box, widened to the nominal's own values
            assert (a >= np.minimum(A_MIN, p.a_nom) - tol).all() and (a <= np.maximum(A_MAX, p.a_nom) + tol).all()
            assert (np.abs(w) <= np.maximum(W_MAX, np.abs(p.w_nom)) + tol).all()
            assert (r.v >= -tol).all()
            np.testing.assert_allclose(r.xy, path_xy(p, r.s, r.d))


def _active_bound_problems(P):
    """Problems whose optimum sits on a bound: a driver wanting 15 m/s more (a <= 2.5 m/s²), one
    whose nominal brakes from 1 m/s at 1.5 m/s² into reversing (v >= 0), one 4 m off its path
    (|w| <= 1 m/s)."""
    out = []
    for p in P[:3]:
        out += [_copy(p, v_des=p.v0 + 15.0), _reversing(p, 1.5), _copy(p, d0=p.d0 + 4.0, d_nom=p.d_nom + 4.0)]
    return out


def _reversing(p, decel):
    """``p`` with a nominal braking from 1 m/s at ``decel`` m/s² through zero into reverse."""
    t = DT * np.arange(1, F + 1)
    return _copy(p, v0=1.0, s_nom=p.s0 + t - 0.5 * decel * t**2, v_des=0.0)


def test_active_bounds_are_active(real):
    mpc = MPC(model(), max_iter=MAX_ITER)
    probs = _active_bound_problems(real[0])[:3]
    fast, stop, side = (mpc.optimum(p) for p in probs)
    assert not (fast.fallback or stop.fallback or side.fallback)
    assert (fast.u[:, 0] + probs[0].a_nom).max() == pytest.approx(A_MAX, abs=1e-5)
    assert (probs[1].v_nom < 0).any() and stop.v.min() == pytest.approx(0.0, abs=1e-5)
    assert np.abs(side.u[:, 1] + probs[2].w_nom).max() == pytest.approx(W_MAX, abs=1e-5)


def test_a_nominal_braking_into_reverse_stops_instead(real):
    p = _reversing(real[0][0], 3.0)
    r = MPC(model()).optimum(p)
    assert not r.fallback, r.status
    assert r.v.min() >= -1e-6


def test_mpc_feasible_accepts_the_mpcs_own_optimum_on_an_active_bound(real):
    p = _copy(real[0][0], v_des=real[0][0].v0 + 15.0)
    mpc = MPC(model())
    r = mpc.optimum(p)
    assert mpc.feasible(r.u, p)
    assert mpc.optimum(p, u0=r.u).iterations == 1  # a warm start at the optimum stops at once


def test_an_mpc_stopped_by_max_iter_says_so(parked_problems):
    p = parked_problems[3]
    r = MPC(model(), max_iter=1).optimum(p)
    best = MPC(model(), max_iter=MAX_ITER).optimum(p)
    _, c_ref = scipy_optimum(MPC(model()), p, u0=best.u)
    assert best.cost == pytest.approx(c_ref, rel=1e-3) and best.status == "optimal"  # the reference is sound
    assert r.cost > best.cost * (1 + 1e-3)  # one iteration is short of it ...
    assert r.status == "max_iter"  # ... which the result says


def test_mpc_result_is_the_rollout_of_its_controls(real):
    mpc = MPC(model())
    for p in real[0][:3]:
        r = mpc.optimum(p)
        v, s, d = rollout(r.u, p)
        np.testing.assert_allclose(np.stack([r.v, r.s, r.d]), np.stack([v, s, d]))
        assert r.cost == pytest.approx(mpc.true_cost(r.u, p), rel=1e-12)
        assert mpc.state_costs(s[None], d[None], p)[0] == pytest.approx(r.cost, rel=1e-9)


def test_the_osqp_mpc_pickles(real):
    import pickle

    mpc = MPC(model())
    back = pickle.loads(pickle.dumps(mpc))
    p = real[0][1]
    assert back.optimum(p).cost == pytest.approx(mpc.optimum(p).cost, rel=1e-6)


# -- IRL: recover a known θ from exact samples of exp(-C) ------------------------------------------

def _synth_path(rng):
    n = 321  # 160 m at 0.5 m
    if rng.random() < 0.5:
        xy = np.column_stack([np.linspace(0.0, 160.0, n), np.zeros(n)])
    else:  # gently curved: radius 40-90 m, left or right
        R = rng.uniform(40.0, 90.0) * rng.choice([-1.0, 1.0])
        a = np.linspace(0.0, 160.0 / abs(R), n)
        xy = np.column_stack([abs(R) * np.sin(a), R * (1.0 - np.cos(a))])
    th = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return xy @ rot.T + rng.uniform(-50.0, 50.0, 2)


def synth_problem(rng, dist=(1.0, 4.0)):
    """A pred on a synthetic path; the ego holds a fixed offset of ``dist`` m (centre to centre)
    from the pred's nominal positions, in a random direction. One circle per vehicle (the
    PlanProblem default)."""
    path = ReferencePath(_synth_path(rng))
    s0, d0, v0 = 40.0, rng.normal(0.0, 0.8), rng.uniform(4.0, 9.0)
    a0, w0 = rng.uniform(-0.8, 0.8), rng.normal(0.0, 0.15)
    t = DT * np.arange(1, F + 1)
    s_nom, d_nom = s0 + v0 * t + 0.5 * a0 * t**2, d0 + w0 * t
    v_des, r_sum = v0 + rng.normal(0.0, 2.0), rng.uniform(2.2, 2.6)
    al, D = rng.uniform(-np.pi, np.pi), rng.uniform(*dist)
    ego = path.to_cartesian(s_nom, d_nom)[0] + D * np.array([np.cos(al), np.sin(al)])
    return PlanProblem(path.xy, path.s, path.heading, s0, d0, v0, s_nom, d_nom, v_des, ego, r_sum, DT)


def draw_demo(mpc, p, rng, n_steps=100, inflate=1.2):
    """One exact draw from p(u) ∝ exp(−C(u)) (no bounds: the IRL model has none): an independence
    Metropolis–Hastings chain whose proposal is the Laplace Gaussian at the MPC optimum, widened
    by ``inflate``. Returns the draw and the chain's acceptance rate."""
    r = mpc.optimum(p)
    assert not r.fallback
    x = to_block(r.u)
    H = mpc.Hq + sum(w * positive_part(h) for w, h in zip(mpc.cost.w_nl, mpc.cost.nonlinear(x, p, hessian=True)[2]))
    L = np.linalg.cholesky(inflate**2 * np.linalg.inv(H))
    z = rng.standard_normal((n_steps, 2 * F))
    xs = x + z @ L.T
    _, s, d = rollout(from_block(xs), p)
    logw = -mpc.cost.state_costs(s, d, p) + 0.5 * (z**2).sum(-1)  # log target − log proposal
    cur, acc = 0, 0
    for k, lu in zip(range(1, n_steps), np.log(rng.random(n_steps - 1))):
        if lu < logw[k] - logw[cur]:
            cur, acc = k, acc + 1
    return from_block(xs[cur]), acc / (n_steps - 1)


def make_demos(cm, n, seed):
    """n synthetic problems and one exact demonstration each under ``cm``; their derivatives."""
    rng = np.random.default_rng(seed)
    mpc = MPC(cm)
    P, U, acc = [], [], []
    for _ in range(n):
        p = synth_problem(rng)
        u, a = draw_demo(mpc, p, rng)
        P.append(p)
        U.append(u)
        acc.append(a)
    U = np.array(U)
    return cm, P, U, np.array(acc), derivatives(P, U, cm.names)


@pytest.fixture(scope="module")
def synthetic_demos():
    return make_demos(model(), 1500, 20240601)


def test_synthetic_demonstrations_come_close(synthetic_demos):
    cm, P, U, acc, _ = synthetic_demos
    unit = Cost(("interaction",), [1.0])
    phi = np.array([unit.nonlinear(to_block(u), p)[0][0] for p, u in zip(P, U)])
    gap = np.array([np.hypot(*(path_xy(p, *rollout(u, p)[1:]) - p.ego_xy).T).min() for p, u in zip(P, U)])
    assert np.median(gap) < 3.0 and (gap < 1.5).mean() > 0.1  # centre distances
    assert np.median(phi) > 1.0  # Σ_t exp(−gap): the term is far from negligible
    assert 0.3 < acc.mean() < 0.9  # the chains move


def _recover(demos, theta, fixed=None):
    cm, P, U, acc, (g, hq, hi) = demos
    est, ll = fit_theta(g, hq, hi, cm.scales, cm.names, fixed=fixed)
    print(f"\n{len(P)} demonstrations, MH acceptance {acc.mean():.3f}")
    for k, a, b in zip(cm.names, theta, est):
        print(f"  {k:20s} true {a:.3f}  recovered {b:.3f}" + (f"  ({b / a - 1:+.1%})" if a else "  (held)"))
    np.testing.assert_allclose(est, theta, rtol=0.2)
    for k, v in (fixed or {}).items():
        assert est[cm.names.index(k)] == v
    assert ll == pytest.approx(float(laplace_loglik(est, g, hq, hi, cm.scales, cm.names)), rel=1e-12)
    assert ll >= float(laplace_loglik(theta, g, hq, hi, cm.scales, cm.names))


def test_irl_recovers_a_known_theta_for_every_weight(synthetic_demos):
    _recover(synthetic_demos, THETA)


def test_irl_recovers_a_known_theta_with_every_registry_feature():
    """The same on all of ALL_FEATURES: jerk/snap and their lateral kin are nearly collinear over
    five steps, so this takes 2500 demonstrations for 20 %. The collision weight is held out of
    the fit at its true value, as fit_irl holds it; that value is 0 here: half of these
    demonstrations overlap their ego, and with a stiff penalty on them the Laplace expansion at
    each demonstration no longer describes exp(−C) (with θ_collision = 100 the fit misses
    lateral_accel by +290 %)."""
    missing = [k for k in ALL_FEATURES if k not in TRUE]
    assert not missing, f"give the new features {missing} a true weight in TRUE"
    theta = np.array([TRUE[k] for k in ALL_FEATURES])
    _recover(make_demos(model(theta, names=ALL_FEATURES), 2500, 7), theta, fixed={"collision": TRUE["collision"]})


def test_irl_recovery_is_scale_invariant(synthetic_demos):
    """With scales as fit.py computes them (mean Σ_t φ_k), the fit returns θ_k · scale_k / 1."""
    cm, P, U, _, (g, hq, hi) = synthetic_demos
    unit = cm.with_theta(np.ones(len(cm.names))).cost
    scales = np.array([unit.feature_sums(to_block(u), p) for p, u in zip(P, U)]).mean(0)
    est1, ll1 = fit_theta(g, hq, hi, np.ones(len(cm.names)), cm.names)
    est2, ll2 = fit_theta(g, hq, hi, scales, cm.names, theta0=THETA * scales)
    np.testing.assert_allclose(est2 / scales, est1, rtol=1e-3)
    assert ll2 == pytest.approx(ll1, abs=1e-6)


@pytest.mark.parametrize("value", [0.0, 0.7, 3.25])
def test_fit_theta_holds_a_fixed_weight_exactly(synthetic_demos, value):
    cm, _, _, _, (g, hq, hi) = synthetic_demos
    free, ll_free = fit_theta(g, hq, hi, cm.scales, cm.names)
    est, ll = fit_theta(g, hq, hi, cm.scales, cm.names, fixed={"interaction": value})
    assert est[0] == value
    assert (est[1:] > 0).all() and ll <= ll_free + 1e-9
    if value == 0.0:
        assert ll < ll_free - 0.05  # the interaction carries real signal in these demonstrations


def test_derivatives_are_the_costs_gradient_and_hessian(synthetic_demos):
    cm, P, U, _, (g, hq, hi) = synthetic_demos
    w = cm.weights
    for i in range(0, 500, 50):
        x = to_block(U[i])
        _, grad = cm.cost.value_and_grad(x, P[i])
        np.testing.assert_allclose(np.einsum("k,ki->i", w, g[i]), grad, rtol=1e-9, atol=1e-12)
        h_int = cm.cost.nonlinear(x, P[i], hessian=True)[2][0]
        assert hi.shape[1] == 1  # one non-quadratic feature among NAMES: the interaction
        H = np.einsum("k,kij->ij", w, hq) + w[0] * hi[i, 0]
        np.testing.assert_allclose(H, cm.cost.quad_hessian(F, DT) + w[0] * positive_part(h_int), atol=1e-10)
        assert np.linalg.eigvalsh(hi[i, 0]).min() >= -1e-10


def test_laplace_objective_matches_its_formula(synthetic_demos):
    cm, _, _, _, (g, hq, hi) = synthetic_demos
    theta = THETA * np.array([0.5, 1.5, 1.0, 2.0, 0.7, 1.1])
    per = laplace_loglik(theta, g, hq, hi, cm.scales, cm.names, per_demo=True).numpy()
    w = theta / cm.scales
    for i in range(0, 500, 37):
        G = np.einsum("k,ki->i", w, g[i])
        H = np.einsum("k,kij->ij", w, hq) + w[0] * hi[i, 0]
        ref = -0.5 * G @ np.linalg.solve(H, G) + 0.5 * np.linalg.slogdet(H)[1] - 0.5 * len(G) * math.log(2 * math.pi)
        assert per[i] == pytest.approx(ref, rel=1e-9)
    assert float(laplace_loglik(theta, g, hq, hi, cm.scales, cm.names)) == pytest.approx(per.mean(), rel=1e-12)


def test_positive_part():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 6, 6))
    S = A @ np.swapaxes(A, -1, -2)  # PSD
    np.testing.assert_allclose(positive_part(S), S, atol=1e-10)
    np.testing.assert_allclose(positive_part(-S), 0.0, atol=1e-10)
    B = positive_part(A)
    assert np.linalg.eigvalsh(B).min() >= -1e-10
    np.testing.assert_allclose(positive_part(B), B, atol=1e-10)  # idempotent
    sym = 0.5 * (A + np.swapaxes(A, -1, -2))
    np.testing.assert_allclose(positive_part(sym) - positive_part(-sym), sym, atol=1e-10)


def test_position_loglik_is_the_change_of_variables():
    Bs, Bd = rollout_matrices(F, DT)
    logdet = np.linalg.slogdet(Bs)[1] + np.linalg.slogdet(Bd)[1]
    assert position_loglik(-3.0, F, DT) == pytest.approx(-3.0 - logdet, rel=1e-12)


# -- demonstrations from the embedded recording ------------------------------------------------------

@pytest.mark.parametrize("nominal", ["kf", "ctra", "frenet"])
def test_every_nominal_reproduces_the_recorded_future(embedded, nominal):
    rs, scenes = embedded
    w = np.arange(0, scenes.n_windows, 40)
    P, U = problems(scenes, rs, nominal=nominal, kf=KF, windows=w)
    H = scenes.n_hist
    for p, u, k in zip(P, U, w):
        _, s, d = rollout(u, p)
        np.testing.assert_allclose(path_xy(p, s, d), scenes.arrays["pred_xy"][k, H:H + F], atol=1e-6)
        assert p.v_des >= p.v0 - 1e-12  # hist_max never undercuts the current speed


def test_cli_offers_every_nominal():
    from particlepred.cli import build_parser
    from particlepred.planning.demos import NOMINALS

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    nominal = next(a for a in sub.choices["fit-irl"]._actions if a.dest == "nominal")
    assert tuple(nominal.choices) == NOMINALS


def test_ctra_nominal_is_the_kf_state_turned_at_constant_rate(embedded):
    """The "ctra" nominal is the KF state's CTRA extrapolation moved to the path frame: back in
    x, y it is that extrapolation (to the projection's precision)."""
    from particlepred.kinematics import kf_ctra

    rs, scenes = embedded
    w = np.arange(0, scenes.n_windows, 40)
    P, _ = problems(scenes, rs, nominal="ctra", kf=KF, windows=w, demos=False)
    H = scenes.n_hist
    ext = kf_ctra(scenes.arrays["pred_xy"][w, :H], scenes.arrays["pred_v"][w, 0], F, KF)
    for p, e in zip(P, ext):
        np.testing.assert_allclose(path_xy(p, p.s_nom, p.d_nom), e, atol=1e-3)


def test_bad_problem_settings_are_refused(embedded):
    rs, scenes = embedded
    with pytest.raises(ValueError, match="nominal"):
        problems(scenes, rs, nominal="cv")
    with pytest.raises(ValueError, match="v_des"):
        problems(scenes, rs, v_des="limit")


def test_speed_limit_is_the_85th_percentile_of_pred_speeds(embedded):
    _, scenes = embedded
    v = np.hypot(*scenes.arrays["pred_v"][:, scenes.n_hist - 1].T)
    assert speed_limit(scenes) == pytest.approx(np.quantile(v, 0.85))


# -- the cost file ---------------------------------------------------------------------------------

def test_cost_file_round_trip(tmp_path):
    cm = model(THETA * 1.3, np.array([0.5, 2.0, 1.0, 3.0, 0.25, 1.5]), meta={"heldout_loglik": -3.5, "command": "x"})
    path = tmp_path / "cost.json"
    cm.save(path)
    back = CostModel.load(path)
    assert json.loads(path.read_text())["format"] == FORMAT == "particlepred-irl-2"
    assert back.names == cm.names and back.n_steps == F and back.nominal == "kf" and back.v_des == "current"
    assert back.kf == KF and back.dt == cm.dt and back.meta == cm.meta
    np.testing.assert_array_equal(back.theta, cm.theta)
    np.testing.assert_array_equal(back.scales, cm.scales)
    np.testing.assert_array_equal(back.weights, cm.weights)
    assert back.weight("lateral") == cm.weights[-1] and back.weight("nonexistent") == 0.0
    sub = CostModel(("speed_gap", "lateral"), [1.0, 2.0], [1.0, 1.0])
    sub.save(tmp_path / "sub.json")
    assert CostModel.load(tmp_path / "sub.json").names == ("speed_gap", "lateral")


def _edit(obj, key, value):
    obj = json.loads(json.dumps(obj))
    if "." in key:
        a, b = key.split(".")
        obj[a][b] = value
    else:
        obj[key] = value
    return obj


BAD = {
    "non-JSON": "{\"format\": ",
    "old format": lambda o: _edit(o, "format", "particlepred-irl-1"),
    "unknown feature": lambda o: _edit(_edit(_edit(o, "features", o["features"][:-1] + ["acceleration"]),
                                              "theta.acceleration", 1.0), "scales.acceleration", 1.0),
    "theta string": lambda o: _edit(o, "theta.jerk", "2.0"),
    "theta null": lambda o: _edit(o, "theta.jerk", None),
    "theta negative": lambda o: _edit(o, "theta.jerk", -1.0),
    "theta missing": lambda o: {**o, "theta": {k: v for k, v in o["theta"].items() if k != "jerk"}},
    "scale NaN": lambda o: _edit(o, "scales.lateral", float("nan")),
    "scale inf": lambda o: _edit(o, "scales.lateral", float("inf")),
    "scale zero": lambda o: _edit(o, "scales.lateral", 0.0),
    "n_steps 0": lambda o: _edit(o, "n_steps", 0),
    "n_steps string": lambda o: _edit(o, "n_steps", "5"),
    "n_steps float": lambda o: _edit(o, "n_steps", 5.0),
    "bad nominal": lambda o: _edit(o, "nominal", "cv"),
    "not an object": lambda o: [o],
}


@pytest.mark.parametrize("case", ["missing file"] + list(BAD))
def test_cost_file_errors_are_one_line_data_errors_naming_the_file(tmp_path, case):
    path = tmp_path / "cost.json"
    model().save(path)
    hand_made(tmp_path)
    obj = json.loads(path.read_text())
    if case == "missing file":
        path = tmp_path / "none.json"
    elif isinstance(BAD[case], str):
        path.write_text(BAD[case])
    else:
        path.write_text(json.dumps(BAD[case](obj)))
    with pytest.raises(DataError) as err:
        CostModel.load(path)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg
    if case == "missing file":
        assert "not found" in msg
    if case == "old format":
        assert "particlepred-irl-2" in msg and "refit" in msg


def test_cost_model_refuses_bad_arguments():
    with pytest.raises(ValueError, match="features"):
        CostModel(("interaction", "acceleration"), [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="features"):
        CostModel(("lateral", "lateral"), [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="one value per feature"):
        CostModel(NAMES, np.ones(5), np.ones(6))
    with pytest.raises(ValueError, match="nominal"):
        CostModel(NAMES, np.ones(6), np.ones(6), nominal="cv")


def test_shipped_cost_files():
    """The one test reading models/irl-ft*/cost.json: both shipped costs, in the new format."""
    files = sorted(models_dir().glob("irl-ft*/cost.json"))
    assert [f.parent.name for f in files] == ["irl-ft", "irl-ft-3s"]
    assert all(json.loads(f.read_text()).get("format") == FORMAT for f in files)
    for f in files:
        cm = CostModel.load(f)
        assert set(cm.names) <= set(ALL_FEATURES) and (cm.theta >= 0).all()
        meta = cm.meta
        assert meta["heldout_loglik"] > meta["heldout_loglik_handset"]
        # (not compared with heldout_loglik_shuffled: a 1 s cost fixes its interaction weight from
        # the 3 s fit, while the shuffled reference fits it freely, so it may tie or win slightly)
