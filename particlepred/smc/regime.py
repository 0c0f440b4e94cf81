"""ρ as a regime: the driver's current mode and its long-run propensity, on one joint grid.

The mode m_t ∈ {R, L} (rational, learned) is a Markov chain: at each model step, with
probability ε = 1 − exp(−λ·dt) (λ the switching rate per second), the driver redraws its mode
from its propensity ρ, P(m = R | ρ) = ρ; otherwise it keeps it. The joint posterior over
(ρ, m) on a grid then answers two questions at two speeds:

- the mode, π_t = P(m_t = R | z_1..t), moves geometrically with evidence: for a fixed ρ,
  logit π_t = logit π̄_t + log p_R(z_t) − log p_L(z_t) (the two-state filter);
- the propensity ρ, the property of the driver, learns from how often the mode is R.

One model step is :meth:`RegimePosterior.predict` (the transition, then an optional forgetting
of the propensity toward its prior) and :meth:`RegimePosterior.update` with the new
observation's predictive densities under both hypotheses. The log evidence of the observation,
log Σ p̄(ρ, m) p_m(z), is what ρ₀ and λ are fitted by (on validation streams, never training
ones: there the CVAE's density is in-sample). Why the old mixture posterior crawled: under
ρ·L_R + (1 − ρ)·L_L an observation impossible under R still has likelihood (1 − ρ)·L_L, so
the posterior multiplies by (1 − ρ) each step and its mean falls as 1/(k + 2).

The prior on ρ is a Beta with mean ρ₀ and ``concentration`` a + b (2 with ρ₀ = 0.5 is uniform),
each of the grid's equal cells given its Beta mass; the first mode is drawn from it. Each cell's
ρ (``rho``) is the prior's mean within that cell, so the grid's prior mean is ρ₀ exactly. Cell
centres would bias it wherever a or b < 1 puts most of the mass in an end cell: stop 25's fitted
ρ₀ = 0.002 with a + b = 20 puts 95 % of it in [0, 0.0099], whose centre, 0.00495, is 14 times
that cell's mean, 0.00035, and the grid's prior mean would be 0.0064 (the stops before stop 26
did that). Within a cell the likelihood is read at the cell's ρ, so the posterior keeps the
prior's shape there, and :meth:`RegimePosterior.credible_interval` reads its quantiles with that
shape: before any observation they are the Beta's own. That is exact in the prior's mean only:
a likelihood of k rational redraws within a cell is read as E[ρ | cell]^k, not E[ρ^k | cell],
so after evidence for the rational mode the posterior within an end cell is placed too low.
"""

from __future__ import annotations

import math
import os

import numpy as np

from particlepred.smc.ratio import GridSummary

# per second. The floor keeps a mode change reachable: from a settled mode the other one's
# log-odds start near log(ε·ρ) (ε = 1 − exp(−λ·dt), 0.01 at 0.2 s), so a switch to a mode of
# propensity ρ = 0.5 is followed after about 5.3 nats of evidence (a few steps at 1–2 nats a
# step), and to one of ρ = 0.002 (the 1 s fit) only after about 10.8.
MIN_SWITCH_RATE = 0.05


