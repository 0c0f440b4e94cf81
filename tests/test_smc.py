"""The filter's parts: resamplers, ρ posterior, and the filter step on a real window."""

import numpy as np
import pytest

from particlepred.smc.filter import PredictionFilter
from particlepred.smc.ratio import FixedRatio, RatioPosterior
from particlepred.smc.resampling import ess, from_filterpy, multinomial, normalized, residual, systematic


@pytest.mark.parametrize("scheme", [systematic, multinomial, residual])
def test_resamplers_are_unbiased_and_seeded(scheme):
    w = np.array([0.5, 0.3, 0.15, 0.05])
    counts = np.zeros(4)
    rng = np.random.default_rng(0)
    for _ in range(4000):
        counts += np.bincount(scheme(np.log(w), rng, 4), minlength=4)
    np.testing.assert_allclose(counts / 4000, 4 * w, atol=0.05)  # filterpy's residual gives [2.75, 1.25, 0, 0]
    a = scheme(np.log(w), np.random.default_rng(7), 50)
    b = scheme(np.log(w), np.random.default_rng(7), 50)
    assert np.array_equal(a, b)


def test_weights_that_all_underflow_become_uniform():
    lw = np.full(5, -1e308) * 10  # -inf
    assert np.allclose(normalized(lw), 0.2) and ess(lw) == pytest.approx(5.0)
    lw = np.array([-2000.0, -2001.0, -5000.0])  # exp underflows, differences do not
    w = normalized(lw)
    assert w[0] == pytest.approx(1 / (1 + np.exp(-1.0))) and np.isfinite(w).all()
    assert systematic(lw, np.random.default_rng(0), 10).max() <= 1


def test_filterpy_adapter_round_trip():
    from filterpy.monte_carlo import systematic_resample

    fp = from_filterpy(systematic_resample)
    w = np.log([0.1, 0.2, 0.7])
    a = fp(w, np.random.default_rng(3))
    b = fp(w, np.random.default_rng(3))
    assert np.array_equal(a, b) and a.shape == (3,) and set(a) <= {0, 1, 2}


def test_rho_rises_when_the_pred_follows_the_optimum_and_falls_otherwise():
    up, down = RatioPosterior(), RatioPosterior()
    means_up, means_down = [], []
    for _ in range(10):
        up.update(l_opt=1.0, l_s=0.2)
        down.update(l_opt=0.2, l_s=1.0)
        means_up.append(up.mean)
        means_down.append(down.mean)
    assert np.all(np.diff(means_up) > 0) and np.all(np.diff(means_down) < 0)
    assert up.mean > 0.8 and down.mean < 0.2
    for post in (up, down):
        assert post.p.sum() == pytest.approx(1.0, abs=1e-12) and (post.p >= 0).all()
        lo, hi = post.credible_interval()
        assert lo <= post.mean <= hi
    assert up.r > 1.0 > down.r


def test_forgetting_lets_the_posterior_follow_a_change():
    sticky, forgetful = RatioPosterior(forgetting=0.0), RatioPosterior(forgetting=0.1)
    for post in (sticky, forgetful):
        for _ in range(30):
            post.update(1.0, 0.1)
        for _ in range(5):
            post.update(0.1, 1.0)
    assert forgetful.mean < sticky.mean


def test_bad_likelihoods_are_skipped_and_flagged():
    post = RatioPosterior()
    before = post.p.copy()
    assert not post.update(float("nan"), 1.0) and not post.update(0.0, 0.0) and not post.update(-1.0, 1.0)
    np.testing.assert_array_equal(post.p, before)
    assert FixedRatio(1.5).r == 1.5 and FixedRatio(1.0).mean == 0.5
    with pytest.raises(ValueError):
        FixedRatio(-1.0)


@pytest.fixture(scope="module")
def stream(ft_files, ft_routes):
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.planning.irl import CostModel
    from particlepred.resources import models_dir
    from particlepred.scenes.build import build_scenes

    scenes = build_scenes(ft_files[:1], ft_routes)
    ws = scenes.pair_windows(scenes.pair_keys()[0])[:3]
    return scenes, ws, CVAEPredictor.load(models_dir() / "cvae-ft-1s"), CostModel.load(models_dir() / "irl-ft" / "cost.json")


def _filter(stream, ft_routes, **kw):
    from particlepred.smc.filter import PredictionFilter

    _, _, pred, cm = stream
    return PredictionFilter(pred, cm, ft_routes, n_particles=200, **kw)


def test_filter_step_is_seeded_and_never_emits_nan(stream, ft_routes):
    scenes, ws, _, _ = stream
    outs = []
    for _ in range(2):
        f = _filter(stream, ft_routes, seed=11)
        outs.append([f.step(scenes, w, ego_plan=scenes.ego_xy[w, 6:]) for w in ws])
    for a, b in zip(*outs):
        np.testing.assert_array_equal(a.pred_xy, b.pred_xy)
        assert a.rho_mean == b.rho_mean and a.n_opt == b.n_opt
    last = outs[0][-1]
    assert last.pred_xy.shape == (200, 5, 2) and np.isfinite(last.pred_xy).all()
    assert last.ratio_updated and 0 < last.ess <= last.n_kept + last.n_opt
    assert last.weights.sum() == pytest.approx(1.0)
    assert last.route_probs.shape == (len(ft_routes),) and last.route_probs.sum() == pytest.approx(1.0)


