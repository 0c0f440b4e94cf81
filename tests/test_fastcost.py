"""The planning cost's backends agree with an independent torch float64 autograd reference.

Checked: the numba kernel of the two non-quadratic features, interaction and collision (value,
gradient and Hessian in (s, d)), the same pushed through the linear rollout by
:meth:`Cost.nonlinear` / :meth:`Cost.safety` (gradient and Hessian in the controls),
:meth:`Cost.value_and_grad` and the exact Hessian of the whole cost, the batched
:meth:`Cost.state_costs` against :meth:`Cost.__call__`, every quadratic registry feature against
its formula, and the rollout against :func:`controls_from_states`. Each on real embedded
windows (where the vehicles are far apart) and on synthetic problems where the ego is within
0-3 m of the pred, so the interaction term is large and footprints overlap.
"""

import numpy as np
import pytest
import torch

from particlepred.geometry.refpath import ReferencePath
from particlepred.kinematics import KFConfig
from particlepred.planning import _kernels
from particlepred.planning.cost import Cost, from_block, to_block
from particlepred.planning.costmodel import CostModel
from particlepred.planning.features import (ALL_FEATURES, GAP_SCALE_M, NONLINEAR, QUADRATIC, REGISTRY, PlanProblem,
                                           controls_from_states, offsets, rollout, rollout_matrices,
                                           stacked_matrices)
from particlepred.planning.mpc import path_xy
from particlepred.resources import embedded_scenes

torch.set_num_threads(1)

F, DT = 5, 0.2
# arbitrary, distinct weights θ / scale for every registry feature, so a feature swapped for another shows up
WEIGHTS = np.random.default_rng(11).uniform(0.3, 2.5, len(ALL_FEATURES))
TOL = 1e-9


# -- problems ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def real():
    """Every 25th window of the embedded recording, on the route the pred drove."""
    rs, scenes = embedded_scenes()
    K = len(ALL_FEATURES)
    cm = CostModel(ALL_FEATURES, np.ones(K), np.ones(K), n_steps=F, nominal="kf", kf=KFConfig(q=30.0, r=0.005),
                   v_des="current")
    windows = np.arange(0, scenes.n_windows, 25)
    P, U = cm.problems(scenes, rs, windows=windows)
    paths = [rs.paths[int(scenes.arrays["pred_route"][w])] for w in windows]
    return P, U, paths, scenes, windows


def _synth_path(rng, kind):
    n = 321  # 160 m at 0.5 m
    if kind == "straight":
        xy = np.column_stack([np.linspace(0.0, 160.0, n), np.zeros(n)])
    else:
        R = rng.uniform(15.0, 60.0) * rng.choice([-1.0, 1.0])
        a = np.linspace(0.0, 160.0 / abs(R), n)
        xy = np.column_stack([abs(R) * np.sin(a), R * (1.0 - np.cos(a))])
    th = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return ReferencePath(xy @ rot.T + rng.uniform(-100.0, 100.0, 2))


def synth_problem(rng, kind="curved", dist=(0.0, 3.0), s0=40.0, circles=3):
    """A pred on a synthetic path whose ego stays ``dist`` m (centre to centre) from the pred's
    nominal positions; both vehicles are ``circles`` circles (1: their centres, 3: 4.5 m cars)."""
    path = _synth_path(rng, kind)
    d0, v0, a0, w0 = rng.normal(0.0, 1.0), rng.uniform(3.0, 9.0), rng.uniform(-1.0, 1.0), rng.normal(0.0, 0.3)
    t = DT * np.arange(1, F + 1)
    s_nom, d_nom = s0 + v0 * t + 0.5 * a0 * t**2, d0 + w0 * t
    dirs = rng.uniform(-np.pi, np.pi, F)
    ego = path.to_cartesian(s_nom, d_nom)[0]
    ego = ego + rng.uniform(*dist, (F, 1)) * np.column_stack([np.cos(dirs), np.sin(dirs)])
    unit = np.array([-1.0, 0.0, 1.0]) if circles == 3 else np.zeros(1)
    psi = rng.uniform(-np.pi, np.pi, (F, 1, 1))
    ego_circles = ego[:, None, :] + 1.5 * unit[None, :, None] * np.concatenate([np.cos(psi), np.sin(psi)], -1)
    return PlanProblem(path.xy, path.s, path.heading, s0, d0, v0, s_nom, d_nom, v0 + rng.normal(0.0, 1.5), ego,
                       rng.uniform(1.2, 2.6) if circles == 3 else rng.uniform(2.2, 2.6), DT,
                       pred_offsets=1.5 * unit, ego_circles=ego_circles)


