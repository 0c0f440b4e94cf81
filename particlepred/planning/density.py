"""The rational driver's predictive distribution: the max-ent model expanded at the optimum.

Under the max-ent IRL model p(u) ∝ exp(−C(u)). Expanded to second order at the MPC optimum u*,
where the gradient vanishes (up to the bounds), it is the Gaussian

    u ~ N(u*, H⁻¹),   H = H_habit + w_int · P⁺(∇² interaction (u*)),

H_habit the quadratic features' constant Hessian and P⁺ the positive part (negative
eigenvalues set to 0, as in the fit, :mod:`~particlepred.planning.irl`): where the interaction
is locally concave it does not widen the distribution, so the variance never exceeds that of
the habit terms alone. The rollout is linear, so the future (s, d) on the path is Gaussian too,
N(B u* + nominal, B H⁻¹ Bᵀ).

**Bounds.** Draws are clipped to the MPC's bounds (box bounds on the controls, then v >= 0 by
holding the vehicle where its speed would turn negative), and :meth:`RationalDensity.sample`
reports the share of draws that were clipped. The density is the unclipped Gaussian: exact where
that share is small (``evaluate --irl`` reports it as ``rational_density.clipped_share``;
``models/irl-ft*/README.md`` quotes it: 14 % at 1 s, 31 % at 3 s on the test recordings).

**Calibration.** The Laplace spread is the max-ent model's own, and on validation it is too wide
at 0.2 s and too narrow from 0.6 s (90 % coverage 0.97 falling to 0.75 at 1 s). :func:`fit_scale`
fits one variance multiplier per step and axis on validation windows (``particlepred fit-regime``
stores it beside the null's spread, which is calibrated the same way), and
:meth:`RationalDensity.scaled` applies it to the density and its draws alike.

**Scoring an observation.** :meth:`RationalDensity.logpdf_xy` scores a Cartesian point at a
step: it is moved to the path frame, and the density carries the Jacobian of that map,
``|det ∂(s, d)/∂(x, y)| = 1 / |1 − κ d|``; a tracker's position covariance Σ is rotated into the
path frame (J Σ Jᵀ) and added. :class:`RationalMixture` mixes the density over the route
posterior's candidate paths, so a route error is not charged to the rational hypothesis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from particlepred.planning.cost import to_block
from particlepred.planning.features import rollout_matrices
from particlepred.planning.irl import positive_part
from particlepred.planning.mpc import bounds, path_xy
from particlepred.stats import gauss_logpdf


@dataclass
class RationalDensity:
    """N(mean, cov) over one path's future (s_1..F, d_1..F), from one optimum.

    Attributes
    ----------
    problem : PlanProblem
    x_opt : ndarray (2F,)
        The optimum's controls (u_a, u_w).
    cov_x : ndarray (2F, 2F)
        H⁻¹, the controls' covariance.
    mean_sd : ndarray (F, 2)
        The optimum's (s, d), absolute arc length.
    cov_sd : ndarray (F, 2, 2)
        Each step's (s, d) covariance.
    """

    problem: object
    x_opt: np.ndarray
    cov_x: np.ndarray
    mean_sd: np.ndarray
    cov_sd: np.ndarray
    scale: np.ndarray = None  # (F, 2) variance multipliers of (s, d) per step; None: 1

    def scaled(self, scale):
        """The density with each step's (s, d) spread calibrated: the deviation from the mean
        multiplied by sqrt(scale[t]) per axis (``scale`` (F, 2), variance multipliers fitted on
        validation by :func:`calibrate_scale`). Cross-step correlations are kept, so a draw
        stays a smooth trajectory.
        """
        c = np.sqrt(np.asarray(scale, dtype=np.float64))
        if c.shape != self.mean_sd.shape or not (np.isfinite(c).all() and (c > 0).all()):
            raise ValueError(f"scale must be {self.mean_sd.shape} finite values > 0")
        cov = self.cov_sd * c[:, :, None] * c[:, None, :]
        total = c**2 if self.scale is None else self.scale * c**2  # scaling twice composes
        return RationalDensity(self.problem, self.x_opt, self.cov_x, self.mean_sd, cov, total)

    @classmethod
    def at_optimum(cls, mpc, problem, result):
        """Build it from an :class:`~particlepred.planning.mpc.MPC` and its result on ``problem``."""
        x = to_block(result.u)
        H = mpc.Hq.copy()
        if mpc.cost.w_nl.any() and not result.fallback:
            hn = mpc.cost.nonlinear(x, problem, hessian=True)[2]
            if np.isfinite(hn).all():  # else (a bad state) the habit terms' spread alone
                # a term whose curvature is exactly 0 (no penetration: the collision term) needs no eigh
                H += sum(w * positive_part(h) for w, h in zip(mpc.cost.w_nl, hn) if w and h.any())
        cov_x = np.linalg.inv(H)
        cov_x = 0.5 * (cov_x + cov_x.T)
        F = problem.n
        Bs, Bd = rollout_matrices(F, problem.dt)
        css, cdd = Bs @ cov_x[:F, :F] @ Bs.T, Bd @ cov_x[F:, F:] @ Bd.T
        csd = Bs @ cov_x[:F, F:] @ Bd.T
        # filled in place: the same numbers as stacking the diagonals, in fewer numpy calls
        cov_sd = np.empty((F, 2, 2))
        cov_sd[:, 0, 0], cov_sd[:, 1, 1] = np.diagonal(css), np.diagonal(cdd)
        cov_sd[:, 0, 1] = cov_sd[:, 1, 0] = np.diagonal(csd)
        mean_sd = np.empty((F, 2))
        mean_sd[:, 0], mean_sd[:, 1] = result.s, result.d
        return cls(problem, x, cov_x, mean_sd, cov_sd)

    def sample(self, n, rng):
        """n draws: (s, d) (n, F, 2), xy (n, F, 2) and the share of draws the bounds clipped.

        Parameters
        ----------
        n : int
        rng : numpy.random.Generator
        """
        p, F = self.problem, self.problem.n
        L = np.linalg.cholesky(self.cov_x + 1e-12 * np.eye(2 * F))
        x = self.x_opt + rng.standard_normal((n, 2 * F)) @ L.T
        lo, hi, _ = bounds(p)
        xc = np.clip(x, lo, hi)
        v = p.v_nom + p.dt * np.cumsum(xc[:, :F], -1)
        clipped = (xc != x).any(-1) | (v < 0).any(-1)
        vpos = np.maximum(v, 0.0)  # a driver braking to a stop stays there
        s = p.s0 + p.dt * np.cumsum(vpos, -1)
        d = p.d_nom + xc[:, F:] @ rollout_matrices(F, p.dt)[1].T
        if self.scale is not None:  # the calibrated spread about the optimum (see scaled)
            c = np.sqrt(self.scale)
            s = self.mean_sd[:, 0] + c[:, 0] * (s - self.mean_sd[:, 0])
            d = self.mean_sd[:, 1] + c[:, 1] * (d - self.mean_sd[:, 1])
            s = np.maximum.accumulate(np.maximum(s, p.s0), axis=-1)  # still never backwards
        return np.stack([s, d], -1), path_xy(p, s, d), float(clipped.mean())

    def _frame(self, xy, path):
        s, d = path.to_frenet(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        th, kap = path.heading_at(s), path.curvature_at(s)
        scale = 1.0 - kap * d
        # J = ∂(s, d)/∂(x, y): rows t / (1 − κd) and n (filled in place: fewer numpy calls than stacking)
        cos, sin = np.cos(th), np.sin(th)
        J = np.empty(s.shape + (2, 2))
        J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1] = cos / scale, sin / scale, -sin, cos
        sd = np.empty(s.shape + (2,))
        sd[:, 0], sd[:, 1] = s, d
        return sd, J, np.abs(1.0 / scale)

    def logpdf_xy(self, t, xy, path, obs_cov=None):
        """Log density at step ``t`` (0-based) of Cartesian points (K, 2) -> (K,).

        ``path`` is the :class:`~particlepred.geometry.refpath.ReferencePath` of the problem;
        ``obs_cov`` (2, 2), a tracker's position covariance, is rotated into the path frame and added.
        """
        sd, J, detj = self._frame(xy, path)
        S = np.broadcast_to(self.cov_sd[t], (len(sd), 2, 2)).copy()
        if obs_cov is not None:
            S += J @ np.asarray(obs_cov, dtype=np.float64) @ np.swapaxes(J, -1, -2)
        return gauss_logpdf(sd - self.mean_sd[t], S) + np.log(detj)


def _logsumexp0(a):
    """log Σ exp over axis 0 of a small array: scipy's logsumexp costs ~90 µs a call in
    argument handling, this ~10 µs, and the filter scores every step with it."""
    m = a.max(0)
    m = np.where(np.isfinite(m), m, 0.0)  # all −inf stays −inf; +inf stays +inf
    with np.errstate(divide="ignore"):
        return np.log(np.exp(a - m).sum(0)) + m


@dataclass
class RationalMixture:
    """Σ_r p(r) · RationalDensity_r over the route posterior's candidate paths."""

    weights: np.ndarray
    densities: list
    paths: list

    def sample(self, n, rng):
        """n draws mixed over the routes: xy (n, F, 2), route index per draw (n,), clipped share."""
        _, xy, which, clipped = self.sample_sd(n, rng)
        return xy, which, clipped

    def sample_sd(self, n, rng):
        """:meth:`sample` with each draw's own (s, d) (n, F, 2) on its route's path first: a caller
        that needs the frame coordinates of draws on one of these paths reads them here instead
        of projecting the Cartesian points back (the same draws, the same random stream)."""
        counts = rng.multinomial(n, self.weights)
        sd, xy, which, clipped = [], [], [], 0.0
        for k, (c, dens) in enumerate(zip(counts, self.densities)):
            if c:
                sdk, pts, cl = dens.sample(int(c), rng)
                sd.append(sdk)
                xy.append(pts)
                which.append(np.full(c, k))
                clipped += cl * c
        return np.concatenate(sd), np.concatenate(xy), np.concatenate(which), clipped / max(n, 1)

    def logpdf_xy(self, t, xy, obs_cov=None):
        """log Σ_r p(r) p_r(xy) at step ``t`` for points (K, 2) -> (K,)."""
        parts = [np.log(w) + d.logpdf_xy(t, xy, path, obs_cov)
                 for w, d, path in zip(self.weights, self.densities, self.paths) if w > 0]
        return _logsumexp0(np.stack(parts))