def beta_cells(rho0, concentration, edges):
    """Each cell's ρ and prior mass under the Beta of mean ``rho0`` and a + b = ``concentration``
    on cells with these ``edges``, and the Beta's CDF at the edges: the ρ is the Beta's mean
    within the cell, E[ρ | cell] = ρ₀ · ΔI(a + 1, b) / ΔI(a, b) (I the regularised incomplete
    beta function, the CDF), clipped to the cell; a cell whose mass is below 1e-12 (its CDF
    difference lost to rounding) takes its centre.

    Examples
    --------
    >>> rho, mass, _ = beta_cells(0.002, 20.0, np.linspace(0.0, 1.0, 102))
    >>> round(float(mass[0]), 4), round(float(rho[0]), 5), round(float(rho @ mass / mass.sum()), 6)
    (0.9503, 0.00035, 0.002)
    >>> rho, _, _ = beta_cells(0.5, 2.0, np.linspace(0.0, 1.0, 11))  # uniform: the centres
    >>> rho.round(6).tolist()[:3]
    [0.05, 0.15, 0.25]
    """
    # the regularised incomplete beta function is the Beta's CDF: scipy.special's, the same
    # values as scipy.stats.beta.cdf without importing scipy.stats (~0.8 s at a cold start)
    from scipy.special import betainc

    a, b = rho0 * concentration, (1 - rho0) * concentration
    edges = np.asarray(edges, dtype=np.float64)
    cdf = betainc(a, b, edges)
    mass = np.diff(cdf)
    first = rho0 * np.diff(betainc(a + 1.0, b, edges))  # E[ρ; cell], as a / (a + b) = ρ₀
    centre = 0.5 * (edges[1:] + edges[:-1])
    ok = mass > 1e-12
    rho = np.where(ok, np.clip(first / np.where(ok, mass, 1.0), edges[:-1], edges[1:]), centre)
    return rho, mass, cdf