@pytest.fixture(scope="module")
def close():
    """Synthetic problems with the ego 0-3 m from the pred: straight and curved paths, one or
    three circles per vehicle, and two whose rollout runs past the path's end (the kernels
    extend the end segment there)."""
    rng = np.random.default_rng(7)
    P = [synth_problem(rng, k, circles=c) for k in ("straight", "curved") for c in (1, 3, 3)]
    P += [synth_problem(rng, "curved", s0=155.0), synth_problem(rng, "straight", s0=158.0, circles=1)]
    return P


def _controls(rng, n, scale=0.8):
    return rng.normal(0.0, scale, (n, F, 2))


# -- the torch float64 reference -------------------------------------------------------------------

def _t(a):
    return torch.tensor(np.array(a, dtype=np.float64))


def nonlinear_torch(s, d, p):
    """(interaction φ_t, collision ψ_t) per step for (s, d) (..., F) -> (..., F, 2): the kernels'
    path interpolation and the two vehicles' circles, written out. Per circle pair, with
    γ = ‖p_i − e_j‖ − r_sum and p_i = xy(s, d) + c_i·t(θ): φ = exp(−γ / g), ψ = (ε log(1 + e^(−γ/ε)))²."""
    S, P, TH = _t(p.path_s), _t(p.path_xy), _t(p.path_heading)
    i = torch.clamp(torch.searchsorted(S, s.detach().contiguous()) - 1, 0, len(S) - 2)
    q = (s - S[i]) / (S[i + 1] - S[i])
    ang = TH[i] + q * (TH[i + 1] - TH[i])
    seg = P[i + 1] - P[i]
    tan = torch.stack([torch.cos(ang), torch.sin(ang)], -1)
    nor = torch.stack([-torch.sin(ang), torch.cos(ang)], -1)
    xy = P[i] + q[..., None] * seg + d[..., None] * nor  # (..., F, 2)
    pred = xy[..., None, :] + _t(p.pred_offsets)[:, None] * tan[..., None, :]  # (..., F, I, 2)
    ego = _t(p.ego_circles)  # (F, J, 2)
    gap = torch.sqrt(((pred[..., :, None, :] - ego[:, None, :, :]) ** 2).sum(-1) + 1e-9) - p.r_sum  # (..., F, I, J)
    phi = torch.exp(-gap / GAP_SCALE_M).sum((-1, -2))
    eps = _kernels.EPS
    psi = ((eps * torch.logaddexp(torch.zeros_like(gap), -gap / eps)) ** 2).sum((-1, -2))
    return torch.stack([phi, psi], -1)


def rollout_torch(x, p):
    """(v, s, d) of x = (u_a, u_w) (2F,): semi-implicit Euler as two cumulative sums."""
    ua, uw = x[:F], x[F:]
    v = _t(p.v_nom) + p.dt * torch.cumsum(ua, 0)
    s = _t(p.s_nom) + p.dt * torch.cumsum(p.dt * torch.cumsum(ua, 0), 0)
    d = _t(p.d_nom) + p.dt * torch.cumsum(uw, 0)
    return v, s, d


