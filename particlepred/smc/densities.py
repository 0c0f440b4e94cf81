"""Predictive densities of the pred's next observed position, one per hypothesis.

The regime posterior (:mod:`~particlepred.smc.regime`) scores each new observation under the
densities the last step's output was made of, so ρ learns from the same distributions the
filter outputs:

- rational: the Laplace density around the MPC optimum, mixed over the candidate routes
  (:class:`~particlepred.planning.density.RationalMixture`);
- learned: a Gaussian kernel density of the kept CVAE samples, with the weights they carry in
  the output (:class:`LearnedDensity`), its bandwidth chosen on validation;
- null: a constant-acceleration KF Gaussian whose spread per step is calibrated on validation
  (:class:`NullDensity`), the reference a rational hypothesis has to beat: any second, broad
  density in the same role.

Every density takes the observation's own position covariance (a tracker's), which is added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from particlepred.stats import gauss_logpdf, kde_logpdf


@dataclass
class LearnedDensity:
    """Σ_k w_k N(x; x_k,t, h² I + Σ_obs) over K samples.

    Attributes
    ----------
    xy : ndarray (K, F, 2)
    weights : ndarray (K,)
        Normalised.
    bandwidth_m : float
    """

    xy: np.ndarray
    weights: np.ndarray
    bandwidth_m: float

    def logpdf_xy(self, t, pts, obs_cov=None):
        """Log density at step ``t`` (0-based) of points (P, 2) -> (P,)."""
        S = self.bandwidth_m**2 * np.eye(2) + (0.0 if obs_cov is None else np.asarray(obs_cov, dtype=np.float64))
        keep = self.weights > 0  # a zero-weight kernel adds nothing (and must not meet exp(+large) * 0)
        return kde_logpdf(pts, self.xy[keep, t], self.weights[keep], S)


@dataclass
class NullDensity:
    """N(x; KF-CA_t, σ_t² I + Σ_obs): the KF-CA extrapolation with a spread calibrated per step.

    Attributes
    ----------
    mean : ndarray (F, 2)
    sigma : ndarray (F,)
    """

    mean: np.ndarray
    sigma: np.ndarray

    def logpdf_xy(self, t, pts, obs_cov=None):
        S = self.sigma[t] ** 2 * np.eye(2) + (0.0 if obs_cov is None else np.asarray(obs_cov, dtype=np.float64))
        return gauss_logpdf(np.asarray(pts, dtype=np.float64) - self.mean[t], S)

    def sample(self, n, rng):
        """n trajectories (n, F, 2): one standard-normal offset per draw, scaled by each step's σ,
        so a draw is a smooth trajectory, not white noise around the mean."""
        eps = rng.standard_normal((n, 1, 2))
        return self.mean[None] + eps * self.sigma[None, :, None]