class RegimePosterior(GridSummary):
    """Joint grid posterior over the propensity ρ and the current mode (``mean``, ``map`` and
    ``credible_interval`` describe the propensity, from :class:`~particlepred.smc.ratio.GridSummary`).

    Parameters
    ----------
    rho0 : float
        Prior mean of ρ, in (0, 1).
    switch_rate : float
        λ, mode redraws per second, >= :data:`MIN_SWITCH_RATE`.
    dt : float
        Model step, s.
    concentration : float
        a + b of the Beta prior on ρ.
    forgetting : float
        Per-step forgetting toward the prior, in [0, 1): the joint grid is mixed with the prior
        joint, so the propensity (and with it the mode) drifts back to the prior.
    n_grid : int
    r_max : float
        Cap of r = π̄ / (1 − π̄) for N_opt.
    min_share : float
        Floor of the rational share the filter is asked for, so that the rational hypothesis
        always has particles (and a density) to be scored by.

    Examples
    --------
    >>> post = RegimePosterior(rho0=0.5, switch_rate=0.5)
    >>> for _ in range(3):
    ...     post.predict()
    ...     _ = post.update(np.log(4.0), 0.0)  # each observation 4x likelier under R
    >>> bool(post.p_rational_now > 0.95), bool(0.5 < post.mean < 0.8)
    (True, True)
    """

    def __init__(self, rho0=0.5, switch_rate=0.5, dt=0.2, concentration=2.0, forgetting=0.0, n_grid=101,
                 r_max=20.0, min_share=0.02):
        if not (0.0 < rho0 < 1.0):
            raise ValueError(f"rho0 must be in (0, 1), got {rho0!r}")
        if not (np.isfinite(switch_rate) and switch_rate >= MIN_SWITCH_RATE):
            raise ValueError(f"switch_rate must be >= {MIN_SWITCH_RATE} per second, got {switch_rate!r}")
        if not (0.0 <= forgetting < 1.0):
            raise ValueError(f"forgetting must be in [0, 1), got {forgetting!r}")
        if not (np.isfinite(concentration) and concentration > 0 and dt > 0):
            raise ValueError("concentration and dt must be > 0")
        self.rho0, self.switch_rate, self.dt = float(rho0), float(switch_rate), float(dt)
        self.concentration, self.forgetting, self.r_max, self.min_share = concentration, forgetting, r_max, min_share
        # each cell's prior mass from the Beta's CDF: its density is infinite at 0 or 1 when
        # a or b < 1, which a density read at the cell centres would miss
        self._edges = np.linspace(0.0, 1.0, n_grid + 1)
        # the prior's CDF at the edges is kept for credible_interval, which reads it every step
        self.rho, prior, self._prior_cdf = beta_cells(rho0, concentration, self._edges)
        self.prior_rho = prior / prior.sum()
        self.p0 = np.stack([self.prior_rho * self.rho, self.prior_rho * (1 - self.rho)], -1)  # (G, 2): R, L
        self.reset()

    @classmethod
    def from_settings(cls, settings, rho0=None, switch_rate=None, concentration=None, **kw):
        """The posterior of fitted ``settings`` (:func:`pretrained_settings`), each of ρ₀, λ and
        the concentration overridden where given (not None); ``kw`` go to the constructor."""
        pick = lambda v, key: settings[key] if v is None else v  # noqa: E731
        return cls(pick(rho0, "rho0"), pick(switch_rate, "switch_rate"),
                   concentration=pick(concentration, "concentration"), **kw)

    @property
    def edges(self):
        """The grid's equal cells' edges (G + 1,); ``rho`` holds each cell's prior mean, not its centre."""
        edges = self.__dict__.get("_edges")  # a posterior pickled before stop 26 has none: its cells were equal
        return np.linspace(0.0, 1.0, len(self.rho) + 1) if edges is None else edges

    def credible_interval(self, mass=0.9):
        """Equal-tailed interval of the propensity's posterior, each cell's mass spread over the
        cell as the prior spreads its own (the Beta's CDF within the cell), so that before any
        observation it is the Beta's own interval; a cell the prior gives under 1e-12 of its
        mass is spread uniformly.

        Examples
        --------
        >>> from scipy.special import betaincinv
        >>> post = RegimePosterior(rho0=0.01, switch_rate=0.5, concentration=20.0)
        >>> lo, hi = post.credible_interval()
        >>> bool(np.isclose(lo, betaincinv(0.2, 19.8, 0.05))), bool(np.isclose(hi, betaincinv(0.2, 19.8, 0.95)))
        (True, True)
        """
        prior_cdf = self.__dict__.get("_prior_cdf")
        if prior_cdf is None:  # a posterior pickled before stop 26: its cells' mass spread uniformly
            return super().credible_interval(mass)
        from scipy.special import betaincinv

        a, b = self.rho0 * self.concentration, (1 - self.rho0) * self.concentration
        p = np.asarray(self.marginal, dtype=np.float64)
        cdf = np.concatenate([[0.0], np.cumsum(p) / p.sum()])
        edges = self.edges
        out = []
        for q in ((1 - mass) / 2, 1 - (1 - mass) / 2):
            k = min(max(int(np.searchsorted(cdf, q, side="left")), 1), len(p))  # the cell where the CDF reaches q
            frac = (q - cdf[k - 1]) / (cdf[k] - cdf[k - 1]) if cdf[k] > cdf[k - 1] else 0.0
            lo, hi = prior_cdf[k - 1], prior_cdf[k]
            if hi - lo > 1e-12:
                x = float(np.clip(betaincinv(a, b, lo + frac * (hi - lo)), edges[k - 1], edges[k]))
            else:
                x = float(edges[k - 1] + frac * (edges[k] - edges[k - 1]))
            out.append(round(x, 12))
        return out[0], out[1]

    @property
    def eps(self):
        """Per-step redraw probability 1 − exp(−λ dt)."""
        return 1.0 - math.exp(-self.switch_rate * self.dt)

    def reset(self):
        """Back to the prior (a new pair)."""
        self.p = self.p0.copy()
        self.log_evidence = float("nan")

    def _transition(self, p):
        e, m = self.eps, p.sum(-1)
        out = np.stack([(1 - e) * p[:, 0] + e * self.rho * m, (1 - e) * p[:, 1] + e * (1 - self.rho) * m], -1)
        if self.forgetting:
            out = (1 - self.forgetting) * out + self.forgetting * self.p0
        return out

    def predict(self):
        """One model step of the mode chain (and the propensity's forgetting)."""
        self.p = self._transition(self.p)

    def update(self, log_l_rational, log_l_learned):
        """Bayes update with the observation's log predictive densities under R and L.

        Returns True when applied; non-finite inputs leave the posterior unchanged (False),
        and ``log_evidence`` is then NaN.
        """
        self.log_evidence = float("nan")
        lr, ll = float(log_l_rational), float(log_l_learned)
        if not (np.isfinite(lr) and np.isfinite(ll)):
            return False
        m = max(lr, ll)
        post = self.p * np.array([math.exp(lr - m), math.exp(ll - m)])
        z = post.sum()
        if not (z > 0):
            return False
        self.log_evidence = float(math.log(z) + m)
        self.p = post / z
        return True

    @property
    def marginal(self):
        """p(ρ) on the grid (G,)."""
        return self.p.sum(-1)

    @property
    def p_rational_now(self):
        """P(m_t = R | z_1..t), the current mode."""
        return float(self.p[:, 0].sum())

    @property
    def p_rational_next(self):
        """P(m_{t+1} = R | z_1..t), the predicted mode the next prediction is for."""
        return float(self._transition(self.p)[:, 0].sum())

    @property
    def share(self):
        """The rational share asked of the particle set: the predicted mode, floored."""
        return float(min(max(self.p_rational_next, self.min_share), self.r_max / (1 + self.r_max)))

    @property
    def r(self):
        """r = share / (1 − share) = P_opt / P_s, the ratio of the two components' masses."""
        s = self.share
        return float(s / (1.0 - s))