def _diff(x, order):
    """Backward differences of the deviations, zero before t = 1."""
    for _ in range(order):
        x = x - torch.cat([torch.zeros(1, dtype=x.dtype), x[:-1]])
    return x


def features_torch(x, p):
    """Σ_t φ_k of every feature, in the order of ALL_FEATURES, from the module docstring's formulas."""
    v, s, d = rollout_torch(x, p)
    ua, uw = x[:F], x[F:]
    nl = nonlinear_torch(s, d, p)
    per_step = {"interaction": nl[:, 0], "collision": nl[:, 1], "speed_gap": (v - p.v_des) ** 2,
                "accel_change": ua**2, "jerk": _diff(ua, 1) ** 2, "snap": _diff(ua, 2) ** 2,
                "lateral_rate_change": uw**2, "lateral_accel": _diff(uw, 1) ** 2, "lateral_jerk": _diff(uw, 2) ** 2,
                "lateral": d**2}
    return torch.stack([per_step[k].sum() for k in ALL_FEATURES])


def cost_torch(x, p, weights=WEIGHTS):
    return (features_torch(x, p) * _t(weights)).sum()


def _kernel_args(p):
    """The kernels' arguments after (s, d): path, pred circle offsets, ego circles, r_sum, gap scale."""
    a = np.ascontiguousarray
    return (a(p.path_s, dtype=np.float64), a(p.path_xy, dtype=np.float64), a(p.path_heading, dtype=np.float64),
            a(p.pred_offsets, dtype=np.float64), a(p.ego_circles, dtype=np.float64), float(p.r_sum), GAP_SCALE_M)


def _close(a, b, tol=TOL):
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol * max(1e-3, float(np.abs(b).max())))


@pytest.fixture(params=["real", "close"])
def problems(request):
    v = request.getfixturevalue(request.param)
    return v[0] if request.param == "real" else v


# -- the numba kernel in (s, d) -------------------------------------------------------------------

def test_close_problems_really_exercise_the_nonlinear_terms(close):
    unit = Cost(NONLINEAR, [1.0, 1.0])
    nl = np.array([unit.nonlinear(np.zeros(2 * F), p)[0] / F for p in close])  # per step
    assert nl[:, 0].max() > 2.0 and np.median(nl[:, 0]) > 0.3  # φ ~ 1 a pair at contact
    assert (nl[:, 1] > 1e-3).sum() >= 3  # some footprints overlap: the collision term is on


def test_kernel_matches_autograd_in_s_d(problems):
    rng = np.random.default_rng(0)
    for p in problems:
        for u in _controls(rng, 3):
            _, s, d = rollout(u, p)
            val, g, h = _kernels.interaction_derivs(s, d, *_kernel_args(p))
            assert val.shape == (F, 2) and g.shape == (F, 2, 2) and h.shape == (F, 2, 2, 2)
            ref = nonlinear_torch(_t(s), _t(d), p).numpy()
            _close(val, ref)
            for m in range(2):  # interaction, collision
                f = lambda z: nonlinear_torch(z[:F], z[F:], p)[:, m].sum()  # noqa: E731
                z = _t(np.concatenate([s, d])).requires_grad_(True)
                ref_g = torch.autograd.grad(f(z), z)[0].numpy()
                ref_h = torch.autograd.functional.hessian(f, z).numpy()
                _close(g[:, m], np.stack([ref_g[:F], ref_g[F:]], -1))
                blocks = np.stack([np.stack([np.diag(ref_h[:F, :F]), np.diag(ref_h[:F, F:])], -1),
                                   np.stack([np.diag(ref_h[F:, :F]), np.diag(ref_h[F:, F:])], -1)], -2)
                _close(h[:, m], blocks)
                # each step's term depends on that step alone: the rest of the Hessian is zero
                off = ref_h.copy()
                for a in (0, F):
                    for b in (0, F):
                        off[a:a + F, b:b + F] -= np.diag(np.diag(ref_h[a:a + F, b:b + F]))
                assert np.abs(off).max() <= 1e-12 * max(1.0, np.abs(ref_h).max())
            _close(_kernels.interaction_values(s[None], d[None], *_kernel_args(p)), ref.sum(0)[None])


