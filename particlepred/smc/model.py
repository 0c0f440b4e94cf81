"""The pair model of the prediction filter: proposals, log-weights and predictive densities.

The filter (:mod:`~particlepred.smc.filter`) is the algorithm: it asks this model for learned
and rational particles, weights them, resamples and scores the next observation. Everything
about *what* the particles are lives here.

**The target and its weights.** Let π be the rational share the regime posterior asks for (the
predicted mode probability). The particle set is to represent

    p*(ξ) ∝ (1 − π) · p_L(ξ) · exp(−ΔC_safe(ξ)) + π · p_R(ξ),

p_L the CVAE's joint futures conditioned on the ego's plan, p_R the rational density
(:mod:`~particlepred.planning.density`), C_safe the IRL cost's interaction and collision terms,
ΔC_safe = C_safe − min over the candidates. The proposal draws N_s learned samples (those of
the N CVAE draws that satisfy the plan, or the ``min_survivors`` nearest) and
N_R = max(round(π·N), 1) rational ones. A particle's weight is its component's mass over its
count, times target over proposal within the component: (1 − π)/N_s · exp(−ΔC_safe) for a
learned sample, π/N_R for a rational draw (p_R
already contains the interaction: counting it again would be double). With N_R = r·N_s,
r = π/(1 − π), the masses are equal and these are the paper's N_opt = r·N_s copies. So

- where the safety terms are negligible (their spread over the candidates below ~0.1 nat), the
  resampled set's rational share is π;
- where learned samples come close to the plan, their mass moves to the rational draws,
  whatever π is (as long as π > 0: at π = 0 there is no rational component to move to, and the
  set is the CVAE's conditional, the paper's pure-learning point);
- the habit terms (speed gap, accelerations, lateral offset) never weigh learned samples: they
  are what the CVAE models already, and weighting by them again pulls its samples toward the
  population's habits.

Other weightings are named options: ``"paper"`` (exp(−C) on every particle, the full cost),
``"tempered"`` (exp(−π·C_safe) on learned samples) and ``"copies"`` (no cost weights: what the
rational draws do alone). Every option carries the component masses.

**The two predictive densities** the regime posterior scores each new observation with are the
output's own components: the rational density (mixed over routes) and a Gaussian kernel density
of the kept learned samples with the weights they carry (:mod:`~particlepred.smc.densities`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from particlepred.errors import DataError
from particlepred.planning.density import RationalDensity, RationalMixture, candidate_routes
from particlepred.planning.mpc import MPC
from particlepred.smc.densities import LearnedDensity, NullDensity

WEIGHTINGS = ("mixture", "paper", "tempered", "copies")
RATIONALS = ("irl", "null")
SAFETY_CUTOFF_M = 20.0  # footprints farther apart add < exp(-20) per circle pair to the safety cost


def check_plan(ego_plan, n_future):
    """An ego plan as (n_future, 2) floats and whether it was replaced: ``(plan, False)``, or
    ``(None, True)`` for a non-finite plan (the filter flags it and the ego's marginal stands
    in), or ``(None, False)`` for no plan. A wrong shape raises ValueError, before anything is drawn.

    Examples
    --------
    >>> check_plan([[0.0, 0.0]] * 5, 5)[0].shape
    (5, 2)
    >>> check_plan([[0.0, float("nan")]] * 5, 5)
    (None, True)
    """
    if ego_plan is None:
        return None, False
    plan = np.asarray(ego_plan, dtype=np.float64)
    if plan.shape != (n_future, 2):
        raise ValueError(f"ego_plan must have shape ({n_future}, 2), got {plan.shape}")
    return (plan, False) if np.isfinite(plan).all() else (None, True)


def _shifted(u):
    """A previous optimum shifted by one step, its last control repeated (the MPC drops it for
    zero controls when it is infeasible from the new state)."""
    return None if u is None else np.concatenate([u[1:], u[-1:]], 0)


def _surely_apart(xy, p, cutoff):
    """Whether every position (N, F, 2) is more than ``cutoff`` (m) beyond touching the ego's
    plan at its step, counting both footprints' reach as the safety kernel does
    (:func:`~particlepred.planning._kernels.interaction_values`)."""
    ego = np.asarray(p.ego_circles, dtype=np.float64)  # (F, J, 2)
    centre = ego.mean(1)
    reach_e = np.hypot(*(ego - centre[:, None]).transpose(2, 0, 1)).max(1)  # (F,)
    gap = np.hypot(*(xy - centre[None]).transpose(2, 0, 1)) - np.abs(p.pred_offsets).max() - reach_e - p.r_sum
    return bool(np.isfinite(gap).all() and gap.min() > cutoff)


def check_artifacts(predictor, cost_model, routeset):
    """Refuse artifacts that do not belong together, with one line naming both (a
    :class:`~particlepred.errors.DataError`): the model, the cost and the route set of one
    scenario, one time step and one horizon. The SR route set under the FT model would
    otherwise run, 18x less accurate at 0.2 s, with an MPC fallback every few steps.

    Artifacts that do not record their scenario (made by hand, or older) are let through on
    that count.
    """
    where = {"the route set": getattr(routeset, "scenario", None),
             "the CVAE": getattr(predictor, "meta", {}).get("scenario"),
             "the cost": getattr(cost_model, "meta", {}).get("scenario")}
    known = {k: v for k, v in where.items() if v}
    if len(set(known.values())) > 1:
        raise DataError("artifacts of different scenarios: " + ", ".join(f"{k} is for {v!r}" for k, v in known.items()))
    if cost_model.n_steps != predictor.n_future:
        raise DataError(f"the cost plans {cost_model.n_steps} steps, the CVAE predicts {predictor.n_future}")
    kf_dt = {float(k.dt) for k in getattr(predictor, "kf", ())}
    if kf_dt and any(abs(d - float(cost_model.dt)) > 1e-9 for d in kf_dt):
        raise DataError(f"time steps differ: the CVAE's prior steps {sorted(kf_dt)} s, the cost {cost_model.dt} s")


@dataclass
class Learned:
    """The CVAE's proposal at one step, conditioned on the plan."""

    batch: object
    pred_xy: np.ndarray  # (N, F, 2) all samples
    keep: np.ndarray  # indices of the kept samples
    n_s: int  # samples that satisfied the plan
    plan: np.ndarray  # (F, 2) the plan (or the ego's predicted mean)
    s: np.ndarray  # (K, F) kept samples' absolute arc length on the frame route
    d: np.ndarray  # (K, F)
    route: int
    widened: bool


