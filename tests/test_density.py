"""The rational density N(u*, H⁻¹) at the MPC optimum: its construction, its draws against its
own probability regions, its normalisation in x, y, the tracker covariance, the route mixture."""

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import chi2

from particlepred.geometry.refpath import ReferencePath
from particlepred.kinematics import KFConfig
from particlepred.planning.cost import to_block
from particlepred.planning.costmodel import CostModel
from particlepred.planning.density import RationalDensity, RationalMixture, candidate_routes
from particlepred.planning.fit import COLLISION_WEIGHT
from particlepred.planning.features import PlanProblem, controls_from_states, rollout, rollout_matrices
from particlepred.planning.irl import positive_part
from particlepred.planning.mpc import MPC, bounds, path_xy
from particlepred.resources import embedded_scenes

torch.set_num_threads(1)

F, DT = 5, 0.2
NAMES = ("interaction", "collision", "speed_gap", "accel_change", "jerk", "lateral_rate_change", "lateral")
# tight enough that the bounds clip few draws (as a fitted cost does on most windows); the
# collision weight as fit_irl fixes it
THETA = np.array([20.0, COLLISION_WEIGHT, 5.0, 3.0, 5.0, 10.0, 20.0])
Q50, Q90 = chi2(2).ppf([0.5, 0.9])


def _cost_model():
    return CostModel(NAMES, THETA, np.ones(len(NAMES)), n_steps=F, nominal="kf", kf=KFConfig(q=30.0, r=0.005),
                     v_des="current")


@pytest.fixture(scope="module")
def mpc():
    # enough SCP iterations for the close problems below to converge (10-20 needed)
    return MPC(_cost_model(), max_iter=100)


@pytest.fixture(scope="module")
def real(mpc):
    """(problem, path, density) for every 25th embedded window on the route the pred drove."""
    rs, scenes = embedded_scenes()
    w = np.arange(0, scenes.n_windows, 25)
    P, _ = mpc.cm.problems(scenes, rs, windows=w)
    paths = [rs.paths[int(scenes.arrays["pred_route"][k])] for k in w]
    return [(p, path, RationalDensity.at_optimum(mpc, p, mpc.optimum(p))) for p, path in zip(P, paths)]


def _close_problem(seed, R=30.0):
    """A pred on a 30 m-radius arc, 0.3 m left of it, with the ego 1.5-2.5 m (centre to centre)
    from its nominal; one circle per vehicle."""
    rng = np.random.default_rng(seed)
    a = np.linspace(0.0, 120.0 / R, 241)
    path = ReferencePath(np.column_stack([R * np.sin(a), R * (1.0 - np.cos(a))]))
    t = DT * np.arange(1, F + 1)
    s0, d0, v0 = 30.0, 0.3, 6.0
    s_nom, d_nom = s0 + v0 * t, d0 + 0.05 * t
    al = rng.uniform(-np.pi, np.pi)
    ego = path.to_cartesian(s_nom, d_nom)[0] + rng.uniform(1.5, 2.5) * np.array([np.cos(al), np.sin(al)])
    return PlanProblem(path.xy, path.s, path.heading, s0, d0, v0, s_nom, d_nom, 6.5, ego, 2.4, DT), path


@pytest.fixture(scope="module")
def close(mpc):
    out = []
    # seeds whose optimum is off the bounds (few clipped draws: the density is exact there) and
    # that the SCP solves reproducibly; most close problems press the pred onto a bound
    for seed in (1, 7, 8, 12, 19):
        p, path = _close_problem(seed)
        out.append((p, path, RationalDensity.at_optimum(mpc, p, mpc.optimum(p))))
    return out


@pytest.fixture(params=["real", "close"])
def cases(request):
    return request.getfixturevalue(request.param)


# -- construction -------------------------------------------------------------------------------

def test_at_optimum_is_the_laplace_gaussian(mpc, cases):
    for p, _, D in cases:
        r = mpc.optimum(p)  # solved again: OSQP's warm start moves it by ~1e-9
        np.testing.assert_allclose(D.x_opt, to_block(r.u), atol=1e-6)
        x = D.x_opt
        hn = mpc.cost.nonlinear(x, p, hessian=True)[2]  # interaction, collision
        H = mpc.Hq + sum(w * positive_part(h) for w, h in zip(mpc.cost.w_nl, hn))
        np.testing.assert_allclose(D.cov_x, np.linalg.inv(H), rtol=1e-8, atol=1e-12)
        _, s, d = rollout(np.stack([x[:F], x[F:]], -1), p)
        np.testing.assert_allclose(D.mean_sd, np.stack([s, d], -1), atol=1e-12)
        Bs, Bd = rollout_matrices(F, DT)
        B = np.block([[Bs, np.zeros((F, F))], [np.zeros((F, F)), Bd]])
        C = B @ D.cov_x @ B.T  # (s_1..F, d_1..F)
        for t in range(F):
            idx = [t, F + t]
            np.testing.assert_allclose(D.cov_sd[t], C[np.ix_(idx, idx)], rtol=1e-9, atol=1e-15)
            assert np.linalg.eigvalsh(D.cov_sd[t]).min() > 0
        # the interaction only narrows: the variance never exceeds the habit terms' alone
        assert np.linalg.eigvalsh(np.linalg.inv(mpc.Hq) - D.cov_x).min() >= -1e-12