def test_batched_values_match_autograd_reference(close):
    rng = np.random.default_rng(1)
    for p in close:
        _, s, d = rollout(_controls(rng, 40), p)
        got = _kernels.interaction_values(np.ascontiguousarray(s), np.ascontiguousarray(d), *_kernel_args(p))
        _close(got, nonlinear_torch(_t(s), _t(d), p).sum(-2).numpy())


def test_kernel_interpolation_is_the_reference_paths_inside_the_path(real):
    """path_xy (the kernels' interpolation) is ReferencePath.to_cartesian inside the path."""
    P, _, paths, _, _ = real
    rng = np.random.default_rng(2)
    for p, path in zip(P, paths):
        s = rng.uniform(1.0, path.length - 1.0, 50)
        d = rng.uniform(-3.0, 3.0, 50)
        np.testing.assert_allclose(path_xy(p, s, d), path.to_cartesian(s, d)[0], atol=1e-9)


def test_real_problems_carry_both_footprints(real):
    """demos.problems gives the pred three circles along its heading and the ego three circles
    centred on its plan."""
    P, _, _, scenes, windows = real
    for p, w in zip(P, windows):
        L = scenes.arrays["pred_dims"][w, 0]
        np.testing.assert_allclose(p.pred_offsets, L / 3 * np.array([-1.0, 0.0, 1.0]))
        assert p.ego_circles.shape == (F, 3, 2)
        np.testing.assert_allclose(p.ego_circles.mean(1), p.ego_xy, atol=1e-9)
        spacing = np.linalg.norm(np.diff(p.ego_circles, axis=1), axis=-1)
        np.testing.assert_allclose(spacing, scenes.arrays["ego_dims"][w, 0] / 3, rtol=1e-9)


# -- through the rollout: the controls ---------------------------------------------------------------

def test_cost_nonlinear_matches_autograd_in_the_controls(problems):
    rng = np.random.default_rng(3)
    unit = Cost(ALL_FEATURES, np.ones(len(ALL_FEATURES)))
    for p in problems:
        for u in _controls(rng, 3):
            x = to_block(u)
            val, g, h = unit.nonlinear(x, p, hessian=True)
            for m in range(2):
                f = lambda x: nonlinear_torch(*rollout_torch(x, p)[1:], p)[:, m].sum()  # noqa: E731
                xt = _t(x).requires_grad_(True)
                _close(val[m], float(f(_t(x))))
                _close(g[m], torch.autograd.grad(f(xt), xt)[0].numpy())
                _close(h[m], torch.autograd.functional.hessian(f, _t(x)).numpy())
            assert unit.nonlinear(x, p)[2] is None
            _close(unit.nonlinear(x, p)[1], g)


def test_value_grad_and_hessian_of_the_whole_cost_match_autograd(problems):
    rng = np.random.default_rng(4)
    cost = Cost(ALL_FEATURES, WEIGHTS)
    for p in problems:
        for u in _controls(rng, 3):
            x = to_block(u)
            c, g = cost.value_and_grad(x, p)
            xt = _t(x).requires_grad_(True)
            ref = cost_torch(xt, p)
            _close(c, float(ref.detach()))
            _close(g, torch.autograd.grad(ref, xt)[0].numpy())
            assert cost(u, p) == c
            H = cost.quad_hessian(F, DT) + cost.safety(x, p, hessian=True)[2]
            _close(H, torch.autograd.functional.hessian(lambda x: cost_torch(x, p), _t(x)).numpy())
            _close(cost.feature_sums(x, p), features_torch(_t(x), p).numpy())
            sv, sg, _ = cost.safety(x, p)
            nl = features_torch(_t(x), p).numpy()[:2]
            _close(sv, float(nl @ WEIGHTS[:2]))