def fit_regime(log_l, rho0_grid=None, rate_grid=None, dt=0.2, concentrations=(2.0,), **kw):
    """ρ₀, λ and the prior's concentration maximising the summed log evidence of streams of
    (log p_R, log p_L) pairs.

    Parameters
    ----------
    log_l : list of ndarray (K_i, 2)
        Per stream, each assimilated observation's log predictive density under R and L.
    rho0_grid, rate_grid : array, optional
        Candidates (a grid search: the objective is cheap and has few local structures).
    concentrations : sequence of float
        Candidate a + b of the Beta prior (below 2 the prior is U-shaped: drivers are mostly
        one kind or the other; above, they are alike).

    Returns
    -------
    (rho0, switch_rate, concentration, table) : the best triple and
        {(rho0, rate, concentration): total log evidence}.
    """
    rho0_grid = np.array([0.002, 0.005, 0.01, 0.02, *np.linspace(0.05, 0.95, 19), 0.98]) if rho0_grid is None else rho0_grid
    rate_grid = np.array([0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0]) if rate_grid is None else rate_grid
    table = {}
    for c in concentrations:
        for r0 in rho0_grid:
            for lam in rate_grid:
                post = RegimePosterior(float(r0), float(lam), dt, concentration=float(c), **kw)
                tot = 0.0
                for seq in log_l:
                    post.reset()
                    for lr, ll in seq:
                        post.predict()
                        if post.update(lr, ll):
                            tot += post.log_evidence
                table[(float(r0), float(lam), float(c))] = tot
    best = max(table, key=table.get)
    return best[0], best[1], best[2], table


DEFAULTS = {"rho0": 0.5, "switch_rate": 0.5, "concentration": 2.0, "bandwidth_m": 0.02, "obs_floor_m": 0.001,
            "keep_tol_m": 0.2}


def settings_path(n_future):
    """Where the fitted regime settings of a horizon live (``models/regime-ft/regime-1s.json``)."""
    from particlepred.resources import models_dir

    return models_dir() / "regime-ft" / f"regime-{n_future * 0.2:g}s.json"


REGIME_FORMAT = "particlepred-regime-1"
SETTINGS_KEYS = {"format", "horizon_s", "bandwidth_m", "obs_floor_m", "null_sigma_m", "rational_scale",
                 "bandwidth_loglik", "irl", "null", "scenario", "files", "model", "irl_cost", "command", "keep_tol_m"}
