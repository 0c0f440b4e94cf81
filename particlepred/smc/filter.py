"""Algorithm 1 as a sequential Monte Carlo filter over a scene window, or over a stream of
observations through filterpy's verbs: :meth:`PredictionFilter.track` names the pair,
``update(z)`` takes each time step's :class:`~particlepred.smc.observation.Observation` list,
``predict()`` returns the last prediction.

The filter is the algorithm; the pair model (:class:`~particlepred.smc.model.PairModel`) says
what the particles are and how they are weighted. One :meth:`PredictionFilter.step`:

0. score the newly observed pred position under the last prediction's two components (the
   rational density and the learned samples' kernel density), and update the regime posterior
   (:mod:`~particlepred.smc.regime`): the mode chain's step, then Bayes' rule;
1. sample N joint particles from the CVAE; keep those whose ego trajectory ends within
   ``keep_tol_m`` of the ego plan (N_s; fewer than ``min_survivors`` widens to the nearest, flagged);
2. the rational hypothesis: the MPC optimum on each of the pred's candidate routes and its
   Laplace density, mixed by the route posterior;
3. N_R = max(round(π·N), 1) rational draws, π the predicted mode probability (floored at 2 %,
   so that the rational hypothesis always has particles; r = π / (1 − π) = P_opt / P_s);
4. log-weights (target over proposal, :mod:`~particlepred.smc.model`);
5. resample N (systematic by default, from the filter's generator).

Without a plan, the ego's own predicted marginal stands in: every sample survives, and the
MPC plans against the mean of the ego samples.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Hashable, Iterable
from typing import TYPE_CHECKING
from dataclasses import dataclass

import numpy as np
import torch

from particlepred.geometry.footprint import overlaps, reach
from particlepred.geometry.heading import path_heading
from particlepred.smc.model import PairModel
from particlepred.smc.regime import RegimePosterior, pretrained_settings
from particlepred.smc.resampling import ess, normalized, systematic
from particlepred.smc.status import Flag, UpdateReason, UpdateStatus
from particlepred.smc.stream import TIME_TOL_S, track_key

if TYPE_CHECKING:  # names for the annotations only: importing them here would cycle or cost
    from numpy.typing import ArrayLike

    from particlepred.smc.observation import Observation
    from particlepred.geometry.routeset import RouteSet
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.planning.costmodel import CostModel
    from particlepred.scenes.dataset import SceneSet
    from particlepred.scenes.history import PairHistory
    from particlepred.smc.stream import ObservationBuffer


@dataclass
class StepResult:
    """What one step returns (pred trajectories are resampled, (N, F, 2))."""

    pred_xy: np.ndarray
    pred_sd: np.ndarray
    weights: np.ndarray  # normalised weights before resampling, (n_kept + n_opt,)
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
    rho_ci90: tuple  # the propensity's equal-tailed 90 % interval (it need not hold rho_mean: a skewed posterior)
    r: float
    ratio_updated: bool
    mpc_fallback: bool
    p_rational_now: float = float("nan")  # the mode's probability after this observation
    log_l: tuple = (float("nan"), float("nan"))  # (log p_R, log p_L) of this step's observation
    rational_share: float = 0.0  # share of rational draws in the resampled set
    rho_posterior: np.ndarray = None  # p(rho) on the regime posterior's grid (G,), a copy
    t: float = float("nan")  # the time the prediction is for (its last history point), from update/predict
    from_rational: np.ndarray = None  # (N,) bool: which resampled particles are rational draws


#: The public name of what a step, ``update(z)`` and ``predict()`` return: the same class as
#: :class:`StepResult` (an alias, so ``isinstance(res, Prediction)`` holds for every result).
Prediction = StepResult


class PredictionFilter:
    """The prediction filter of the paper, one step per model step (0.2 s).

    Parameters
    ----------
    predictor : CVAEPredictor
    cost_model : CostModel
        Fitted for the predictor's horizon.
    routeset : RouteSet
    n_particles : int
    ratio : RegimePosterior or FixedRatio, optional
        Anything with ``reset()``, ``predict()``, ``update(log_l_rational, log_l_learned)``, ``share``, ``r``,
        ``mean``, ``credible_interval()``, ``p_rational_now``, ``marginal`` and ``log_evidence``.
        Default: a :class:`~particlepred.smc.regime.RegimePosterior` with ρ₀ and λ fitted on the
        validation recordings (``models/regime-ft/``).
    resampler : callable
        ``(log_weights, generator, n) -> indices``.
    seed : int
        Seeds the filter's numpy and torch generators.
    keep_tol_m, min_survivors : float, int
        Plan conditioning (:class:`~particlepred.smc.model.PairModel`); ``keep_tol_m`` defaults
        to the horizon's setting in ``models/regime-ft/`` (0.5 m at 1 s, 1 m at 3 s, chosen on
        validation: the ego's spread at 3 s is so much wider that 0.2 m kept 1-2 % of the
        samples, and the learned part collapsed onto its 20-sample floor).
    obs_sigma_m : float, optional
        Observation noise added to every observation's own covariance when it is scored (a
        floor; default from ``models/regime-ft/``).
    temperature : float
        T dividing every cost in the weights.
    weighting : {"mixture", "paper", "tempered", "copies"}
        See :mod:`~particlepred.smc.model`.
    rational : {"irl", "null"}
        The rational hypothesis, or a KF-CA Gaussian of calibrated spread in its role.
    bandwidth_m : float, optional
        Kernel width of the learned density (default from ``models/regime-ft/``).
    null_sigma_m : array (F,), optional
        The null hypothesis' spread per step (default from ``models/regime-ft/``).
    rational_scale : array (F, 2), optional
        The rational density's calibration (:class:`~particlepred.smc.model.PairModel`;
        default from ``models/regime-ft/``, none where the file has none).
    concentration : float, optional
        a + b of the regime posterior's Beta prior on ρ (default from ``models/regime-ft/``).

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

    def __init__(self, predictor: CVAEPredictor, cost_model: CostModel, routeset: RouteSet, n_particles: int = 1000,
                 ratio=None, resampler=systematic, seed: int = 0, keep_tol_m: float | None = None,
                 min_survivors: int = 20, obs_sigma_m: float | None = None, temperature: float = 1.0,
                 weighting: str = "mixture", rational: str = "irl", bandwidth_m: float | None = None,
                 null_sigma_m: ArrayLike | None = None, rational_scale: ArrayLike | None = None,
                 concentration: float | None = None) -> None:
        d = pretrained_settings(predictor.n_future, rational)
        keep_tol_m = d["keep_tol_m"] if keep_tol_m is None else keep_tol_m
        self.model = PairModel(predictor, cost_model, routeset, n_particles, keep_tol_m, min_survivors, weighting,
                               temperature, rational, d.get("null_sigma_m") if null_sigma_m is None else null_sigma_m,
                               d["bandwidth_m"] if bandwidth_m is None else bandwidth_m,
                               d["obs_floor_m"] if obs_sigma_m is None else obs_sigma_m,
                               d.get("rational_scale") if rational_scale is None else rational_scale)
        self.predictor, self.cost_model, self.routeset = predictor, cost_model, routeset
        self.n, self.weighting = n_particles, weighting
        # the model's own step (its prior's KF; PairModel checked that the cost plans on the same)
        self.dt = float(cost_model.dt)
        self.ratio = RegimePosterior.from_settings(d, concentration=concentration, dt=self.dt) if ratio is None else ratio
        self.resampler = resampler
        self.rng = np.random.default_rng(seed)
        self.torch_generator = torch.Generator().manual_seed(seed)
        self.mpc = self.model.mpc
        self._previous = None  # the last prediction's (rational, learned) predictive densities
        self._last_u = None  # the last optima's controls by route, to warm-start the next SCPs
        self.timings = {}  # seconds per stage of the last step, for benchmarks/bench_filter.py
        self.last = None  # the last StepResult
        self.pair, self.buffer = None, None  # set by track(); update(z) feeds the buffer
        self._stepped = None  # the grid time of the stream's last model step (update)
        self.flags = deque(maxlen=1000)  # Flag: what was dropped or replaced (observations, plans), with why
        self.status = None  # UpdateStatus: what the last update(z) did, and why
        self._raised = None  # the running update(z)'s flags
        self._restarting = False  # a gap restarted the stream; its first step since is a restart

    @classmethod
    def from_pretrained(cls, scenario: str = "DR_USA_Roundabout_FT", horizon: float = 1.0, n_particles: int = 1000,
                        seed: int = 0, model: str | os.PathLike | None = None, cost: str | os.PathLike | None = None,
                        routes: str | os.PathLike | None = None, allow_modified: bool | None = None,
                        **kw) -> PredictionFilter:
        """A filter with the shipped artifacts of a scenario and horizon: the route set
        (``models/refpaths/<scenario>.npz``), the default CVAE (``models/cvae-ft-1s`` or
        ``-3s``: noise-aware and calibrated) and the IRL cost (``models/irl-ft`` or ``irl-ft-3s``).

        Parameters
        ----------
        scenario : str
        horizon : {1.0, 3.0}
            Seconds.
        n_particles, seed : int
        model, cost, routes : path, optional
            Override the CVAE folder, the cost file or the route set.
        allow_modified : bool, optional
            Load artifacts whose SHA-256 differs from their folder's manifest, with a warning
            (default: ``$PARTICLEPRED_ALLOW_MODIFIED``; :mod:`particlepred._manifest`).
        **kw
            Passed to the constructor.

        The regime settings (ρ₀, λ, the kernel width, the rational density's calibration) come
        from ``models/regime-ft/`` for the horizon whatever ``model`` and ``cost`` are: they
        were fitted for the shipped defaults; pass ``ratio=`` and the widths to the
        constructor for another model's own fit (``particlepred fit-regime``).

        Examples
        --------
        >>> f = PredictionFilter.from_pretrained(n_particles=100, seed=0)
        >>> f.predictor.n_future, f.cost_model.n_steps
        (5, 5)
        """
        from particlepred.errors import DataError
        from particlepred.geometry.routeset import RouteSet
        from particlepred.learning.predictor import CVAEPredictor
        from particlepred.planning.costmodel import CostModel
        from particlepred.resources import models_dir, routeset_path

        if horizon not in (1.0, 3.0):
            raise ValueError(f"horizon must be 1.0 or 3.0 s, got {horizon!r}")
        tag = f"{horizon:g}s"
        model = models_dir() / f"cvae-ft-{tag}" if model is None else model
        cost = models_dir() / ("irl-ft" if horizon == 1.0 else "irl-ft-3s") / "cost.json" if cost is None else cost
        routes = routeset_path(scenario) if routes is None else routes
        rs = RouteSet.load(routes, allow_modified)
        if rs.scenario != scenario:
            raise DataError(f"{routes}: route set is for {rs.scenario!r}, not {scenario!r}")
        pred, cm = CVAEPredictor.load(model, allow_modified), CostModel.load(cost, allow_modified)
        if pred.n_future != round(horizon / cm.dt) or cm.n_steps != pred.n_future:
            raise DataError(f"{model} and {cost}: not both {horizon:g} s (the model predicts "
                            f"{pred.n_future * cm.dt:g} s, the cost plans {cm.n_steps * cm.dt:g} s)")
        return cls(pred, cm, rs, n_particles=n_particles, seed=seed, **kw)

    def __getstate__(self):
        # torch generators pickle, but only as their state: keep it explicit and portable
        state = dict(self.__dict__)
        state["torch_generator"] = self.torch_generator.get_state()
        return state

    def __setstate__(self, state):
        gen = torch.Generator()
        gen.set_state(state.pop("torch_generator"))
        self.__dict__.update(state, torch_generator=gen)

    def state_dict(self) -> dict:
        """The stream's state as plain values: a flat dict of numpy arrays and JSON values.

        Everything that carries over from one step to the next: the pair, the observation
        buffer's contents, the regime posterior's grid, the numpy and torch generators' states,
        the warm start, the last prediction's predictive densities and the last result
        (:mod:`~particlepred.smc.state`). Save it with ``numpy.savez`` or, arrays as lists, as
        JSON; :meth:`load_state_dict` on a filter built with the same models and settings then
        continues the stream bit-identically, no pickle needed. The models, the flags, the
        status and the timings are not in it.

        Returns
        -------
        dict
            ``str`` keys; values are numpy arrays, ``int``, ``float`` or ``str`` (JSON text for
            structured parts).

        Raises
        ------
        DataError
            A track id that is neither an int nor a str, or a ``ratio`` of another kind than
            the library's.

        Examples
        --------
        >>> f = PredictionFilter.from_pretrained(n_particles=50).track(60, 63)
        >>> sd = f.state_dict()
        >>> sd["format"], sd["pair"], sd["torch_rng"].dtype
        ('particlepred-filter-state-1', '[60, 63]', dtype('uint8'))
        """
        from particlepred.smc.state import state_dict

        return state_dict(self)

    def load_state_dict(self, state: dict) -> PredictionFilter:
        """Restore a :meth:`state_dict` (its arrays may come back as lists, from JSON, or as
        0-d arrays, from ``numpy.load``).

        The dict is checked whole before anything changes: a missing, unknown or malformed key,
        or a state of another horizon, particle count, route set or ρ posterior's settings,
        raises a one-line :class:`~particlepred.errors.DataError` and leaves the filter as it
        was. Returns the filter.

        Examples
        --------
        >>> from particlepred.errors import DataError
        >>> f = PredictionFilter.from_pretrained(n_particles=50).track(60, 63)
        >>> sd = f.state_dict()
        >>> g = PredictionFilter.from_pretrained(n_particles=50).load_state_dict(sd)
        >>> g.pair
        (60, 63)
        >>> try:
        ...     g.load_state_dict({k: v for k, v in sd.items() if k != "ratio.p"})
        ... except DataError as exc:
        ...     print(exc)
        state_dict: missing key 'ratio.p'
        """
        from particlepred.smc.state import apply_state, read_state

        apply_state(self, read_state(self, state))
        return self

    def reseed(self, seed: int) -> None:
        """Restart the filter's numpy and torch generators from ``seed`` (common random numbers)."""
        self.rng = np.random.default_rng(seed)
        self.torch_generator.manual_seed(seed)

    # -- filterpy-style verbs -----------------------------------------------------------------
    def track(self, ego_id: Hashable, pred_id: Hashable, buffer: ObservationBuffer | None = None) -> PredictionFilter:
        """Choose the pair that :meth:`update` predicts (and optionally a shared buffer)."""
        from particlepred.smc.stream import ObservationBuffer

        self.pair = tuple(track_key(i) for i in (ego_id, pred_id))
        self.buffer = ObservationBuffer(dt=self.dt) if buffer is None else buffer
        if abs(self.buffer.dt - self.dt) > 1e-9:
            raise ValueError(f"the buffer's grid steps {self.buffer.dt} s, the model {self.dt} s")
        self.reset()
        return self

    def reset(self) -> None:
        """Forget the stream: the previous optimum and samples, the warm start, the last
        result, and the ρ posterior (back to its prior). :meth:`track` calls it."""
        self._previous, self._last_u, self._stepped, self.last = None, None, None, None
        self.status, self._restarting = None, False
        self.ratio.reset()

    def update(self, z: Observation | Iterable[Observation], ego_plan: ArrayLike | None = None) -> StepResult | None:
        """filterpy's ``update(z)``: take this time's observations and step.

        Observations come at any rate and timing (10 Hz, 30 Hz, jittered, with drops): the
        buffer interpolates each track onto the model's 5 Hz grid
        (:mod:`~particlepred.smc.stream`). Model steps are anchored on a grid every 0.2 s from
        the stream's first step: each runs once the newest time both vehicles are observed at
        reaches its grid time T (within 20 ms), on the histories interpolated up to T, and the
        pred's position at T scores the last prediction (once per model step, whatever the
        tracker's rate; a slow feed may bring two steps at once). Where the buffer cannot bridge
        a gap the stream restarts at the newest time, without evidence, and says so in
        ``self.flags``. :meth:`predict` forecasts from the newest time between steps.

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
            The last model step this call ran, or None: while a history is incomplete, before
            the next grid time, or when ``z`` brought nothing new of the pair (flagged). Odd
            observations (NaN, time going backwards) are dropped and listed in ``self.flags``;
            the stream carries on. Why, typed: ``self.status``, an
            :class:`~particlepred.smc.status.UpdateStatus` whose ``reason`` is an
            :class:`~particlepred.smc.status.UpdateReason` (``ASSIMILATED``, ``NOT_READY``,
            ``WAITING_FOR_PAIR``...), and each entry of ``self.flags`` is a
            :class:`~particlepred.smc.status.Flag` (its message, with a reason, time and track id).

        Examples
        --------
        >>> from particlepred.adapters import Observation
        >>> f = PredictionFilter.from_pretrained(n_particles=50).track(60, 63)
        >>> f.update(Observation(t=0.0, track_id=60, x=1000.0, y=1000.0, vx=5.0, vy=0.0, heading=0.0,
        ...                      length=4.5, width=1.8)) is None
        True
        >>> f.status.reason
        <UpdateReason.NOT_READY: 'not ready'>
        >>> f.status.message
        'pred 63 not observed (or forgotten)'
        """
        if getattr(self, "pair", None) is None:
            raise ValueError("call track(ego_id, pred_id) before update(z)")
        self._raised = []  # this call's flags, for its status (a plan's flag is raised inside step())
        try:
            return self._update(z, ego_plan)
        finally:
            self._raised = None

    def _flag(self, message, reason, t=float("nan"), track_id=None):
        """Append a :class:`~particlepred.smc.status.Flag` to ``self.flags`` (and to the running
        update's own list)."""
        fl = Flag(message, reason, t, track_id)
        self.flags.append(fl)
        if getattr(self, "_raised", None) is not None:
            self._raised.append(fl)

    def _update(self, z, ego_plan):
        self._ingest(z)
        return self._drive(self._advance(ego_plan))

    def _drive(self, steps):
        """Run a step generator (:meth:`_advance`, :meth:`_step`, :meth:`_propose`) to its end,
        answering each CVAE request ``(one, plan)`` with this filter's own draw. A caller that
        steps many pairs at once (:mod:`~particlepred.smc.multipair`) answers them batched instead."""
        try:
            req = next(steps)
            while True:
                req = steps.send(self.model.learned(*req, self.torch_generator))
        except StopIteration as stop:
            return stop.value

    def _ingest(self, z):
        """Add ``z`` to the buffer, flagging what it drops."""
        for ob in [z] if hasattr(z, "track_id") else list(z):
            problem = self.buffer.add(ob)
            if problem is not None:
                self._flag(problem, UpdateReason.OBSERVATION_REJECTED, getattr(ob, "t", float("nan")),
                           getattr(ob, "track_id", None))
            for tid, t, message in self.buffer.take_turned():
                self._flag(message, UpdateReason.YAW_TURNED, t, tid)

    def _advance(self, ego_plan):
        """The model steps the buffer now owes the pair (a generator: see :meth:`_drive`)."""
        flag = self._flag

        def done(reason, t, message, result=None, n_steps=0):
            self.status = UpdateStatus(reason, float(t), message, result, n_steps, tuple(self._raised))
            return result

        t_e, t_p = (self.buffer.last_time(i) for i in self.pair)
        if t_e is None or t_p is None:
            unseen = " and ".join(f"{role} {tid!r}" for role, tid, tt in zip(("ego", "pred"), self.pair, (t_e, t_p))
                                  if tt is None)
            return done(UpdateReason.NOT_READY, float("nan"), f"{unseen} not observed (or forgotten)")
        t = min(t_e, t_p)  # the newest time both vehicles are observed at (or after)
        if self._stepped is not None and t <= self._stepped + 1e-9:
            if max(t_e, t_p) > self._stepped + 1e-9:
                msg = f"pair {self.pair}: ego observed at t={t_e}, pred at t={t_p}; waiting for both"
                flag(msg, UpdateReason.WAITING_FOR_PAIR, t, self.pair[0] if t_e < t_p else self.pair[1])
                return done(UpdateReason.WAITING_FOR_PAIR, t, msg)
            msg = f"no new observation of the pair {self.pair} after t={self._stepped}"
            flag(msg, UpdateReason.NO_NEW_OBSERVATION, self._stepped)
            return done(UpdateReason.NO_NEW_OBSERVATION, self._stepped, msg)
        out, n_steps = None, 0
        # model steps on the grid anchored at the last one, every dt, as far as the pair is
        # observed: a slow feed may owe two, a fast one none until the next grid time
        while self._stepped is not None and t >= self._stepped + self.dt - TIME_TOL_S:
            T = self._stepped + self.dt
            window = self.buffer.window(*self.pair, t=T)
            if window is None:  # a gap the buffer does not bridge: start again at t (below)
                flag(f"pair {self.pair}: no history at t={T:.2f} (a gap); restarting at t={t}, rho not updated",
                     UpdateReason.RESTARTED_AFTER_GAP, T)
                self._stepped, self._previous, self._restarting = None, None, True
                break
            out = yield from self._assimilate_and_step(window, T, ego_plan)
            n_steps += 1
        if self._stepped is None:  # the first step of a stream, or after a gap
            window = self.buffer.window(*self.pair, t=t)
            if window is None:  # a history does not cover the last second yet
                if out is not None:  # steps ran before the gap
                    return done(UpdateReason.ASSIMILATED, out.t, f"{n_steps} model step(s), then a gap", out, n_steps)
                gap = getattr(self, "_restarting", False)
                return done(UpdateReason.NOT_READY, t, f"pair {self.pair}: a history does not cover the 1 s before "
                                                       f"t={t}" + (" (after a gap)" if gap else ""))
            self._previous = None
            out = yield from self._assimilate_and_step(window, t, ego_plan)
            n_steps += 1
            gap, self._restarting = getattr(self, "_restarting", False), False
            how = UpdateReason.RESTARTED_AFTER_GAP if gap else UpdateReason.STARTED
            return done(how, t, f"the stream {'restarted after a gap' if gap else 'started'} at t={t}", out, n_steps)
        if out is None:
            return done(UpdateReason.BEFORE_NEXT_GRID_TIME, t,
                        f"observed to t={t}; the next model step is at t={self._stepped + self.dt:g}")
        msg = (f"model step at t={out.t:g}" + (f" ({n_steps} steps)" if n_steps > 1 else "")
               + ("" if out.ratio_updated else ", rho not updated"))
        return done(UpdateReason.ASSIMILATED, out.t, msg, out, n_steps)

    def _assimilate_and_step(self, window, T, ego_plan):
        """One model step at grid time ``T``: the pred's position there scores the last
        prediction (with its nearest observation's covariance), then the set for after ``T``
        (a generator: see :meth:`_drive`)."""
        cov = self.buffer.covariance_at(self.pair[1], T)  # the position itself is the window's last point
        if cov is not None and not (np.shape(cov) == (2, 2) and np.isfinite(cov).all()):
            self._flag(f"pred {self.pair[1]} at t={T}: covariance is not a finite 2x2 matrix, ignored",
                 UpdateReason.COVARIANCE_IGNORED, T, self.pair[1])
            cov = None
        res = yield from self._step(window, 0, ego_plan, obs_cov=cov)
        res.t = T
        self._stepped = T  # only once the step ran: a refused plan leaves the stream where it was
        return res

    def predict(self, ego_plan: ArrayLike | None = None) -> StepResult | None:
        """filterpy's ``predict()``: the particle set for the horizon after the pair's newest
        observed time, as a :class:`StepResult` (``t`` the time it is for), or None before the
        first step.

        Without a plan and with nothing observed since the last step it is that step's result.
        With a plan, or with observations newer than the last step (a tracker faster than the
        model's 0.2 s), it is a fresh set from the newest history; ρ is not updated (that
        happens once per model step, in :meth:`update`). A fresh set at the last step's own
        time replaces that step's result, and the next observation is scored under it; one
        made between model steps is returned only.
        """
        if self.last is None or getattr(self, "pair", None) is None or self._stepped is None:
            return self.last
        t_e, t_p = (self.buffer.last_time(i) for i in self.pair)
        if t_e is None or t_p is None:  # a vehicle has left (the buffer forgot it): the last set stands
            return self.last
        t = min(t_e, t_p)
        if t < self._stepped - 1e-9 or (ego_plan is None and t <= self._stepped + 1e-9):
            return self.last
        same = abs(t - self._stepped) <= 1e-9
        window = self.buffer.window(*self.pair, t=self._stepped if same else t)
        if window is None:
            return self.last
        one, plan = self._checked(window, 0, ego_plan)
        if not same:  # a forecast between model steps leaves the stream's random numbers as they were
            saved = self.rng.bit_generator.state, self.torch_generator.get_state()
        res = self._drive(self._propose(one, plan, self.last.ratio_updated if same else False,
                                        self.last.log_l if same else (float("nan"), float("nan")), lambda name: None,
                                        keep=same))
        if not same:
            self.rng.bit_generator.state = saved[0]
            self.torch_generator.set_state(saved[1])
        res.t = self._stepped if same else t
        if same:
            res.log_evidence = self.last.log_evidence
        return res

    def step_history(self, history: PairHistory, ego_plan: ArrayLike | None = None,
                     obs_cov: ArrayLike | None = None) -> StepResult:
        """:meth:`step` on a :class:`~particlepred.scenes.history.PairHistory`: the pair's last
        second from any source (a user's own tracker), without a scene set.

        Examples
        --------
        >>> from particlepred.resources import embedded_scenes
        >>> from particlepred.scenes.history import PairHistory
        >>> rs, sc = embedded_scenes()
        >>> a, H = sc.arrays, sc.n_hist
        >>> h = PairHistory(t=0.0, **{f"{r}_{k}": a[f"{r}_{k}"][0, :H] for r in ("ego", "pred") for k in ("xy", "v", "psi")},
        ...                 ego_dims=a["ego_dims"][0], pred_dims=a["pred_dims"][0])
        >>> f = PredictionFilter.from_pretrained(n_particles=100, seed=0)
        >>> f.step_history(h, ego_plan=a["ego_xy"][0, H:]).pred_xy.shape
        (100, 5, 2)
        """
        return self.step(history.to_scenes(), 0, ego_plan, obs_cov)

    def step(self, scenes: SceneSet, w: int, ego_plan: ArrayLike | None = None,
             obs_cov: ArrayLike | None = None) -> StepResult:
        """Run one step at window ``w`` of ``scenes``; ``ego_plan`` (F, 2) or None.

        ``obs_cov`` (2, 2), the pred's position covariance from its tracker, is added when the
        new observation (the window's last history point) is scored (:meth:`update` passes the
        nearest Observation's own).
        """
        return self._drive(self._step(scenes, w, ego_plan, obs_cov))

    def _step(self, scenes, w, ego_plan=None, obs_cov=None):
        """:meth:`step` as a generator (see :meth:`_drive`)."""
        tick = [time.perf_counter()]

        def lap(name):
            tick.append(time.perf_counter())
            self.timings[name] = tick[-1] - tick[-2]

        m = self.model
        one, plan = self._checked(scenes, w, ego_plan)
        obs = one.arrays["pred_xy"][0, scenes.n_hist - 1]
        updated, log_l = False, (float("nan"), float("nan"))
        if self._previous is not None and np.isfinite(obs).all():
            log_l = m.score(self._previous, obs, obs_cov)
            self.ratio.predict()
            updated = self.ratio.update(*log_l)
        lap("ratio_update")
        return (yield from self._propose(one, plan, updated, log_l, lap))

    def _checked(self, scenes, w, ego_plan):
        """The one-window set and the plan, validated before any state changes."""
        m = self.model
        plan, bad_plan = m.check_plan(ego_plan)  # a misshapen plan raises before any state changes
        H = scenes.n_hist
        one = scenes.take(np.array([w]))
        a1 = one.arrays
        odd = [k for k in ("pred_xy", "ego_xy", "pred_v", "ego_v", "pred_psi", "ego_psi")
               if not np.isfinite(a1[k][0, :H]).all()]
        odd += [k for k in ("pred_dims", "ego_dims") if not np.isfinite(a1[k][0]).all()]
        if odd:  # refused before any state changes: the filter's state stays the last step's
            raise ValueError(f"window {w}: non-finite {', '.join(odd)} in the history; nothing was stepped")
        if bad_plan:
            self._flag("ego_plan has NaN or inf: the ego's predicted marginal stands in", UpdateReason.PLAN_REPLACED)
        return one, plan

    def _propose(self, one, plan, updated, log_l, lap, keep=True):
        """Steps 1–5 on the one-window set: the particle set for the horizon after its last time.
        With ``keep`` it becomes the last prediction (and the densities the next observation is
        scored under); without, the filter's state other than its generators is left as it was.
        A generator: it yields ``(one, plan)`` once and takes the CVAE's :class:`~particlepred.smc.model.Learned`
        back (:meth:`_drive` draws it from this filter's torch generator)."""
        m = self.model
        H = one.n_hist
        lrn = yield one, plan
        lap("features_route_posterior_cvae")
        rat = m.rational(one, lrn.plan, lrn.route, lrn.batch.route_probs[0, 0], self._last_u)
        lap("mpc_and_density")
        share = float(self.ratio.share)
        n_opt = max(int(round(share * self.n)), 1) if share > 0 else 0
        xy_r, which, sd_r = m.draw_rational(rat, n_opt, self.rng)
        lap("rational_draws")
        logw = m.log_weights(lrn, rat, xy_r, which, share)
        lap("weights")
        idx = self.resampler(logw, self.rng, self.n)
        lap("resample")
        s0 = lrn.batch.s0[0, 0]
        n_k = len(lrn.keep)
        cand_xy = np.concatenate([lrn.pred_xy[lrn.keep], xy_r], 0)
        cand_sd = np.concatenate([np.stack([lrn.s, lrn.d], -1), sd_r], 0)
        # of the rational draws, only the resampled ones need the frame, and of those only the ones
        # made off the frame's path (NaN): project them (a mask, in index order: np.unique's
        # argument handling cost more than the rest of this)
        r_used = np.zeros(len(cand_xy), bool)
        r_used[idx] = True
        r_used[:n_k] = False
        r_used = np.flatnonzero(r_used & np.isnan(cand_sd[:, 0, 0]))
        now = one.arrays["pred_xy"][0, H - 1]
        if len(r_used):  # along the frame's path from the pred's position (ReferencePath.to_frenet_along)
            start = np.broadcast_to(now, (len(r_used), 2))
            cand_sd[r_used] = np.stack(rat.path.to_frenet_along(cand_xy[r_used], start), -1)
        cand_sd[..., 0] -= s0
        full = np.concatenate([np.broadcast_to(now, (len(cand_xy), 1, 2)), cand_xy], 1)
        efull = np.concatenate([one.arrays["ego_xy"][0, H - 1][None], lrn.plan], 0)
        hp = path_heading(full, np.full(len(cand_xy), one.arrays["pred_psi"][0, H - 1]))
        he = path_heading(efull, one.arrays["ego_psi"][0, H - 1])
        L, W = one.arrays["pred_dims"][0]
        Le, We = one.arrays["ego_dims"][0]
        # centres farther apart at every step than the footprints reach cannot touch: the
        # usual case, where the footprint gaps of N particles need not be computed
        apart = np.hypot(*(cand_xy - lrn.plan[None]).transpose(2, 0, 1)).min() > reach(L, W) + reach(Le, We) + 0.1
        hits = np.zeros(len(cand_xy), bool) if apart else overlaps(cand_xy, hp, L, W, lrn.plan[None], he[None], Le, We)
        opt = rat.opt
        if keep:
            self._previous = m.densities(lrn, logw[:n_k], rat)
            self._last_u = rat.warm
        lap("collision_and_outputs")
        res = StepResult(
            cand_xy[idx], cand_sd[idx], normalized(logw), ess(logw), lrn.n_s, n_k, n_opt, lrn.widened,
            float(hits[idx].mean()), float(hits[:n_k].mean()),
            float(self.ratio.log_evidence) if updated else float("nan"), lrn.batch.route_probs[0, 0], self.ratio.mean,
            self.ratio.credible_interval(), float(self.ratio.r), updated, bool(opt is not None and opt.fallback),
            float(self.ratio.p_rational_now), log_l, float(np.mean(idx >= n_k)), self.ratio.marginal.copy(),
            from_rational=idx >= n_k)
        if keep:
            self.last = res
        return res