HABIT = tuple(k for k in ALL_FEATURES if k not in NONLINEAR)
W_HABIT = WEIGHTS[[ALL_FEATURES.index(k) for k in HABIT]]
W_NL = WEIGHTS[[ALL_FEATURES.index(k) for k in NONLINEAR]]


def test_a_cost_without_the_nonlinear_terms_or_with_only_them(close):
    rng = np.random.default_rng(5)
    quad, only = Cost(HABIT, W_HABIT), Cost(NONLINEAR, W_NL)
    inter = Cost(("interaction", "speed_gap"), [1.5, 0.5])
    for p in close[:4]:
        x = to_block(_controls(rng, 1)[0])
        ref = dict(zip(ALL_FEATURES, features_torch(_t(x), p).numpy()))
        assert not quad.w_nl.any() and len(only.w_quad) == 0
        _close(quad.value_and_grad(x, p)[0], sum(w * ref[k] for k, w in zip(HABIT, W_HABIT)))
        _close(only.value_and_grad(x, p)[0], sum(w * ref[k] for k, w in zip(NONLINEAR, W_NL)))
        _close(inter.value_and_grad(x, p)[0], 1.5 * ref["interaction"] + 0.5 * ref["speed_gap"])  # no collision
        np.testing.assert_array_equal(only.quad_hessian(F, DT), np.zeros((2 * F, 2 * F)))


# -- state costs: N futures as (s, d) ------------------------------------------------------------------

@pytest.mark.parametrize("terms", ["all", "habit", "safety"])
def test_state_costs_equal_the_control_costs(problems, terms):
    rng = np.random.default_rng(6)
    full = Cost(ALL_FEATURES, WEIGHTS)
    part = {"all": full, "habit": Cost(HABIT, W_HABIT), "safety": Cost(NONLINEAR, W_NL)}[terms]
    for p in problems:
        U = _controls(rng, 20)
        _, s, d = rollout(U, p)
        got = full.state_costs(s, d, p, terms)
        _close(got, np.array([part(u, p) for u in U]))


def test_state_costs_of_costs_lacking_a_part_are_zero_for_it(close):
    rng = np.random.default_rng(8)
    p = close[1]
    _, s, d = rollout(_controls(rng, 5), p)
    np.testing.assert_array_equal(Cost(HABIT, W_HABIT).state_costs(s, d, p, "safety"), 0.0)
    np.testing.assert_array_equal(Cost(NONLINEAR, W_NL).state_costs(s, d, p, "habit"), 0.0)


# -- the registry's affine maps against the formulas -----------------------------------------------------

def _diff_np(x, order):
    for _ in range(order):
        x = x - np.concatenate([np.zeros(x.shape[:-1] + (1,)), x[..., :-1]], -1)
    return x


FORMULAS = {  # each quadratic feature's φ_t (..., F), written from the rollout (v, s, d) and u
    "speed_gap": lambda v, d, ua, uw, p: (v - p.v_des) ** 2,
    "accel_change": lambda v, d, ua, uw, p: ua**2,
    "jerk": lambda v, d, ua, uw, p: (ua - np.concatenate([np.zeros(ua.shape[:-1] + (1,)), ua[..., :-1]], -1)) ** 2,
    "snap": lambda v, d, ua, uw, p: _diff_np(ua, 2) ** 2,
    "lateral_rate_change": lambda v, d, ua, uw, p: uw**2,
    "lateral_accel": lambda v, d, ua, uw, p: _diff_np(uw, 1) ** 2,
    "lateral_jerk": lambda v, d, ua, uw, p: _diff_np(uw, 2) ** 2,
    "lateral": lambda v, d, ua, uw, p: d**2,
}


def _formula(name, u, p):
    v, _, d = rollout(u, p)
    return FORMULAS[name](v, d, u[..., 0], u[..., 1], p)