def test_the_close_ego_narrows_the_density(mpc, close):
    Bs, Bd = rollout_matrices(F, DT)
    habit = np.linalg.inv(mpc.Hq)
    last = [F - 1, 2 * F - 1]
    for p, _, D in close:
        assert mpc.cost.w_int * mpc.cost.nonlinear(D.x_opt, p)[0][0] > 10.0  # the term matters
        B = np.block([[Bs, np.zeros((F, F))], [np.zeros((F, F)), Bd]])
        alone = (B @ habit @ B.T)[np.ix_(last, last)]
        assert np.linalg.det(D.cov_sd[-1]) < 0.9 * np.linalg.det(alone)


def test_the_mpc_returns_its_best_feasible_iterate():
    """On 30 close synthetic problems, the result is no worse than any iterate the SCP evaluated
    that satisfies the bounds to 1e-6 (with that tolerance in MPC.feasible it is)."""
    worse = []
    for seed in range(30):
        p, _ = _close_problem(seed)
        mpc = MPC(_cost_model())
        seen = []
        cost_grad = mpc._cost_grad

        def spy(x, p, cost_grad=cost_grad, mpc=mpc, seen=seen):
            c, g, h = cost_grad(x, p)
            if mpc.feasible(np.stack([x[:F], x[F:]], -1), p, tol=1e-6):
                seen.append(c)
            return c, g, h

        mpc._cost_grad = spy
        r = mpc.optimum(p)
        if r.cost > min(seen) * (1 + 1e-9):
            worse.append((seed, r.cost, min(seen)))
    assert not worse, worse


# -- draws against the density ------------------------------------------------------------------

def _mahalanobis(D, t, xy, path):
    """Each point's Mahalanobis distance² at step t, moved to the path frame as logpdf_xy does."""
    s, d = path.to_frenet(xy)
    r = np.stack([s, d], -1) - D.mean_sd[t]
    return np.einsum("ki,ij,kj->k", r, np.linalg.inv(D.cov_sd[t]), r), s, d


def test_sampled_particles_cover_the_densitys_50_and_90_percent_regions(cases):
    rng = np.random.default_rng(0)
    checked, report = 0, []
    for p, path, D in cases:
        sd, xy, clipped = D.sample(20000, rng)
        if clipped > 0.01:
            continue  # a share of draws held at a bound: the density is exact only without it
        for t in range(F):
            m, s, d = _mahalanobis(D, t, xy[:, t], path)
            c50, c90 = (m <= Q50).mean(), (m <= Q90).mean()
            report.append((c50, c90))
            assert abs(c50 - 0.5) < 0.02 and abs(c90 - 0.9) < 0.02, (t, c50, c90, clipped)
            # the same regions by thresholding logpdf_xy: it is the Gaussian in (s, d) times 1/|1 − κd|
            S = D.cov_sd[t]
            log_detj = -np.log(np.abs(1.0 - path.curvature_at(s) * d))
            ref = -0.5 * m - np.log(2 * np.pi) - 0.5 * np.log(np.linalg.det(S)) + log_detj
            np.testing.assert_allclose(D.logpdf_xy(t, xy[:, t], path), ref, rtol=1e-9, atol=1e-9)
        checked += 1
    report = np.array(report)
    print(f"\ncoverage over {checked} problems x {F} steps: 50 % region {report[:, 0].min():.4f}-"
          f"{report[:, 0].max():.4f}, 90 % region {report[:, 1].min():.4f}-{report[:, 1].max():.4f}")
    assert checked >= 3