def test_too_few_survivors_keeps_the_nearest_and_flags_it(stream, ft_routes):
    scenes, ws, _, _ = stream
    f = _filter(stream, ft_routes, seed=0, min_survivors=15)
    far_plan = scenes.ego_xy[ws[0], 6:] + 50.0  # no ego sample ends near this
    r = f.step(scenes, ws[0], ego_plan=far_plan)
    assert r.widened and r.n_s == 0 and r.n_kept == 15
    assert np.isfinite(r.pred_xy).all()


def test_without_a_plan_the_marginal_stands_in(stream, ft_routes):
    scenes, ws, _, _ = stream
    r = _filter(stream, ft_routes, seed=0).step(scenes, ws[0])
    assert r.n_s == 200 and not r.widened


def test_streaming_observations_match_the_scene_window(stream, ft_routes, ft_files):
    """Feeding the recorded rows as Observations gives the same step as the scene window."""
    from particlepred.adapters import Observation
    from particlepred.smc.stream import ObservationBuffer

    scenes, ws, _, _ = stream
    w = ws[0]
    H = scenes.n_hist
    buf = ObservationBuffer()
    a = scenes.arrays
    f3 = _filter(stream, ft_routes, seed=4).track(int(a["ego_id"][w]), int(a["pred_id"][w]))
    plan = a["ego_xy"][w, H:]
    for k in range(H):
        t = (a["t0"][w] - 2 * (H - 1 - k)) / 10.0
        z = [Observation(t, int(a[f"{role}_id"][w]), *a[f"{role}_xy"][w, k], *a[f"{role}_v"][w, k],
                         a[f"{role}_psi"][w, k], *a[f"{role}_dims"][w]) for role in ("ego", "pred")]
        for ob in z:
            assert buf.add(ob) is None
        assert (buf.window(int(a["ego_id"][w]), int(a["pred_id"][w])) is None) == (k < H - 1)
        r3 = f3.update(z, ego_plan=plan)  # filterpy's verb on this step's observations
        assert (r3 is None) == (k < H - 1)
    one = scenes.take(np.array([w]))
    # surrounding vehicles are not in this buffer: compare without them
    one.arrays["surr_xy"][:] = np.nan
    one.arrays["surr_dims"][:] = np.nan
    f1, f2 = _filter(stream, ft_routes, seed=4), _filter(stream, ft_routes, seed=4)
    r1 = f1.step(one, 0, ego_plan=plan)
    r2 = f2.track(int(a["ego_id"][w]), int(a["pred_id"][w]), buffer=buf).update([], ego_plan=plan)
    np.testing.assert_allclose(r1.pred_xy, r2.pred_xy, atol=1e-9)
    np.testing.assert_allclose(r1.pred_xy, r3.pred_xy, atol=1e-9)
    assert f2.predict() is r2 and f3.predict() is r3
    # an odd observation is flagged and dropped, and the next step still runs
    bad = Observation(t + 0.2, int(a["pred_id"][w]), float("nan"), 0.0, 0.0, 0.0, 0.0, 4.0, 2.0)
    assert f3.update([bad]) is None and f3.predict() is r3
    assert len(f3.flags) == 2 and "not finite" in f3.flags[0] and "no new observation" in f3.flags[1]
    nxt = [Observation(t + 0.2, int(a[f"{role}_id"][w]), *a[f"{role}_xy"][w, H], *a[f"{role}_v"][w, H],
                       a[f"{role}_psi"][w, H], *a[f"{role}_dims"][w]) for role in ("ego", "pred")]
    r4 = f3.update(nxt)  # the next good observations: the stream goes on
    assert r4 is not None and np.isfinite(r4.pred_xy).all() and r4.ratio_updated


def test_odd_observations_are_flagged_and_the_stream_carries_on():
    from particlepred.adapters import Observation
    from particlepred.smc.stream import ObservationBuffer

    buf = ObservationBuffer()
    ok = Observation(0.0, 1, 0.0, 0.0, 1.0, 0.0, 0.0, 4.0, 2.0)
    assert buf.add(ok) is None
    assert "not finite" in buf.add(Observation(0.2, 1, float("nan"), 0.0, 1.0, 0.0, 0.0, 4.0, 2.0))
    assert "not after" in buf.add(Observation(0.0, 1, 0.1, 0.0, 1.0, 0.0, 0.0, 4.0, 2.0))
    assert buf.add(Observation(0.2, 1, 0.2, 0.0, 1.0, 0.0, 0.0, 4.0, 2.0)) is None
    assert len(buf.tracks[1]) == 2
    # a gap is not interpolated across: the history restarts until it again covers one second
    for t in (1.0, 1.2, 1.4, 1.6, 1.8):
        assert buf.add(Observation(t, 1, t, 0.0, 1.0, 0.0, 0.0, 4.0, 2.0)) is None
        assert not buf.ready(1)
    assert buf.add(Observation(2.0, 1, 2.0, 0.0, 1.0, 0.0, 0.0, 4.0, 2.0)) is None and buf.ready(1)