@pytest.mark.parametrize("name", [f.name for f in QUADRATIC])
def test_each_quadratic_feature_is_its_formula(problems, name):
    rng = np.random.default_rng(9)
    feat = REGISTRY[name]
    assert feat is not None and feat.name == name
    for p in problems:
        U = _controls(rng, 10)
        X = np.concatenate([U[..., 0], U[..., 1]], -1)
        M = feat.matrix(p.n, p.dt)
        assert M.shape == (F, 2 * F)
        r = X @ M.T + feat.offset(p)
        _close(r**2, _formula(name, U, p))
        k = [f.name for f in QUADRATIC].index(name)
        np.testing.assert_array_equal(stacked_matrices(ALL_FEATURES, F, DT)[k], M)
        np.testing.assert_array_equal(offsets(ALL_FEATURES, p)[k], feat.offset(p))


def test_every_registry_feature_has_a_formula_here():
    assert NONLINEAR == ("interaction", "collision") and all(REGISTRY[k] is None for k in NONLINEAR)
    assert set(ALL_FEATURES) - set(NONLINEAR) == set(FORMULAS), "a registry feature without its formula in this test"
    M = stacked_matrices(ALL_FEATURES, F, DT)
    assert M.shape == (len(QUADRATIC), F, 2 * F) and not M.flags.writeable
    with pytest.raises(ValueError):
        M[0, 0, 0] = 1.0


# -- rollout and its inverse --------------------------------------------------------------------------

def test_rollout_is_semi_implicit_euler_and_controls_from_states_inverts_it(problems):
    rng = np.random.default_rng(10)
    Bs, Bd = rollout_matrices(F, DT)
    T = np.array([[max(t - j + 1, 0) for j in range(F)] for t in range(F)], dtype=float)
    np.testing.assert_allclose(Bs, DT * DT * T, atol=1e-15)
    np.testing.assert_allclose(Bd, DT * np.tril(np.ones((F, F))), atol=1e-15)
    for p in problems:
        U = _controls(rng, 7).reshape(7, F, 2)
        v, s, d = rollout(U, p)
        for k, u in enumerate(U):
            vt, st, dt_ = (a.numpy() for a in rollout_torch(_t(to_block(u)), p))
            np.testing.assert_allclose(np.stack([v[k], s[k], d[k]]), np.stack([vt, st, dt_]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.diff(s, prepend=p.s0, axis=-1), DT * v, rtol=1e-12, atol=1e-12)
        back = controls_from_states(p, s, d)
        np.testing.assert_allclose(back, U, rtol=1e-8, atol=1e-8)
        # and the other way: any future (s, d) is reproduced by its controls
        s2 = p.s_nom + rng.normal(0, 0.5, (3, F))
        d2 = p.d_nom + rng.normal(0, 0.5, (3, F))
        _, s3, d3 = rollout(controls_from_states(p, s2, d2), p)
        np.testing.assert_allclose(np.stack([s3, d3]), np.stack([s2, d2]), atol=1e-9)
        np.testing.assert_allclose(controls_from_states(p, p.s_nom, p.d_nom), 0.0, atol=1e-9)
        np.testing.assert_array_equal(from_block(to_block(U[0])), U[0])


def test_recorded_controls_reproduce_the_recorded_future(real):
    P, U, paths, scenes, windows = real
    H = scenes.n_hist
    assert np.isfinite(U).all()
    for p, u, path, w in zip(P, U, paths, windows):
        _, s, d = rollout(u, p)
        s_true, d_true = path.to_frenet(scenes.arrays["pred_xy"][w, H:H + F])
        np.testing.assert_allclose(s, s_true, atol=1e-9)
        np.testing.assert_allclose(d, d_true, atol=1e-9)
        # and back in x, y (inside the path the kernels' interpolation is the path's own frame)
        np.testing.assert_allclose(path_xy(p, s, d), scenes.arrays["pred_xy"][w, H:H + F], atol=1e-6)