def test_draws_are_the_gaussian_clipped_to_the_bounds(mpc, cases):
    for p, _, D in cases:
        n = 4000
        sd, xy, clipped = D.sample(n, np.random.default_rng(5))
        # the same draws by hand: N(x*, H⁻¹) on the generator's normals
        L = np.linalg.cholesky(D.cov_x + 1e-12 * np.eye(2 * F))
        x = D.x_opt + np.random.default_rng(5).standard_normal((n, 2 * F)) @ L.T
        lo, hi, vlo = bounds(p)
        inside = (x >= lo).all(-1) & (x <= hi).all(-1) & (DT * np.cumsum(x[:, :F], -1) >= vlo).all(-1)
        assert clipped == pytest.approx(1.0 - inside.mean(), abs=1e-12)
        _, s, d = rollout(np.stack([x[:, :F], x[:, F:]], -1), p)
        np.testing.assert_allclose(sd[inside], np.stack([s, d], -1)[inside], atol=1e-9)
        np.testing.assert_allclose(xy, path_xy(p, sd[..., 0], sd[..., 1]))
        # every draw, clipped or not, is a feasible future: its controls satisfy the bounds
        u = controls_from_states(p, sd[..., 0], sd[..., 1])
        assert all(mpc.feasible(ui, p, tol=1e-6) for ui in u)
        assert (np.diff(sd[..., 0], axis=-1, prepend=p.s0) >= -1e-9).all()  # v >= 0


def test_the_same_seed_gives_the_same_draws(real):
    _, _, D = real[0]
    a = D.sample(500, np.random.default_rng(42))
    b = D.sample(500, np.random.default_rng(42))
    c = D.sample(500, np.random.default_rng(43))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
    assert not np.array_equal(a[1], c[1])


# -- the density in x, y --------------------------------------------------------------------------

def _grid(D, p, t, obs_cov=None, n=281, width=7.0):
    mu = path_xy(p, D.mean_sd[t, 0], D.mean_sd[t, 1])
    var = np.linalg.eigvalsh(D.cov_sd[t]).max() + (0.0 if obs_cov is None else np.linalg.eigvalsh(obs_cov).max())
    g = np.linspace(-width, width, n) * np.sqrt(var)
    X, Y = np.meshgrid(mu[0] + g, mu[1] + g)
    return np.column_stack([X.ravel(), Y.ravel()]), (g[1] - g[0]) ** 2, mu


@pytest.mark.parametrize("obs", [None, 0.3])
def test_logpdf_xy_integrates_to_one_at_the_first_and_last_step(cases, obs):
    obs_cov = None if obs is None else np.array([[obs**2, 0.2 * obs**2], [0.2 * obs**2, 2 * obs**2]])
    for p, path, D in cases:
        for t in (0, F - 1):
            pts, area, _ = _grid(D, p, t, obs_cov)
            total = np.exp(D.logpdf_xy(t, pts, path, obs_cov)).sum() * area
            assert total == pytest.approx(1.0, abs=0.02), (t, total)


@pytest.mark.parametrize("d", [-3.0, 0.0, 3.0])
def test_logpdf_xy_carries_the_frames_jacobian_on_a_tight_curve(d):
    """A density placed 3 m either side of a 12 m-radius arc (|1 − κd| = 0.75 or 1.25) still
    integrates to 1 in x, y: the 1/|1 − κd| of the change of variables is in."""
    R = 12.0
    a = np.linspace(0.0, 40.0 / R, 161)
    path = ReferencePath(np.column_stack([R * np.sin(a), R * (1.0 - np.cos(a))]))
    t = DT * np.arange(1, F + 1)
    p = PlanProblem(path.xy, path.s, path.heading, 10.0, d, 3.0, 10.0 + 3.0 * t, np.full(F, d), 3.0,
                    np.zeros((F, 2)), 2.4, DT)
    cov = np.array([[0.6**2, 0.05], [0.05, 0.4**2]])
    D = RationalDensity(p, np.zeros(2 * F), np.eye(2 * F), np.stack([p.s_nom, p.d_nom], -1), np.repeat(cov[None], F, 0))
    pts, area, _ = _grid(D, p, 2, n=241, width=6.0)
    assert np.exp(D.logpdf_xy(2, pts, path)).sum() * area == pytest.approx(1.0, abs=0.01)


def test_a_tracker_covariance_widens_the_density(cases):
    for p, path, D in cases:
        for t in (0, F - 1):
            pts, area, mu = _grid(D, p, t, np.eye(2) * 0.25, n=181)
            sharp = D.logpdf_xy(t, pts, path)
            wide = D.logpdf_xy(t, pts, path, obs_cov=np.eye(2) * 0.25)
            assert wide.max() < sharp.max() - 0.5
            assert D.logpdf_xy(t, mu[None], path, np.eye(2) * 0.25)[0] < D.logpdf_xy(t, mu[None], path)[0]
            # the spread in x, y grows by the tracker's variance (0.25 m² per axis)
            w_sharp, w_wide = np.exp(sharp), np.exp(wide)
            rel = pts - mu

            def var(w):
                w = w / w.sum()
                return (((rel - (w[:, None] * rel).sum(0)) ** 2) * w[:, None]).sum()

            assert var(w_wide) == pytest.approx(var(w_sharp) + 0.5, rel=0.05)