@pytest.mark.parametrize("follow", ["rational", "learned"])
def test_filter_rho_follows_what_the_observed_pred_does(stream, ft_routes, follow):
    """Through the whole filter: each next 'observed' pred position is drawn from one component
    of the filter's own last prediction; the current mode's probability must move from its
    prior 0.5 to that side, the propensity follow more slowly, and the grid stay normalised."""
    from particlepred.experiments.streams import draw_next
    from particlepred.smc.regime import RegimePosterior

    scenes, ws, _, _ = stream
    H = scenes.n_hist
    f = _filter(stream, ft_routes, seed=5, ratio=RegimePosterior(rho0=0.5, switch_rate=0.5))
    w = ws[0]
    one = scenes.take(np.array([w]))
    rng = np.random.default_rng(1)
    for _ in range(6):
        r = f.step(one, 0, ego_plan=scenes.ego_xy[w, H:])
        nxt = scenes.take(np.array([w]))
        # shift the history by one step and put the drawn point at t0
        for key in ("pred_xy", "ego_xy"):
            nxt.arrays[key][0, : H - 1] = one.arrays[key][0, 1:H]
        nxt.arrays["pred_xy"][0, H - 1] = draw_next(f, follow, rng)
        nxt.arrays["ego_xy"][0, H - 1] = scenes.ego_xy[w, H]
        one = nxt
    r = f.step(one, 0, ego_plan=scenes.ego_xy[w, H:])
    assert np.isclose(f.ratio.p.sum(), 1.0) and r.ratio_updated
    if follow == "rational":
        assert r.p_rational_now > 0.8 and 0.5 < r.rho_mean < r.p_rational_now
    else:
        assert r.p_rational_now < 0.2 and r.p_rational_now < r.rho_mean < 0.5


def _obs(scenes, w, role, k, t, **change):
    from particlepred.adapters import Observation

    a = scenes.arrays
    ob = dict(t=t, track_id=int(a[f"{role}_id"][w]), x=a[f"{role}_xy"][w, k, 0], y=a[f"{role}_xy"][w, k, 1],
              vx=a[f"{role}_v"][w, k, 0], vy=a[f"{role}_v"][w, k, 1], heading=a[f"{role}_psi"][w, k],
              length=a[f"{role}_dims"][w, 0], width=a[f"{role}_dims"][w, 1])
    ob.update(change)
    return Observation(**ob)


def test_update_waits_for_both_vehicles_and_resets_on_a_new_pair(stream, ft_routes):
    scenes, ws, _, _ = stream
    w, H = ws[0], scenes.n_hist
    a = scenes.arrays
    f = _filter(stream, ft_routes, seed=2).track(int(a["ego_id"][w]), int(a["pred_id"][w]))
    for k in range(H):
        r = f.update([_obs(scenes, w, role, k, 0.2 * k) for role in ("ego", "pred")])
    assert r is not None
    first_mean = r.rho_mean
    # a good ego observation with a NaN pred one: no step (the histories would end at different times)
    z = [_obs(scenes, w, "ego", H, 0.2 * H), _obs(scenes, w, "pred", H, 0.2 * H, x=float("nan"))]
    assert f.update(z) is None and any("waiting for both" in m for m in f.flags)
    assert f.predict() is r
    # the pred's observation arrives: the step runs and ρ is updated from the last prediction
    r2 = f.update([_obs(scenes, w, "pred", H, 0.2 * H)])
    assert r2 is not None and r2.ratio_updated
    # a new pair starts from the prior, with no optimum or samples of the old one
    f.track(int(a["ego_id"][w]), int(a["pred_id"][w]))
    prior_mean = float(np.sum(f.ratio.rho * f.ratio.p0.sum(-1)))
    assert f._previous is None and f.last is None and f.ratio.mean == pytest.approx(prior_mean)
    assert first_mean == pytest.approx(prior_mean)


def test_a_bad_plan_is_refused_or_flagged(stream, ft_routes):
    scenes, ws, _, _ = stream
    f = _filter(stream, ft_routes, seed=0)
    with pytest.raises(ValueError, match="ego_plan"):
        f.step(scenes, ws[0], ego_plan=np.zeros((3, 2)))
    nan_plan = np.full((5, 2), np.nan)
    r = f.step(scenes, ws[0], ego_plan=nan_plan)
    assert np.isfinite(r.pred_xy).all() and r.n_s == 200 and "NaN" in f.flags[-1]
    with pytest.raises(ValueError, match="temperature"):
        _filter(stream, ft_routes, temperature=0.0)


