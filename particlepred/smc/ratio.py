"""A fixed r for experiments, and the first wave's mixture posterior over ρ (kept for comparison).

The filter's ρ is :class:`~particlepred.smc.regime.RegimePosterior`; :class:`FixedRatio` fixes
r for the paper's sweep. :class:`RatioPosterior` below is the first wave's mixture posterior,
kept to show why it crawled (its mean falls as 1/(k + 2) whatever the data); the filter does
not take it (it scores linear likelihoods and has no rational share).

The ratio r = N_opt / N_s as a hidden state: a grid posterior over ρ = P(rational).

r = ρ / (1 - ρ) = P_opt / P_s. The paper's text writes r = P_s / P_opt, but its experiment
(the collision rate falls as r grows) only fits r = P_opt / P_s: more optimal particles, fewer
collisions. particlepred adopts the latter.

Each new observation of the pred updates the posterior by Bayes' rule with the mixture
likelihood ρ·L_opt + (1 - ρ)·L_s, where L_opt and L_s are the densities of the observed state
under the previous step's optimum and under its satisfied samples. A forgetting rate λ mixes a
little of the prior back in before each update,

    p_{t+1}(ρ) ∝ [(1 - λ) p_t(ρ) + λ p_0(ρ)] · (ρ L_opt + (1 - ρ) L_s),

so the posterior can follow a driver who changes behaviour.
"""

from __future__ import annotations

import numpy as np


class GridSummary:
    """Mean, MAP and equal-tailed interval of a grid posterior over ρ: ``self.rho`` (G,) and a
    ``marginal`` property (G,) are all it needs."""

    @property
    def edges(self):
        """The cells' edges (G + 1,): the midpoints between the ``rho`` (a grid of equal cells
        with ``rho`` at their centres); a grid whose ``rho`` are not its centres sets its own."""
        return np.concatenate([[0.0], 0.5 * (self.rho[1:] + self.rho[:-1]), [1.0]])

    @property
    def mean(self):
        """Posterior mean of ρ."""
        return float(np.sum(self.rho * self.marginal))

    @property
    def map(self):
        return float(self.rho[np.argmax(self.marginal)])

    def credible_interval(self, mass=0.9):
        """Equal-tailed interval of the grid posterior, each cell's mass spread uniformly over
        the cell (the CDF interpolated between cell edges): with most of the mass in one cell,
        the quantiles fall inside that cell rather than both on its centre.

        Examples
        --------
        >>> class G(GridSummary):
        ...     rho = (np.arange(10) + 0.5) / 10
        ...     marginal = np.r_[1.0, np.zeros(9)]
        >>> G().credible_interval()
        (0.005, 0.095)
        """
        p = np.asarray(self.marginal, dtype=np.float64)
        edges = self.edges
        cdf = np.concatenate([[0.0], np.cumsum(p) / p.sum()])
        out = []
        for q in ((1 - mass) / 2, 1 - (1 - mass) / 2):
            k = min(max(int(np.searchsorted(cdf, q, side="left")), 1), len(p))  # the cell where the CDF reaches q
            frac = (q - cdf[k - 1]) / (cdf[k] - cdf[k - 1]) if cdf[k] > cdf[k - 1] else 0.0
            out.append(round(float(edges[k - 1] + frac * (edges[k] - edges[k - 1])), 12))
        return out[0], out[1]


class RatioPosterior(GridSummary):
    """Grid posterior over ρ ∈ [0, 1].

    Parameters
    ----------
    n_grid : int
        Grid points (cell centres).
    forgetting : float
        λ in [0, 1).
    prior : ndarray, optional
        Prior weights on the grid (default uniform).
    r_max : float
        Cap of r = ρ / (1 - ρ) used for N_opt.

    Examples
    --------
    >>> post = RatioPosterior()
    >>> for _ in range(5):
    ...     _ = post.update(l_opt=2.0, l_s=0.5)
    >>> bool(post.mean > 0.7), round(float(post.p.sum()), 12)
    (True, 1.0)
    """

    def __init__(self, n_grid=201, forgetting=0.02, prior=None, r_max=20.0):
        self.rho = (np.arange(n_grid) + 0.5) / n_grid
        p0 = np.ones(n_grid) if prior is None else np.asarray(prior, dtype=np.float64)
        if p0.shape != (n_grid,) or np.any(p0 < 0) or not np.isfinite(p0).all() or p0.sum() <= 0:
            raise ValueError("prior must be n_grid non-negative finite weights")
        if not 0.0 <= forgetting < 1.0:
            raise ValueError("forgetting must be in [0, 1)")
        self.p0 = p0 / p0.sum()
        self.p = self.p0.copy()
        self.forgetting = forgetting
        self.r_max = r_max
        self.log_evidence = float("nan")

    def reset(self):
        """Back to the prior (a new pair)."""
        self.p = self.p0.copy()

    def update(self, l_opt, l_s):
        """Bayes update with the two likelihoods; non-finite or all-zero ones leave p unchanged.

        Returns True when the update was applied (False flags a skipped observation). An
        applied update leaves in ``log_evidence`` the log predictive density of the observation,
        log Σ_ρ p(ρ) (ρ L_opt + (1 - ρ) L_s) (NaN after a skipped one).
        """
        self.log_evidence = float("nan")
        if not (np.isfinite(l_opt) and np.isfinite(l_s)) or l_opt < 0 or l_s < 0 or l_opt + l_s <= 0:
            return False
        m = max(l_opt, l_s)
        like = self.rho * (l_opt / m) + (1.0 - self.rho) * (l_s / m)
        prior = (1.0 - self.forgetting) * self.p + self.forgetting * self.p0
        post = prior * like
        self.log_evidence = float(np.log(post.sum()) + np.log(m))
        self.p = post / post.sum()
        return True

    @property
    def marginal(self):
        """p(ρ) on the grid (G,)."""
        return self.p

    @property
    def r(self):
        """r at the posterior mean of ρ, capped at ``r_max``."""
        m = self.mean
        return float(min(m / max(1.0 - m, 1e-12), self.r_max))


class FixedRatio:
    """A fixed r for experiments (the paper's sweep); ``update`` is a no-op."""

    def __init__(self, r):
        if not (np.isfinite(r) and r >= 0):
            raise ValueError("r must be finite and >= 0")
        self.r = float(r)
        rho = r / (1.0 + r)
        self.mean = self.map = rho

    log_evidence = float("nan")

    @property
    def share(self):
        return self.mean

    @property
    def p_rational_now(self):
        return self.mean

    @property
    def marginal(self):
        """The fixed ρ as a one-point 'grid'."""
        return np.array([self.mean])

    def reset(self):
        """No-op: r is fixed."""

    def predict(self):
        """No-op: r is fixed."""

    def update(self, log_l_rational, log_l_learned):
        return False

    def credible_interval(self, mass=0.9):
        return self.mean, self.mean
