"""Algorithm 1 as a particle filter step over a scene window, or over a stream of observations
through filterpy's verbs: :meth:`PredictionFilter.track` names the pair, ``update(z)`` takes
each time step's :class:`~particlepred.adapters.Observation` list, ``predict()`` returns the
last prediction.

One :meth:`PredictionFilter.step` at a window:

0. update the ρ posterior with the newly observed pred position (mixture likelihood of the
   previous step's optimum and satisfied samples, Gaussian kernels of ``obs_sigma_m``);
1. sample N joint particles from the CVAE;
2. keep those whose ego trajectory ends within ``keep_tol_m`` of the ego plan (N_s). If fewer
   than ``min_survivors`` do, keep the ``min_survivors`` closest instead and flag it: the
   conditional is then approximated by nearest neighbours rather than left empty;
3. the MPC optimum of the pred given the plan (warm-started from the previous step's);
4. add N_opt = round(r · N_s) copies of it;
5. log-weights under the IRL cost C (below);
6. resample N (systematic by default, from the filter's generator).

Without a plan, the ego's own predicted marginal stands in: every sample survives, and the
MPC plans against the mean of the ego samples.

**Weights.** N_opt = r·N_s copies with equal weights already make the set the mixture
(1 − ρ)·p_s + ρ·δ_opt, ρ = r / (1 + r). The paper then weights every particle by exp(−C)
(``weighting="paper"``). Under the fitted cost a colliding step costs about 200 (θ_interaction
over its tiny training mean), so exp(−C) removes colliding learned samples even at r = 0,
where the paper's Fig. 6 shows the pure-learning rate. The default ``"tempered"`` weights are
exp(−ρ·C / T): at r = 0 the filter returns the CVAE's conditional unchanged (but for
samples whose cost is not finite, which get weight 0), and as ρ → 1 it
tends to the paper's exp(−C). This reads ρ as a Boltzmann rationality coefficient on top of
the learned habit, p(ξ) ∝ p_s(ξ)·exp(−ρ C(ξ)). On the corner-case scenes of the validation
and test recordings the two weightings gave the same sweep (there, the learned samples of a
colliding scene all collide), so the choice shows where learned samples mix.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from particlepred.evaluation.metrics import path_heading
from particlepred.geometry.footprint import overlaps
from particlepred.planning.demos import problems
from particlepred.planning.mpc import MPC
from particlepred.smc.ratio import RatioPosterior
from particlepred.smc.resampling import ess, normalized, systematic
from particlepred.smc.stream import DT


@dataclass
class StepResult:
    """What one step returns (pred trajectories are resampled, (N, F, 2))."""

    pred_xy: np.ndarray
    pred_sd: np.ndarray
    weights: np.ndarray  # normalised weights before resampling, (N_s + N_opt,)
    ess: float
    n_s: int  # samples that satisfied the plan
    n_kept: int  # samples used (>= n_s when widened)
    n_opt: int
    widened: bool
    collision_rate: float
    collision_rate_learned: float  # the kept CVAE samples, unweighted: the pure-learning rate
    log_evidence: float  # log density of this step's observation under the last prediction (NaN if not updated)
    route_probs: np.ndarray
    rho_mean: float
    rho_ci90: tuple
    r: float
    ratio_updated: bool
    mpc_fallback: bool


class PredictionFilter:
    """The prediction filter of the paper, one step per 0.2 s window.

    Parameters
    ----------
    predictor : CVAEPredictor
        1 s model (the IRL cost is fitted on 1 s).
    cost_model : CostModel
    routeset : RouteSet
    n_particles : int
    ratio : RatioPosterior or FixedRatio, optional
    resampler : callable
        ``(log_weights, generator, n) -> indices``.
    seed : int
        Seeds the filter's numpy and torch generators.
    keep_tol_m, min_survivors : float, int
        Plan conditioning: ego end points within ``keep_tol_m`` of the plan's survive; fewer
        than ``min_survivors`` widens to the nearest ones (flagged).
    obs_sigma_m : float
        Kernel width of the ρ likelihoods, m. Chosen on the validation recordings: the log
        evidence of the next observation per step rises from 0.50 at 0.3 m to 5.72 at 0.02 m,
        and below 0.02 m ρ's course barely changes (mean 0.199 at 0.02, 0.194 at 0.002 m);
        0.02 m leaves room for a tracker noisier than INTERACTION's smoothed positions.
    temperature : float
        T in the weights; 1 is the scale the max-ent IRL fit calibrated.
    weighting : {"tempered", "paper"}
        exp(−ρ C / T) (default) or exp(−C / T); see the module docstring.

    Examples
    --------
    >>> import numpy as np
    >>> from particlepred.learning.predictor import CVAEPredictor
    >>> from particlepred.planning.irl import CostModel
    >>> from particlepred.resources import embedded_scenes, models_dir
    >>> rs, sc = embedded_scenes()
    >>> f = PredictionFilter(CVAEPredictor.load(models_dir() / "cvae-ft-1s"),
    ...                      CostModel.load(models_dir() / "irl-ft" / "cost.json"), rs, n_particles=200, seed=0)
    >>> res = f.step(sc, 0, ego_plan=sc.ego_xy[0, sc.n_hist:])
    >>> res.pred_xy.shape, bool(np.isfinite(res.pred_xy).all()), 0.0 <= res.collision_rate <= 1.0
    ((200, 5, 2), True, True)
    """

    def __init__(self, predictor, cost_model, routeset, n_particles=1000, ratio=None, resampler=systematic,
                 seed=0, keep_tol_m=0.2, min_survivors=20, obs_sigma_m=0.02, temperature=1.0,
                 weighting="tempered"):
        if weighting not in ("tempered", "paper"):
            raise ValueError(f"weighting must be 'tempered' or 'paper', got {weighting!r}")
        if not (np.isfinite(temperature) and temperature > 0):
            raise ValueError(f"temperature must be finite and > 0, got {temperature!r}")
        self.weighting = weighting
        self.predictor, self.cost_model, self.routeset = predictor, cost_model, routeset
        self.n, self.keep_tol_m, self.min_survivors = n_particles, keep_tol_m, min_survivors
        self.obs_sigma_m, self.temperature = obs_sigma_m, temperature
        self.ratio = RatioPosterior() if ratio is None else ratio
        self.resampler = resampler
        self.rng = np.random.default_rng(seed)
        self.torch_generator = torch.Generator().manual_seed(seed)
        self.mpc = MPC(cost_model, n_steps=predictor.n_future)
        self._previous = None  # (optimum first step (2,), survivors' first steps (K, 2))
        self._last_u = None  # the last optimum's controls, to warm-start the next SCP
        self.timings = {}  # seconds per stage of the last step, for benchmarks/bench_filter.py
        self.last = None  # the last StepResult
        self.pair, self.buffer = None, None  # set by track(); update(z) feeds the buffer
        self._stepped = None  # the pair's observation times at the last update step
        self.flags = deque(maxlen=1000)  # what was dropped or replaced (observations, plans), with why

    # -- filterpy-style verbs -----------------------------------------------------------------
    def track(self, ego_id, pred_id, buffer=None):
        """Choose the pair that :meth:`update` predicts (and optionally a shared buffer)."""
        from particlepred.smc.stream import ObservationBuffer

        self.pair = (int(ego_id), int(pred_id))
        self.buffer = ObservationBuffer() if buffer is None else buffer
        self.reset()
        return self

    def reset(self):
        """Forget the stream: the previous optimum and samples, the warm start, the last
        result, and the ρ posterior (back to its prior). :meth:`track` calls it."""
        self._previous, self._last_u, self._stepped, self.last = None, None, None, None
        if hasattr(self.ratio, "reset"):
            self.ratio.reset()

    def update(self, z, ego_plan=None):
        """filterpy's ``update(z)``: take this time step's observations and step.

        A step runs once both vehicles of the pair have a full history ending at the same,
        new time. After a gap (no step 0.2 s before) ρ is not updated, since the last prediction
        was not for this time.

        Parameters
        ----------
        z : Observation or iterable of Observation
            The tracker's output at this time (the ego, the pred and any surrounding vehicles);
            observations of other tracks feed the surrounding-vehicle features. Call
            :meth:`track` first to name the pair.
        ego_plan : ndarray (F, 2), optional

        Returns
        -------
        StepResult or None
            None while a history is incomplete, when the pair's last observations differ in
            time, or when ``z`` brought no new observation of the pred (the last prediction
            stays in :meth:`predict`; each case is flagged). Odd observations (NaN, time going
            backwards) are dropped and listed in ``self.flags``; the stream carries on.
        """
        if getattr(self, "pair", None) is None:
            raise ValueError("call track(ego_id, pred_id) before update(z)")
        for ob in [z] if hasattr(z, "track_id") else list(z):
            problem = self.buffer.add(ob)
            if problem is not None:
                self.flags.append(problem)
        window = self.buffer.window(*self.pair)
        if window is None:
            return None
        t_ego, t_pred = (self.buffer.tracks[i][-1].t for i in self.pair)
        if abs(t_ego - t_pred) > 1e-6:  # the two histories must end at the same time
            self.flags.append(f"pair {self.pair}: ego observed at t={t_ego}, pred at t={t_pred}; waiting for both")
            return None
        if self._stepped is not None and t_pred <= self._stepped + 1e-6:
            # nothing new of the pair: stepping again would count the same observation twice
            self.flags.append(f"no new observation of the pair {self.pair} after t={self._stepped}")
            return None
        if self._stepped is not None and abs(t_pred - self._stepped - DT) > 1e-6:
            self._previous = None  # a gap: the last step's prediction is not for this time
        self._stepped = t_pred
        cov = self.buffer.tracks[self.pair[1]][-1].covariance
        if cov is not None and not (np.shape(cov) == (2, 2) and np.isfinite(cov).all()):
            self.flags.append(f"pred {self.pair[1]} at t={t_pred}: covariance is not a finite 2x2 matrix, ignored")
            cov = None
        self.last = self.step(window, 0, ego_plan, obs_cov=cov)
        return self.last

    def predict(self):
        """filterpy's ``predict()``: the last prediction, resampled pred trajectories (N, F, 2),
        or None before the first step. The filter predicts inside :meth:`update` (a step needs
        the new observation's history), so this only reads it."""
        return None if self.last is None else self.last.pred_xy

    def _kernel(self, obs, centres, obs_cov=None):
        """Mean Gaussian density of ``obs`` around ``centres``: covariance σ²I plus the
        observation's own position covariance when the tracker gives one."""
        S = self.obs_sigma_m**2 * np.eye(2)
        if obs_cov is not None:
            S = S + np.asarray(obs_cov, dtype=np.float64)
        Si = np.linalg.inv(S)
        r = centres - obs
        m = np.einsum("ki,ij,kj->k", r, Si, r)
        return float(np.mean(np.exp(-0.5 * m)) / (2 * np.pi * np.sqrt(np.linalg.det(S))))

    def _warm_start(self):
        """The previous optimum shifted by one step, its last control repeated (the MPC drops
        it for zero controls when it is infeasible from the new state)."""
        u = self._last_u
        return None if u is None else np.concatenate([u[1:], u[-1:]], 0)

    def _log_weights(self, c_kept, c_opt, n_opt):
        """Log-weights of the N_s kept samples then the N_opt optimum copies.

        ``"paper"``: -C / T for every particle. ``"tempered"`` (default): -ρ C / T, with ρ the
        current rational share r / (1 + r). At r = 0 the filter then returns the CVAE's
        conditional unchanged, but for samples whose cost is not finite (the paper's
        pure-learning point of Fig. 6); as ρ -> 1 it tends
        to the paper's exp(-C). See the module docstring for why.
        """
        beta = 1.0 / self.temperature
        if self.weighting == "tempered":
            r = float(self.ratio.r)
            beta *= r / (1.0 + r) if np.isfinite(r) else 1.0
        c = np.concatenate([c_kept, np.full(n_opt, c_opt)])
        ok = np.isfinite(c)
        return np.where(ok, -beta * np.where(ok, c, 0.0), -np.inf)

    def step(self, scenes, w, ego_plan=None, obs_cov=None):
        """Run one step at window ``w`` of ``scenes``; ``ego_plan`` (F, 2) or None.

        ``obs_cov`` (2, 2), the pred's position covariance from its tracker, widens the ρ
        likelihood kernels (:meth:`update` passes the Observation's own).
        """
        tick = [time.perf_counter()]

        def lap(name):
            tick.append(time.perf_counter())
            self.timings[name] = tick[-1] - tick[-2]

        H = scenes.n_hist
        one = scenes.take(np.array([w]))
        obs = one.arrays["pred_xy"][0, H - 1]
        updated = False
        if self._previous is not None and np.isfinite(obs).all():
            opt1, surv1 = self._previous
            updated = self.ratio.update(self._kernel(obs, opt1[None], obs_cov), self._kernel(obs, surv1, obs_cov))
        lap("ratio_update")
        batch = self.predictor.batch(one, self.routeset, "posterior", targets=False)
        lap("features_and_route_posterior")
        out = self.predictor.sample(batch, self.routeset, self.n, self.torch_generator)
        lap("cvae_sample")
        pred_xy, ego_xy = out["xy"][0, :, 0], out["xy"][0, :, 1]
        if ego_plan is not None:
            ego_plan = np.asarray(ego_plan, dtype=np.float64)
            if ego_plan.shape != (self.predictor.n_future, 2):
                raise ValueError(f"ego_plan must have shape ({self.predictor.n_future}, 2), got {ego_plan.shape}")
            if not np.isfinite(ego_plan).all():
                self.flags.append("ego_plan has NaN or inf: the ego's predicted marginal stands in")
                ego_plan = None
        if ego_plan is None:
            keep = np.arange(self.n)
            plan = ego_xy.mean(0)
            n_s = self.n
        else:
            plan = np.asarray(ego_plan, dtype=np.float64)
            miss = np.hypot(*(ego_xy[:, -1] - plan[-1]).T)
            keep = np.flatnonzero(miss <= self.keep_tol_m)
            n_s = len(keep)
            if n_s < self.min_survivors:
                keep = np.argsort(miss)[: self.min_survivors]
        lap("plan_conditioning")
        route = int(batch.routes[0, 0])
        (p,), _ = problems(one, self.routeset, ego_xy=plan[None], windows=[0], routes=[route])
        opt = self.mpc.optimum(p, self._warm_start())
        lap("mpc")
        n_opt = int(round(self.ratio.r * len(keep)))
        # The CVAE decodes in the pred's Frenet frame on this same route: weigh in that frame
        # directly (no Cartesian -> Frenet projection of N trajectories).
        s_k = out["sd"][0, keep, 0, :, 0] + batch.s0[0, 0]
        d_k = out["sd"][0, keep, 0, :, 1]
        c_k = self.mpc.state_costs(s_k, d_k, p)
        c_opt = float(self.mpc.state_costs(opt.s[None], opt.d[None], p)[0])
        logw = self._log_weights(c_k, c_opt, n_opt)
        lap("weights")
        idx = self.resampler(logw, self.rng, self.n)
        lap("resample")
        # unique candidates: the N_s kept samples and (when N_opt > 0) one optimum, which
        # stands for its N_opt copies; the resampled set is an index into them
        cand_xy = np.concatenate([pred_xy[keep], opt.xy[None]], 0)
        cand_sd = np.concatenate([np.stack([s_k, d_k], -1), np.stack([opt.s, opt.d], -1)[None]], 0)
        cand_sd[..., 0] -= batch.s0[0, 0]
        uniq = np.minimum(idx, len(keep))
        now = one.arrays["pred_xy"][0, H - 1]
        full = np.concatenate([np.broadcast_to(now, (len(cand_xy), 1, 2)), cand_xy], 1)
        efull = np.concatenate([one.arrays["ego_xy"][0, H - 1][None], plan], 0)
        hp = path_heading(full, np.full(len(cand_xy), one.arrays["pred_psi"][0, H - 1]))
        he = path_heading(efull, one.arrays["ego_psi"][0, H - 1])
        L, W = one.arrays["pred_dims"][0]
        Le, We = one.arrays["ego_dims"][0]
        hits = overlaps(cand_xy, hp, L, W, plan[None], he[None], Le, We)
        coll = float(hits[uniq].mean())
        res, sd = cand_xy[uniq], cand_sd[uniq]
        self._previous = (opt.xy[0], pred_xy[keep][:, 0])
        self._last_u = opt.u if not opt.fallback else None
        probs = batch.route_probs[0, 0]  # the pred's posterior behind this step's frame
        lap("collision_and_outputs")
        self.last = StepResult(res, sd, normalized(logw), ess(logw), int(n_s), int(len(keep)), n_opt,
                          bool(n_s < self.min_survivors), coll, float(hits[: len(keep)].mean()),
                          float(self.ratio.log_evidence) if updated else float("nan"), probs, self.ratio.mean,
                          self.ratio.credible_interval(), float(self.ratio.r), updated, bool(opt.fallback))
        return self.last