def test_weights_are_target_over_proposal_per_component(stream, ft_routes):
    """'mixture': a learned sample carries (1 - pi)/N_s exp(-dC_safe), a rational draw pi/N_R;
    'paper': exp(-C) on every particle times the same masses; 'copies': the masses alone."""
    scenes, ws, _, _ = stream
    w, H = ws[0], scenes.n_hist
    one = scenes.take(np.array([w]))
    plan = scenes.ego_xy[w, H:]
    f = _filter(stream, ft_routes, ratio=FixedRatio(1.0))
    m = f.model
    lrn = m.learned(one, plan, f.torch_generator)
    rat = m.rational(one, lrn.plan, lrn.route, lrn.batch.route_probs[0, 0])
    xy_r, which, _ = m.draw_rational(rat, 7, np.random.default_rng(0))
    n_k = len(lrn.keep)
    for share in (0.2, 0.5, 0.8):
        lw = m.log_weights(lrn, rat, xy_r, which, share)
        c_l = m.mpc.state_costs(lrn.s, lrn.d, rat.problem, terms="safety")
        ref = min(c_l.min(), rat.safety_at_optima.min())
        np.testing.assert_allclose(lw[:n_k], -(c_l - ref) + np.log((1 - share) / n_k), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(lw[n_k:], np.log(share / 7), rtol=1e-12)
    for kind in ("paper", "copies"):
        mk = _filter(stream, ft_routes, weighting=kind).model
        lw = mk.log_weights(lrn, rat, xy_r, which, 0.5)
        c_l = mk.mpc.state_costs(lrn.s, lrn.d, rat.problem) if kind == "paper" else np.zeros(n_k)
        np.testing.assert_allclose(lw[:n_k], -c_l + np.log(0.5 / n_k), rtol=1e-10)
    # no rational component (pi = 0): the CVAE's conditional as it is
    np.testing.assert_array_equal(m.log_weights(lrn, rat, xy_r[:0], which[:0], 0.0), 0.0)
    with pytest.raises(ValueError, match="weighting"):
        _filter(stream, ft_routes, weighting="uniform")


def test_the_observation_covariance_widens_both_densities(stream, ft_routes):
    from particlepred.smc.densities import LearnedDensity

    f = _filter(stream, ft_routes, obs_sigma_m=0.0)
    lrn = LearnedDensity(np.array([[[0.1, 0.0]]]), np.array([1.0]), 0.02)
    rat = LearnedDensity(np.array([[[0.0, 0.0]]]), np.array([1.0]), 0.01)
    tight = f.model.score((rat, lrn), np.zeros(2))
    wide = f.model.score((rat, lrn), np.zeros(2), obs_cov=0.05**2 * np.eye(2))
    s2 = 0.02**2 + 0.05**2
    assert wide[1] == pytest.approx(-0.5 * 0.01 / s2 - np.log(2 * np.pi * s2), rel=1e-12)
    assert tight[1] == pytest.approx(-0.5 * 0.01 / 0.02**2 - np.log(2 * np.pi * 0.02**2), rel=1e-12)
    assert wide[1] > tight[1] and wide[0] < tight[0]  # the far one gains, the centred one loses its peak


def test_regime_evidence_moves_the_mode_geometrically_and_the_propensity_slowly():
    from particlepred.smc.regime import RegimePosterior

    post = RegimePosterior(rho0=0.5, switch_rate=0.05)
    logits = []
    for _ in range(6):
        post.predict()
        assert post.update(np.log(3.0), 0.0)  # each observation 3x likelier under R
        p = post.p_rational_now
        logits.append(np.log(p / (1 - p)))
    # for a fixed rho the two-state filter adds log 3 per step; mixing over rho and the switch
    # pull it back a little (the switch bounds how sure the mode can get): the logit still grows
    # by most of log 3 per step at first, geometrically in the odds, not as 1/k
    steps = np.diff(logits)
    assert (steps[:3] > 0.6 * np.log(3.0)).all() and logits[-1] > 4.0
    assert 0.5 < post.mean < post.p_rational_now  # the propensity lags behind the mode
    assert np.isclose(post.p.sum(), 1.0)
    # a non-finite likelihood is skipped and flagged
    before = post.p.copy()
    assert not post.update(float("nan"), 0.0) and np.isnan(post.log_evidence)
    np.testing.assert_array_equal(post.p, before)
    # the predicted mode never falls below the redraw probability times the propensity's floor
    for _ in range(30):
        post.predict()
        post.update(0.0, np.log(50.0))
    assert post.p_rational_next >= post.eps * post.rho[0] * 0.99
    with pytest.raises(ValueError):
        RegimePosterior(switch_rate=0.0)
    with pytest.raises(ValueError):
        RegimePosterior(rho0=1.0)


def test_regime_grid_holds_its_prior_mean_even_where_an_end_cell_holds_the_mass():
    """Each cell's rho is the Beta's mean within it: the grid's prior mean is rho0 (cell centres
    gave 0.0064 for the fitted 0.002 with a + b = 20, whose first cell holds 95 % of the mass)."""
    import pickle

    from particlepred.smc.regime import RegimePosterior

    for rho0, conc in ((0.002, 20.0), (0.02, 0.5), (0.98, 0.5), (0.3, 5.0), (0.5, 2.0)):
        post = RegimePosterior(rho0=rho0, switch_rate=0.5, concentration=conc)
        assert post.mean == pytest.approx(rho0, rel=1e-9)
        assert post.p_rational_now == pytest.approx(rho0, rel=1e-9)  # the first mode is drawn from it
        lo, hi = post.edges[:-1], post.edges[1:]
        assert ((post.rho >= lo) & (post.rho <= hi)).all() and np.allclose(np.diff(post.edges), 1 / len(post.rho))
    post = RegimePosterior(rho0=0.002, switch_rate=0.5, concentration=20.0)
    assert post.rho[0] < 0.1 * post.edges[1]  # far below the first cell's centre
    # before any observation the interval is the Beta's own (each cell's mass spread as the
    # prior spreads it); with all the mass in the first cell it stays inside that cell
    from scipy.special import betainc, betaincinv

    a, b = 0.002 * 20.0, 0.998 * 20.0
    assert post.credible_interval() == pytest.approx((betaincinv(a, b, 0.05), betaincinv(a, b, 0.95)), rel=1e-6)
    post.p = np.zeros_like(post.p)
    post.p[0] = 0.5
    lo, hi = post.credible_interval()
    c1 = betainc(a, b, post.edges[1])
    assert (lo, hi) == pytest.approx((betaincinv(a, b, 0.05 * c1), betaincinv(a, b, 0.95 * c1)), rel=1e-6)
    assert 0 <= lo < post.rho[0] < hi <= post.edges[1]
    # a posterior pickled before the cells kept their edges and prior (equal cells, centres as rho)
    old = pickle.loads(pickle.dumps(post))
    del old.__dict__["_edges"], old.__dict__["_prior_cdf"]
    np.testing.assert_allclose(old.edges, post.edges)
    assert old.credible_interval() == pytest.approx((0.05 * post.edges[1], 0.95 * post.edges[1]))
    # a uniform prior's cells are their centres
    flat = RegimePosterior(rho0=0.5, switch_rate=0.5, concentration=2.0, n_grid=10)
    np.testing.assert_allclose(flat.rho, (np.arange(10) + 0.5) / 10, atol=1e-12)
    # after evidence for the rational mode (the shipped 1 s and 3 s priors): the interval's ends
    # are the posterior's quantiles with each cell's mass spread as the prior spreads it
    for rho0, conc in ((0.002, 0.5), (0.005, 0.5)):
        post = RegimePosterior(rho0=rho0, switch_rate=0.05, concentration=conc)
        for _ in range(12):
            post.predict()
            post.update(np.log(20.0), 0.0)
        a, b = rho0 * conc, (1 - rho0) * conc
        p = post.marginal / post.marginal.sum()
        cells = np.concatenate([[0.0], np.cumsum(p)])
        lo, hi = post.credible_interval()
        assert post.mean > 0.3 and 0 <= lo < post.mean < hi <= 1
        for x, q in ((lo, 0.05), (hi, 0.95)):
            k = int(np.searchsorted(post.edges, x, side="right")) - 1
            within = (betainc(a, b, x) - betainc(a, b, post.edges[k])) / (betainc(a, b, post.edges[k + 1]) - betainc(a, b, post.edges[k]))
            assert cells[k] + p[k] * within == pytest.approx(q, abs=1e-9)
    # a cell the prior gives under 1e-12 of its mass spreads its posterior mass uniformly
    post = RegimePosterior(rho0=1e-6, switch_rate=0.5, concentration=20.0)
    far = int(np.argmax(np.diff(betainc(1e-6 * 20.0, (1 - 1e-6) * 20.0, post.edges)) <= 1e-12))
    assert far > 0
    post.p = np.zeros_like(post.p)
    post.p[far] = 0.5
    assert post.credible_interval() == pytest.approx(tuple(post.edges[far] + np.array([0.05, 0.95]) / len(post.rho)))


def test_fit_regime_recovers_the_switching_rate_and_the_propensity():
    """Streams simulated from the regime model itself: a driver with propensity rho redraws its
    mode with probability eps per step; each observation's log-likelihood ratio is +-2 (noisy)
    by the true mode. The grid fit must land next to the truth."""
    from particlepred.smc.regime import fit_regime

    rng = np.random.default_rng(0)
    lam_true, rho_true, dt = 1.0, 0.3, 0.2
    eps = 1 - np.exp(-lam_true * dt)
    streams = []
    for _ in range(150):
        m = rng.random() < rho_true
        seq = []
        for _ in range(40):
            if rng.random() < eps:
                m = rng.random() < rho_true
            llr = (2.0 if m else -2.0) + rng.normal(0, 1.0)
            seq.append((llr, 0.0))
        streams.append(np.array(seq))
    rho0, lam, conc, table = fit_regime(streams, rho0_grid=np.array([0.1, 0.3, 0.5, 0.7]),
                                        rate_grid=np.array([0.2, 1.0, 5.0]), concentrations=(20.0,))
    assert lam == 1.0 and rho0 == 0.3 and conc == 20.0
    assert table[(0.3, 1.0, 20.0)] > table[(0.7, 1.0, 20.0)] and table[(0.3, 1.0, 20.0)] > table[(0.3, 5.0, 20.0)]


@pytest.mark.parametrize("true_conc", [0.5, 20.0])
def test_fit_regime_tells_a_split_population_from_a_homogeneous_one(true_conc):
    """Drivers whose propensity is drawn from Beta with mean 0.3 and a + b = 0.5 (each driver
    mostly one kind: U-shaped) or a + b = 20 (all alike): the fitted concentration is the true one."""
    from particlepred.smc.regime import fit_regime

    rng = np.random.default_rng(1)
    eps = 1 - np.exp(-1.0 * 0.2)
    streams = []
    for _ in range(150):
        rho = rng.beta(0.3 * true_conc, 0.7 * true_conc)
        m = rng.random() < rho
        seq = []
        for _ in range(40):
            if rng.random() < eps:
                m = rng.random() < rho
            seq.append(((2.0 if m else -2.0) + rng.normal(0, 1.0), 0.0))
        streams.append(np.array(seq))
    _, _, conc, _ = fit_regime(streams, rho0_grid=np.array([0.3]), rate_grid=np.array([1.0]),
                               concentrations=(0.5, 20.0))
    assert conc == true_conc


@pytest.mark.parametrize("r", [0.25, 1.0, 4.0])
def test_the_rational_share_is_the_mode_probability_where_safety_is_negligible(stream, ft_routes, r):
    """Where the safety terms' spread over the candidates is below 0.1 nat, the resampled set's
    rational share equals pi = r / (1 + r) within 0.05 (a recorded window, the ego far away)."""
    scenes, ws, pred, cm = stream
    w = ws[0]
    f = PredictionFilter(pred, cm, ft_routes, n_particles=1000, ratio=FixedRatio(r), seed=3)
    res = f.step(scenes, w, ego_plan=scenes.ego_xy[w, 6:])
    m = f.model
    lrn = m.learned(scenes.take(np.array([w])), scenes.ego_xy[w, 6:], f.torch_generator)
    rat = m.rational(scenes.take(np.array([w])), lrn.plan, lrn.route, lrn.batch.route_probs[0, 0])
    c = np.concatenate([m.mpc.state_costs(lrn.s, lrn.d, rat.problem, terms="safety"), rat.safety_at_optima])
    assert c.max() - c.min() < 0.1  # the premise: the interaction is negligible here
    assert res.rational_share == pytest.approx(r / (1 + r), abs=0.05)


def test_a_non_finite_history_is_refused_before_any_state_changes(stream, ft_routes):
    scenes, ws, _, _ = stream
    f = _filter(stream, ft_routes, seed=0)
    f.step(scenes, ws[0], ego_plan=scenes.ego_xy[ws[0], 6:])
    before_p, before_prev = f.ratio.p.copy(), f._previous
    bad = scenes.take(np.array([ws[1]]))
    bad.arrays["pred_xy"][0, 4] = np.nan
    with pytest.raises(ValueError, match="non-finite pred_xy"):
        f.step(bad, 0, ego_plan=scenes.ego_xy[ws[1], 6:])
    np.testing.assert_array_equal(f.ratio.p, before_p)
    assert f._previous is before_prev
    r = f.step(scenes, ws[1], ego_plan=scenes.ego_xy[ws[1], 6:])  # the stream goes on
    assert r.ratio_updated and np.isfinite(r.pred_xy).all()
    with pytest.raises(ValueError, match="min_survivors"):
        _filter(stream, ft_routes, min_survivors=0)


def test_a_reused_filter_gives_what_a_fresh_one_gives(stream, ft_routes):
    """The experiments step one filter at many (r, scene): the MPC's solver must not carry one
    problem's solution into the next, so the order of problems does not change any output."""
    scenes, ws, _, _ = stream
    shared = _filter(stream, ft_routes, seed=2, ratio=FixedRatio(1.0))
    for w in ws[::-1]:  # a different problem first
        shared.step(scenes, w, ego_plan=scenes.ego_xy[w, 6:])
    shared.reset()
    shared.reseed(2)
    a = shared.step(scenes, ws[0], ego_plan=scenes.ego_xy[ws[0], 6:])
    b = _filter(stream, ft_routes, seed=2, ratio=FixedRatio(1.0)).step(scenes, ws[0], ego_plan=scenes.ego_xy[ws[0], 6:])
    np.testing.assert_array_equal(a.pred_xy, b.pred_xy)


def test_a_zero_weight_kernel_next_to_the_observation_does_not_give_nan():
    from particlepred.smc.densities import LearnedDensity

    d = LearnedDensity(np.array([[[0.0, 0.0]], [[0.1, 0.0]]]), np.array([0.0, 1.0]), 0.002)
    alone = LearnedDensity(np.array([[[0.1, 0.0]]]), np.array([1.0]), 0.002)
    v = d.logpdf_xy(0, np.zeros((1, 2)))
    assert np.isfinite(v).all() and v[0] == pytest.approx(alone.logpdf_xy(0, np.zeros((1, 2)))[0], rel=1e-12)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_filter_saved_mid_stream_continues_bit_identically(ft_files, ft_routes, how):
    """Pickle (or deep-copy) a filter after two steps of a stream: the copy and the original
    give bitwise the same next steps (generators, regime posterior, warm starts and the OSQP
    solvers, rebuilt on unpickle, all carried)."""
    import copy
    import pickle

    from particlepred.scenes.build import build_scenes

    scenes = build_scenes(ft_files[:1], ft_routes)
    ws = scenes.pair_windows(scenes.pair_keys()[0])[:5]
    H = scenes.n_hist
    f = PredictionFilter.from_pretrained(n_particles=200, seed=4)
    for w in ws[:2]:
        f.step(scenes, w, ego_plan=scenes.ego_xy[w, H:])
    g = pickle.loads(pickle.dumps(f)) if how == "pickle" else copy.deepcopy(f)
    for w in ws[2:]:
        a = f.step(scenes, w, ego_plan=scenes.ego_xy[w, H:])
        b = g.step(scenes, w, ego_plan=scenes.ego_xy[w, H:])
        np.testing.assert_array_equal(a.pred_xy, b.pred_xy)
        assert a.rho_mean == b.rho_mean and a.log_evidence == b.log_evidence


def test_from_pretrained_loads_the_shipped_defaults_and_refuses_a_mismatch(tmp_path):
    import particlepred as pp
    from particlepred.errors import DataError
    from particlepred.resources import models_dir

    f = pp.PredictionFilter.from_pretrained(horizon=3.0, n_particles=50)
    assert f.predictor.n_future == 15 and f.predictor.noise_prior is not None and f.predictor.calibration is not None
    with pytest.raises(DataError, match="not both 1 s"):
        pp.PredictionFilter.from_pretrained(horizon=1.0, cost=models_dir() / "irl-ft-3s" / "cost.json")
    with pytest.raises(ValueError, match="horizon"):
        pp.PredictionFilter.from_pretrained(horizon=2.0)


def test_a_tracker_stream_pickled_mid_way_continues_bit_identically(ft_files, ft_routes):
    """The same through ``update(z)``: the buffer's histories travel with the checkpoint."""
    import pickle

    from particlepred.adapters import Observation
    from particlepred.scenes.build import build_scenes

    scenes = build_scenes(ft_files[:1], ft_routes)
    key = scenes.pair_keys()[0]
    ws = scenes.pair_windows(key)
    H = scenes.n_hist
    a = scenes.arrays

    def z(k):  # the recorded ego and pred at step k of the pair's windows (its first history, then on)
        w, i = (ws[0], k) if k < H else (ws[k - H + 1], H - 1)
        return [Observation(t=0.2 * k, track_id=int(key[j + 1]), x=float(a[f"{r}_xy"][w, i, 0]), y=float(a[f"{r}_xy"][w, i, 1]),
                            vx=float(a[f"{r}_v"][w, i, 0]), vy=float(a[f"{r}_v"][w, i, 1]), heading=float(a[f"{r}_psi"][w, i]),
                            length=float(a[f"{r}_dims"][w, 0]), width=float(a[f"{r}_dims"][w, 1]), covariance=np.eye(2) * 1e-4)
                for j, r in enumerate(("ego", "pred"))]

    f = PredictionFilter.from_pretrained(n_particles=200, seed=1).track(int(key[1]), int(key[2]))
    n = min(len(ws) + H - 1, H + 4)
    for k in range(H + 1):
        f.update(z(k))
    g = pickle.loads(pickle.dumps(f))
    for k in range(H + 1, n):
        ra, rb = f.update(z(k)), g.update(z(k))
        assert ra is not None and rb is not None
        np.testing.assert_array_equal(ra.pred_xy, rb.pred_xy)
        assert ra.rho_mean == rb.rho_mean


def _recorded_stream(ego, pred, period_ms, jitter_ms=0.0, seed=0):
    """The embedded recording 033's rows as Observations every ``period_ms`` (a multiple of its
    100 ms, or 33 for a 30 Hz feed interpolated from it), with timestamps jittered by up to
    ``jitter_ms``; each time step's list holds every vehicle seen then."""
    import csv

    from particlepred.adapters import Observation
    from particlepred.resources import data_dir

    path = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
    tracks = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            tracks.setdefault(int(r["track_id"]), []).append(r)
    keep = {k: v for k, v in tracks.items() if k in (ego, pred)}
    t0 = max(int(v[0]["timestamp_ms"]) for v in keep.values())
    t0 += (-t0) % 200  # start both on the 5 Hz grid
    t1 = min(int(v[-1]["timestamp_ms"]) for v in keep.values())
    rng = np.random.default_rng(seed)
    out = []
    for t_ms in np.arange(t0, t1 + 1, period_ms):
        z = []
        for tid, rows in keep.items():
            ts = np.array([int(r["timestamp_ms"]) for r in rows])
            f = {k: np.interp(t_ms, ts, [float(r[k]) for r in rows]) for k in ("x", "y", "vx", "vy", "psi_rad")}
            t = t_ms / 1000.0 + (rng.uniform(-jitter_ms, jitter_ms) / 1000.0 if jitter_ms else 0.0)
            z.append(Observation(t=t, track_id=tid, x=f["x"], y=f["y"], vx=f["vx"], vy=f["vy"], heading=f["psi_rad"],
                                 length=float(rows[0]["length"]), width=float(rows[0]["width"])))
        out.append((t_ms, z))
    return out


def test_a_10_hz_stream_predicts_as_the_5_hz_one_and_jitter_or_30_hz_keep_rho_learning():
    """The buffer puts any rate on the model's grid: at the common times a 10 Hz feed gives the
    5 Hz feed's predictions (mean within 5 cm, rho within 0.02); with timestamps jittered by
    +-10 ms, and at 30 Hz, the filter still steps every 0.2 s and keeps updating rho."""
    ego, pred = 60, 63  # the demo's pair
    runs = {}
    for name, period, jitter in (("5hz", 200, 0.0), ("10hz", 100, 0.0), ("jitter", 200, 10.0), ("30hz", 33, 0.0)):
        f = PredictionFilter.from_pretrained(n_particles=200, seed=3).track(ego, pred)
        res = {}
        for t_ms, z in _recorded_stream(ego, pred, period, jitter):
            r = f.update(z)
            if r is not None:
                res[t_ms] = r
        runs[name] = res
    common = sorted(set(runs["5hz"]) & set(runs["10hz"]))
    assert len(common) >= 10 and len(common) == len(runs["5hz"])
    for t in common:
        a, b = runs["5hz"][t], runs["10hz"][t]
        assert np.hypot(*(a.pred_xy.mean(0) - b.pred_xy.mean(0)).T).max() < 0.05 and abs(a.rho_mean - b.rho_mean) < 0.02
    for name in ("jitter", "30hz"):
        steps = runs[name]
        assert len(steps) >= 0.9 * len(runs["5hz"]), name
        gaps = np.diff(sorted(steps)) / 1000.0
        assert np.all(np.abs(gaps - 0.2) < 0.05), (name, gaps)
        assert np.mean([r.ratio_updated for r in list(steps.values())[1:]]) > 0.9, name


def test_string_track_ids_stream_as_integer_ones_do():
    import dataclasses

    ego, pred = 60, 63
    stream = _recorded_stream(ego, pred, 200)[:9]
    f = PredictionFilter.from_pretrained(n_particles=100, seed=2).track(ego, pred)
    g = PredictionFilter.from_pretrained(n_particles=100, seed=2).track(f"car-{ego}", f"car-{pred}")
    n = 0
    for _, z in stream:
        a = f.update(z)
        b = g.update([dataclasses.replace(o, track_id=f"car-{o.track_id}") for o in z])
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a.pred_xy, b.pred_xy)
            n += 1
    assert n >= 3
    with pytest.raises(TypeError):
        g.track(["not", "hashable"], pred)