# each hypothesis' fitted prior, in the ranges the command line accepts for them
REGIME_SCHEMA = {"rho0": (float, 1e-9, 1 - 1e-9), "switch_rate": (float, MIN_SWITCH_RATE, 100.0),
                 "concentration": (float, 0.1, 1000.0), "log_evidence_total": (float, -math.inf, math.inf),
                 "n_steps": (int, 0, 10**12)}


def check_settings(obj, n_future, path):
    """Regime settings ``obj`` (read from ``path``) against their schema for a model of
    ``n_future`` steps; every problem is one DataError line naming ``path`` and the field."""
    from particlepred._integrity import checked_fields, checked_object, is_number, number_list
    from particlepred.errors import DataError

    checked_object(obj, path, "regime settings", REGIME_FORMAT, SETTINGS_KEYS)
    if "horizon_s" in obj and not (is_number(obj["horizon_s"]) and abs(obj["horizon_s"] - n_future * 0.2) < 1e-6):
        raise DataError(f"{path}: horizon_s must be {n_future * 0.2:g} for a model of {n_future} steps, "
                        f"got {obj['horizon_s']!r}")
    for key, lo, hi in (("bandwidth_m", 1e-6, 100.0), ("obs_floor_m", 0.0, 10.0), ("keep_tol_m", 0.0, 100.0)):
        if key in obj and not is_number(obj[key], lo, hi):
            raise DataError(f"{path}: {key} must be a number in [{lo:g}, {hi:g}] m, got {obj[key]!r}")
    if "null_sigma_m" in obj:
        number_list(obj["null_sigma_m"], n_future, f"{path}: null_sigma_m", 1e-9, 1e3)
    if "rational_scale" in obj:
        rs = obj["rational_scale"]
        if not (isinstance(rs, list) and len(rs) == n_future):
            raise DataError(f"{path}: rational_scale must list {n_future} (s, d) pairs")
        for row in rs:
            number_list(row, 2, f"{path}: rational_scale", 1e-9, 1e3)
    if "bandwidth_loglik" in obj and not (isinstance(obj["bandwidth_loglik"], dict)
                                          and all(is_number(v) for v in obj["bandwidth_loglik"].values())):
        raise DataError(f"{path}: bandwidth_loglik must map bandwidths to finite numbers")
    for name in ("irl", "null"):
        if name in obj:
            checked_fields(obj[name], REGIME_SCHEMA, f"{path}: {name}")
    for key in ("scenario", "model", "irl_cost", "command"):
        if key in obj and not isinstance(obj[key], str):
            raise DataError(f"{path}: {key} must be a string, got {obj[key]!r}")
    return obj


def pretrained_settings(n_future, rational="irl"):
    """ρ₀, λ, the learned density's bandwidth, the observation floor, the null's spread and the
    plan tolerance (``keep_tol_m``) for a horizon, as ``particlepred fit-regime`` fitted them on the validation recordings; the
    built-in :data:`DEFAULTS` where no file is shipped. ``rational="null"`` gives the null
    hypothesis' own ρ₀ and λ."""
    import json

    out = dict(DEFAULTS)
    path = settings_path(n_future)
    if os.path.lexists(path):  # a dangling link or a loop is a broken file, not a missing one
        from particlepred import _manifest
        from particlepred.errors import DataError

        if os.path.exists(path):
            _manifest.check(path)
        try:
            obj = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: corrupt regime settings ({type(exc).__name__}: {exc})") from None
        check_settings(obj, n_future, path)
        out.update({k: obj[k] for k in ("bandwidth_m", "obs_floor_m", "null_sigma_m", "rational_scale", "keep_tol_m")
                    if k in obj})
        src = obj.get("null" if rational == "null" else "irl", {})
        out.update({k: float(src[k]) for k in ("rho0", "switch_rate", "concentration") if k in src})
    return out