def calibrate_scale(densities, truth_sd):
    """Variance multipliers (F, 2) that calibrate the densities' (s, d) spread per step: the
    mean squared standardised residual of the recorded futures, per step and axis (the
    maximum-likelihood scale of a Gaussian's variance).

    Parameters
    ----------
    densities : list of RationalDensity
        One per validation window, on the route driven.
    truth_sd : ndarray (W, F, 2)
        The recorded futures in the same path frames.

    Examples
    --------
    >>> class D: pass
    >>> d = D(); d.mean_sd = np.zeros((1, 2)); d.cov_sd = np.eye(2)[None] * 4.0
    >>> calibrate_scale([d, d], np.array([[[2.0, 1.0]], [[2.0, 1.0]]]))
    array([[1.  , 0.25]])
    """
    z2 = np.array([(np.asarray(t) - d.mean_sd) ** 2 / np.diagonal(d.cov_sd, axis1=-2, axis2=-1)
                   for d, t in zip(densities, truth_sd)])
    return z2.mean(0)


def fit_scale(cost_model, scenes, routeset, stride=1):
    """:func:`calibrate_scale` on every ``stride``-th window of ``scenes`` (validation), each
    window's MPC optimum on the route driven, given the ego's recorded future."""
    from particlepred.planning.features import rollout
    from particlepred.planning.mpc import MPC

    mpc = MPC(cost_model)
    windows = np.arange(0, scenes.n_windows, stride)
    P, U = cost_model.problems(scenes, routeset, windows=windows)
    dens, truth = [], []
    for p, u_gt in zip(P, U):
        res = mpc.optimum(p)
        if res.fallback:
            continue
        dens.append(RationalDensity.at_optimum(mpc, p, res))
        _, s_gt, d_gt = rollout(u_gt, p)
        truth.append(np.stack([s_gt, d_gt], -1))
    return calibrate_scale(dens, np.array(truth))


def candidate_routes(route_probs, mass=0.95, max_routes=3):
    """Indices and renormalised weights of the most probable routes that hold ``mass`` of the posterior."""
    order = np.argsort(route_probs)[::-1]
    cum = np.cumsum(route_probs[order])
    k = int(min(max_routes, np.searchsorted(cum, mass) + 1))
    idx = order[:k]
    w = route_probs[idx]
    return idx, w / w.sum()