@dataclass
class Rational:
    """The rational hypothesis at one step: the optimum on the frame route and the density."""

    opt: object  # MPCResult on the frame route (None for the null)
    problem: object  # PlanProblem on the frame route
    density: object  # RationalMixture, or NullDensity for the null hypothesis
    path: object  # the frame route's ReferencePath
    safety_at_optima: np.ndarray = None  # C_safe of each route's optimum (the null: of its mean)
    warm: dict = None  # route -> the optimum's controls, to warm-start the next step


class PairModel:
    """Proposals, weights and densities for one (ego, pred) pair.

    Parameters
    ----------
    predictor : CVAEPredictor
    cost_model : CostModel
        Same horizon as the predictor.
    routeset : RouteSet
    n_particles : int
        N, the CVAE draws per step (and the resampled set's size).
    keep_tol_m, min_survivors : float, int
        Plan conditioning: ego end points within ``keep_tol_m`` of the plan's survive; fewer
        than ``min_survivors`` widens to the nearest ones (flagged by the filter).
    weighting : {"mixture", "paper", "tempered", "copies"}
    temperature : float
        T dividing every cost in the weights.
    rational : {"irl", "null"}
        The rational hypothesis: the IRL/MPC Laplace density, or a KF-CA Gaussian of
        calibrated spread in the same role (the null it has to beat).
    null_sigma_m : array (F,), optional
        The null's spread per step (required with ``rational="null"``).
    bandwidth_m : float
        The learned density's kernel width.
    obs_floor_m : float
        Observation noise added to every observation's own covariance when scoring it.
    rational_scale : array (F, 2), optional
        Variance multipliers of the rational density's (s, d) spread per step, calibrated on
        validation (:func:`~particlepred.planning.density.fit_scale`); None keeps the Laplace
        spread as it is.
    """

    def __init__(self, predictor, cost_model, routeset, n_particles=1000, keep_tol_m=0.2, min_survivors=20,
                 weighting="mixture", temperature=1.0, rational="irl", null_sigma_m=None, bandwidth_m=0.02,
                 obs_floor_m=0.001, rational_scale=None):
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        if rational not in RATIONALS:
            raise ValueError(f"rational must be one of {RATIONALS}, got {rational!r}")
        if not (np.isfinite(temperature) and temperature > 0):
            raise ValueError(f"temperature must be finite and > 0, got {temperature!r}")
        check_artifacts(predictor, cost_model, routeset)
        if not (int(min_survivors) >= 1 and int(n_particles) >= int(min_survivors)):
            raise ValueError(f"need 1 <= min_survivors <= n_particles, got {min_survivors!r} and {n_particles!r}")
        if not (np.isfinite(bandwidth_m) and bandwidth_m > 0 and np.isfinite(obs_floor_m) and obs_floor_m >= 0):
            raise ValueError(f"bandwidth_m must be > 0 and obs_floor_m >= 0, got {bandwidth_m!r}, {obs_floor_m!r}")
        if rational == "null":
            null_sigma_m = np.asarray(null_sigma_m, dtype=np.float64)
            if null_sigma_m.shape != (predictor.n_future,) or not (null_sigma_m > 0).all():
                raise ValueError(f"the null hypothesis needs null_sigma_m, {predictor.n_future} spreads > 0")
        self.predictor, self.cost_model, self.routeset = predictor, cost_model, routeset
        self.n, self.keep_tol_m, self.min_survivors = n_particles, keep_tol_m, min_survivors
        self.weighting, self.temperature, self.rational_kind = weighting, temperature, rational
        self.null_sigma_m, self.bandwidth_m, self.obs_floor_m = null_sigma_m, bandwidth_m, obs_floor_m
        if rational_scale is not None:
            rational_scale = np.asarray(rational_scale, dtype=np.float64)
            if rational_scale.shape != (predictor.n_future, 2) or not (np.isfinite(rational_scale).all()
                                                                      and (rational_scale > 0).all()):
                raise ValueError(f"rational_scale must be ({predictor.n_future}, 2) finite values > 0")
        self.rational_scale = rational_scale
        self.mpc = MPC(cost_model)

    @property
    def n_future(self):
        return self.predictor.n_future

    def check_plan(self, ego_plan):
        """:func:`check_plan` for this model's horizon."""
        return check_plan(ego_plan, self.n_future)

    def learned(self, one, plan, generator):
        """N CVAE samples of window 0 of ``one``, those consistent with ``plan`` kept."""
        batch = self.predictor.batch(one, self.routeset, "posterior", targets=False)
        return self.kept(batch, self.predictor.sample(batch, self.routeset, self.n, generator), plan)

    def kept(self, batch, out, plan):
        """:meth:`learned` from the CVAE's samples ``out`` of window 0 of ``batch`` (what
        ``predictor.sample`` returns): those consistent with ``plan`` kept."""
        pred_xy, ego_xy = out["xy"][0, :, 0], out["xy"][0, :, 1]
        if plan is None:
            keep, n_s, plan = np.arange(self.n), self.n, ego_xy.mean(0)
        else:
            miss = np.hypot(*(ego_xy[:, -1] - plan[-1]).T)
            keep = np.flatnonzero(miss <= self.keep_tol_m)
            n_s = len(keep)
            if n_s < self.min_survivors:
                keep = np.argsort(miss)[: self.min_survivors]
        # the CVAE decodes in the pred's Frenet frame on this route: weigh in that frame directly
        s = out["sd"][0, keep, 0, :, 0] + batch.s0[0, 0]
        d = out["sd"][0, keep, 0, :, 1]
        return Learned(batch, pred_xy, keep, int(n_s), plan, s, d, int(batch.routes[0, 0]),
                       bool(n_s < self.min_survivors))

    def rational(self, one, plan, route, route_probs, warm=None):
        """The rational hypothesis: the MPC optimum on each candidate route (``warm``, route ->
        controls, warm-starts them), its Laplace density, mixed by the route posterior."""
        warm = warm or {}
        if self.rational_kind == "null":  # the frame route's problem only: it prices the draws
            (p,), _ = self.cost_model.problems(one, self.routeset, ego_xy=plan[None], windows=[0], routes=[route],
                                               demos=False)
            # the CVAE's own pred prior (with a noise prior, the KF of this history's level, or its
            # linear map where the model maps that level)
            mean = self.predictor.prior(one, 0)[0]
            s, d = self.routeset.paths[route].to_frenet(mean[None])
            return Rational(None, p, NullDensity(mean, self.null_sigma_m), self.routeset.paths[route],
                            self.mpc.state_costs(s, d, p, terms="safety"), {})
        routes, w = candidate_routes(route_probs)
        if route not in routes:  # the frame's route always takes part (the CVAE's own frame)
            routes, w = np.append(routes, route), np.append(w, 0.0)
        probs, _ = self.cost_model.problems(one, self.routeset, ego_xy=np.repeat(plan[None], len(routes), 0),
                                            windows=np.zeros(len(routes), int), routes=routes, demos=False)
        dens, opt, p, safety, used = [], None, None, [], {}
        for r, prob, wr in zip(routes, probs, w):
            if r == route:
                p = prob
            if wr <= 0:  # the frame's route outside the candidates: its problem, not its optimum
                continue
            res = self.mpc.optimum(prob, _shifted(warm.get(int(r))))
            if not res.fallback:
                used[int(r)] = res.u
            if r == route:
                opt = res
            den = RationalDensity.at_optimum(self.mpc, prob, res)
            dens.append(den if self.rational_scale is None else den.scaled(self.rational_scale))
            safety.append(self.mpc.state_costs(res.s[None], res.d[None], prob, terms="safety")[0])
        keep = w > 0
        mix = RationalMixture(w[keep] / w[keep].sum(), dens, [self.routeset.paths[r] for r, k in zip(routes, keep) if k])
        return Rational(opt, p, mix, self.routeset.paths[route], np.array(safety), used)

    def draw_rational(self, rat, n, rng):
        """n rational particles: xy (n, F, 2), for the IRL mixture the route index of each (n,),
        and their absolute (s, d) (n, F, 2) on the frame route's path (``rat.path``), read from
        the draw where it was made on that path and NaN where it was made on another route's
        path (or by the null, in x, y): a caller projects only those of them it keeps
        (``rat.path.to_frenet``)."""
        F = self.n_future
        if n == 0:
            xy, which, sd = np.zeros((0, F, 2)), np.zeros(0, int), np.zeros((0, F, 2))
        elif isinstance(rat.density, NullDensity):
            xy, which, sd = rat.density.sample(n, rng), np.zeros(n, int), np.full((n, F, 2), np.nan)
        else:
            sd, xy, which, _ = rat.density.sample_sd(n, rng)
            own = np.array([path is rat.path for path in rat.density.paths])[which]
            sd[~own] = np.nan
        return xy, which, sd

    def _rational_costs(self, rat, xy_r, which, terms):
        out = np.zeros(len(xy_r))
        if isinstance(rat.density, NullDensity):
            s, d = rat.path.to_frenet(xy_r)
            return self.mpc.state_costs(s, d, rat.problem, terms) if len(xy_r) else out
        for k, (dens, path) in enumerate(zip(rat.density.densities, rat.density.paths)):
            m = which == k
            if m.any():
                s, d = path.to_frenet(xy_r[m])
                out[m] = self.mpc.state_costs(s, d, dens.problem, terms)
        return out

    def log_weights(self, lrn, rat, xy_r, which, share):
        """Log-weights of the kept learned samples, then the rational draws (module docstring)."""
        beta = 1.0 / self.temperature
        n_r = len(xy_r)
        p = rat.problem
        if self.weighting == "copies":
            c = np.zeros(len(lrn.keep) + n_r)
        elif self.weighting == "paper":
            c = np.concatenate([self.mpc.state_costs(lrn.s, lrn.d, p), self._rational_costs(rat, xy_r, which, "all")])
        elif self.weighting == "tempered":
            c = np.concatenate([share * self.mpc.state_costs(lrn.s, lrn.d, p, terms="safety"), np.zeros(n_r)])
        else:
            # every learned sample farther from the plan than the cutoff at every step: the
            # kernel would skip each of their steps, so their safety cost is exactly 0
            c_l = (np.zeros(len(lrn.keep)) if _surely_apart(lrn.pred_xy[lrn.keep], p, SAFETY_CUTOFF_M + 1.0)
                   else self.mpc.state_costs(lrn.s, lrn.d, p, terms="safety", cutoff=SAFETY_CUTOFF_M))
            if n_r:
                # the reference: the least safety cost among the learned samples and the rational
                # optima (the rational draws scatter around those)
                c_all = np.concatenate([c_l, rat.safety_at_optima])
                ok = np.isfinite(c_all)
                ref = c_all[ok].min() if ok.any() else 0.0
                c = np.concatenate([np.maximum(c_l - ref, 0.0), np.zeros(n_r)])
            else:  # no rational component to take the mass: the CVAE's conditional as it is
                c = np.where(np.isfinite(c_l), 0.0, np.inf)
        ok = np.isfinite(c)
        logw = np.where(ok, -beta * np.where(ok, c, 0.0), -np.inf)
        if n_r:  # each component's mass over its count
            logw[: len(lrn.keep)] += np.log(max(1.0 - share, 1e-300) / len(lrn.keep))
            logw[len(lrn.keep):] += np.log(share / n_r)
        return logw

    def densities(self, lrn, logw_learned, rat):
        """(rational, learned) predictive densities of the output's two components."""
        from particlepred.smc.resampling import normalized

        return rat.density, LearnedDensity(lrn.pred_xy[lrn.keep], normalized(logw_learned), self.bandwidth_m)

    def score(self, densities, obs, obs_cov=None):
        """(log p_R, log p_L) of the observed position ``obs`` (2,) at the first predicted step."""
        S = self.obs_floor_m**2 * np.eye(2) + (0.0 if obs_cov is None else np.asarray(obs_cov, dtype=np.float64))
        rat, lrn = densities
        pt = np.asarray(obs, dtype=np.float64)[None]
        lr = rat.logpdf_xy(0, pt, S)[0]
        return float(lr), float(lrn.logpdf_xy(0, pt, S)[0])