def test_predict_forecasts_from_the_newest_time_and_takes_the_plan():
    """filterpy's order: update(z) then predict(plan). Between model steps (a 10 Hz feed) the
    set is forecast from the newest observed time, not from the last 0.2 s grid point; a plan
    given to predict() conditions the set at the step's own time; rho moves only in update()."""
    ego, pred = 60, 63
    stream = _recorded_stream(ego, pred, 100)[:30]
    f = PredictionFilter.from_pretrained(n_particles=200, seed=5).track(ego, pred)
    seen = []
    for t_ms, z in stream:
        r = f.update(z)
        p = f.predict()
        if p is None:
            continue
        assert p.t == pytest.approx(t_ms / 1000.0) and np.isfinite(p.pred_xy).all()
        seen.append((r is not None, p.rho_mean))
    assert sum(s for s, _ in seen) >= 5 and sum(not s for s, _ in seen) >= 5
    # between steps the forecast does not move rho
    assert all(b == a for (sa, a), (sb, b) in zip(seen, seen[1:]) if not sb)
    # a plan: the ego holding its velocity from its newest observation
    last_ego = f.buffer.tracks[ego][-1]
    plan = np.array([last_ego.x, last_ego.y]) + np.outer(0.2 * np.arange(1, 6), [last_ego.vx, last_ego.vy])
    before, between = f.last, f.buffer.last_time(ego) > f._stepped + 1e-9
    with pytest.raises(ValueError, match="ego_plan"):
        f.predict(np.zeros((2, 2)))
    assert f.last is before  # a refused plan changes nothing
    q = f.predict(plan)
    assert q is not before and np.isfinite(q.pred_xy).all() and q.rho_mean == before.rho_mean
    assert (f.last is before) == between  # between model steps a forecast is returned only