# -- the mixture over routes -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def two_routes(mpc):
    """One embedded window on the route the pred drove and on another route through its position."""
    rs, scenes = embedded_scenes()
    H = scenes.n_hist
    for w in range(0, scenes.n_windows, 7):
        here = scenes.arrays["pred_xy"][w, H - 1]
        own = int(scenes.arrays["pred_route"][w])
        near = [k for k, path in enumerate(rs.paths) if k != own and abs(path.to_frenet(here[None])[1][0]) < 1.0
                and 5.0 < path.to_frenet(here[None])[0][0] < path.length - 30.0]
        if near:
            routes = np.array([own, near[0]])
            P, _ = mpc.cm.problems(scenes, rs, windows=np.array([w, w]), routes=routes)
            dens = [RationalDensity.at_optimum(mpc, p, mpc.optimum(p)) for p in P]
            return dens, [rs.paths[k] for k in routes], P
    pytest.fail("no window with a second route through the pred")


def test_mixture_logpdf_is_the_log_of_the_weighted_sum(two_routes):
    dens, paths, P = two_routes
    mix = RationalMixture(np.array([0.7, 0.3]), dens, paths)
    rng = np.random.default_rng(3)
    xy, which, _ = mix.sample(400, rng)
    for t in (0, F - 1):
        pts = xy[:, t] + rng.normal(0, 0.05, xy[:, t].shape)
        parts = np.stack([np.log(w) + d.logpdf_xy(t, pts, path) for w, d, path in zip(mix.weights, dens, paths)])
        np.testing.assert_allclose(mix.logpdf_xy(t, pts), logsumexp(parts, axis=0), rtol=1e-12)
        direct = np.log(0.7 * np.exp(parts[0] - np.log(0.7)) + 0.3 * np.exp(parts[1] - np.log(0.3)))
        ok = np.isfinite(direct)
        assert ok.mean() > 0.5
        np.testing.assert_allclose(mix.logpdf_xy(t, pts)[ok], direct[ok], rtol=1e-9, atol=1e-9)
        cov = np.array([[0.1, 0.0], [0.0, 0.2]])
        ref = np.logaddexp(np.log(0.7) + dens[0].logpdf_xy(t, pts, paths[0], cov),
                           np.log(0.3) + dens[1].logpdf_xy(t, pts, paths[1], cov))
        np.testing.assert_allclose(mix.logpdf_xy(t, pts, cov), ref, rtol=1e-12)
    # a route of weight 0 drops out
    only = RationalMixture(np.array([1.0, 0.0]), dens, paths)
    np.testing.assert_allclose(only.logpdf_xy(1, xy[:, 1]), dens[0].logpdf_xy(1, xy[:, 1], paths[0]), rtol=1e-12)


def test_mixture_draws_follow_the_route_weights(two_routes):
    dens, paths, P = two_routes
    mix = RationalMixture(np.array([0.7, 0.3]), dens, paths)
    xy, which, clipped = mix.sample(20000, np.random.default_rng(4))
    assert xy.shape == (20000, F, 2) and which.shape == (20000,)
    assert (which == 1).mean() == pytest.approx(0.3, abs=0.015)
    assert 0.0 <= clipped <= 1.0
    again = mix.sample(20000, np.random.default_rng(4))
    np.testing.assert_array_equal(xy, again[0])
    np.testing.assert_array_equal(which, again[1])


@pytest.mark.parametrize("seed", range(5))
def test_candidate_routes_hold_the_mass_and_sum_to_one(seed):
    probs = np.random.default_rng(seed).dirichlet(np.full(8, 0.4))
    idx, w = candidate_routes(probs)
    assert w.sum() == pytest.approx(1.0, abs=1e-12) and (w > 0).all()
    assert 1 <= len(idx) <= 3 and len(set(idx)) == len(idx)
    np.testing.assert_array_equal(idx, np.argsort(probs)[::-1][:len(idx)])
    np.testing.assert_allclose(w, probs[idx] / probs[idx].sum())
    if len(idx) < 3:
        assert probs[idx].sum() >= 0.95 - 1e-12


def test_candidate_routes_examples():
    idx, w = candidate_routes(np.array([0.05, 0.5, 0.15, 0.3]))
    np.testing.assert_array_equal(idx, [1, 3, 2])
    np.testing.assert_allclose(w, np.array([0.5, 0.3, 0.15]) / 0.95)
    idx, w = candidate_routes(np.array([0.01, 0.97, 0.02]))
    np.testing.assert_array_equal(idx, [1])
    np.testing.assert_array_equal(w, [1.0])
    idx, w = candidate_routes(np.array([0.4, 0.6]), mass=0.5, max_routes=1)
    np.testing.assert_array_equal(idx, [1])