def test_jittered_observations_are_interpolated_not_snapped():
    """A vehicle at 10 m/s observed at 30 Hz with +-10 ms jitter: its grid positions are
    interpolated exactly (linear motion), not taken from the nearest observation."""
    from particlepred.adapters import Observation
    from particlepred.smc.stream import ObservationBuffer

    rng = np.random.default_rng(0)
    buf = ObservationBuffer()
    for k in range(60):
        t = k / 30 + rng.uniform(-0.01, 0.01)
        for tid, y in ((1, 0.0), (2, 5.0)):
            buf.add(Observation(t=t, track_id=tid, x=10.0 * t, y=y, vx=10.0, vy=0.0, heading=0.0, length=4.5, width=1.8))
    T = 1.5
    w = buf.window(1, 2, t=T)
    np.testing.assert_allclose(w.arrays["ego_xy"][0, :, 0], 10.0 * buf.grid(T), atol=1e-9)
    np.testing.assert_allclose(buf.window(1, 2, t=1.734).arrays["pred_xy"][0, -1], [17.34, 5.0], atol=1e-9)


@pytest.mark.parametrize("period_ms, n_min", [(17, 8), (400, 4)])
def test_model_steps_stay_on_a_0_2_s_grid_and_score_every_step_at_any_rate(period_ms, n_min):
    """60 Hz and 2.5 Hz feeds: the model steps are exactly 0.2 s apart (a slow feed brings two
    per update) and every step after the first updates rho."""
    ego, pred = 60, 63
    f = PredictionFilter.from_pretrained(n_particles=100, seed=1).track(ego, pred)
    times, updated = [], []
    for _, z in _recorded_stream(ego, pred, period_ms)[: int(4000 / period_ms)]:
        before = f._stepped
        r = f.update(z)
        if r is not None:
            steps = int(round((r.t - before) / 0.2)) if before is not None else 1
            times.append(r.t)
            updated.append((before is None) or r.ratio_updated)
            assert steps >= 1
    assert len(times) >= n_min and all(updated)
    gaps = np.diff(times)
    np.testing.assert_allclose(gaps / 0.2, np.round(gaps / 0.2), atol=1e-9)
    assert (np.round(gaps / 0.2) == (2 if period_ms == 400 else 1)).all()


def test_forecasts_between_steps_leave_the_stream_s_results_unchanged():
    """Calling predict() after every 10 Hz update (fresh forecasts between model steps) must not
    change what the model steps themselves give."""
    ego, pred = 60, 63
    stream = _recorded_stream(ego, pred, 100)[:40]
    f = PredictionFilter.from_pretrained(n_particles=100, seed=7).track(ego, pred)
    g = PredictionFilter.from_pretrained(n_particles=100, seed=7).track(ego, pred)
    for _, z in stream:
        a, b = f.update(z), g.update(z)
        g.predict()
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a.pred_xy, b.pred_xy)
            assert a.rho_mean == b.rho_mean


def test_one_far_future_timestamp_does_not_wipe_the_buffer():
    from particlepred.adapters import Observation
    from particlepred.smc.stream import ObservationBuffer

    buf = ObservationBuffer()
    for k in range(6):
        buf.add(Observation(t=0.2 * k, track_id=1, x=float(k), y=0.0, vx=5.0, vy=0.0, heading=0.0, length=4.5, width=1.8))
    problem = buf.add(Observation(t=1e6, track_id=9, x=0.0, y=0.0, vx=0.0, vy=0.0, heading=0.0, length=4.5, width=1.8))
    assert problem is not None and "ahead of the stream" in problem and buf.ready(1)
    # a stream that really moved on confirms the jump
    buf.add(Observation(t=1e6 + 0.2, track_id=9, x=0.0, y=0.0, vx=0.0, vy=0.0, heading=0.0, length=4.5, width=1.8))
    assert 1 not in buf.tracks


def test_predict_after_a_scene_step_returns_that_step(stream, ft_routes):
    scenes, ws, _, _ = stream
    f = _filter(stream, ft_routes, seed=0).track(int(scenes.ego_id[ws[0]]), int(scenes.pred_id[ws[0]]))
    r = f.step(scenes, ws[0], ego_plan=scenes.ego_xy[ws[0], 6:])
    assert f.predict() is r
