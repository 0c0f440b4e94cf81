"""Continuous maximum-entropy IRL with the Laplace approximation (Levine & Koltun 2012).

With C = θᵀ Σ_t φ / scales linear in θ, the gradient and Hessian of C in the pred's controls
at demonstration i are g_i = Σ_k w_k g_ik and H_i = Σ_k w_k H_ik (w = θ / scales), where g_ik,
H_ik belong to feature k alone. They are computed once per demonstration (exactly: the
quadratic features' Hessians are constant, the interaction's comes from its numba kernel),
after which the approximate log-likelihood

    log P(u_i) ≈ -½ g_iᵀ H_i⁻¹ g_i + ½ log det H_i - (n/2) log 2π

is cheap to evaluate for any θ. Where the interaction term is locally concave, H_i could be
indefinite: its Hessian enters through its positive part only, H_i = H_habit + w_int·P⁺(H_int,i)
(P⁺ keeps the non-negative eigenvalues; the collision feature's likewise). The interaction can then only narrow the driver's
distribution, and its variance never exceeds that of the habit terms alone, a floor that
depends on the fitted habits rather than a hand-set eigenvalue. θ ≥ 0 is kept by L-BFGS-B
bounds.

The rollout from controls to positions is linear with ``|det ∂(s, d)/∂u|`` = dt^{3F}, whatever the
nominal, so :func:`position_loglik` scores the demonstrations' future positions (s, d) on their
path, a quantity that does not depend on the control parameterisation or the initial state.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from particlepred.planning.cost import Cost, to_block
from particlepred.planning.features import NONLINEAR, offsets, stacked_matrices


def positive_part(h):
    """P⁺(h): the symmetric matrices (..., n, n) with their negative eigenvalues set to 0."""
    h = 0.5 * (h + np.swapaxes(h, -1, -2))
    lam, vec = np.linalg.eigh(h)
    return np.einsum("...ij,...j,...kj->...ik", vec, np.maximum(lam, 0.0), vec)


def derivatives(problems, demos, names):
    """Per-feature gradients (N, K, n) at each demonstration, the quadratic features' constant
    Hessians (K, n, n; zero for the non-quadratic ones) and the non-quadratic features'
    positive-part Hessians per demonstration (N, K, n, n; zero for the quadratic ones)."""
    names = tuple(names)
    unit = Cost(names, np.ones(len(names)))
    F, dt = problems[0].n, problems[0].dt
    M = stacked_matrices(names, F, dt)
    n = 2 * F
    hq = np.zeros((len(names), n, n))
    qi = [k for k, name in enumerate(names) if name not in NONLINEAR]
    nl = [(k, NONLINEAR.index(name)) for k, name in enumerate(names) if name in NONLINEAR]
    hq[qi] = 2 * np.einsum("kti,ktj->kij", M, M)
    g = np.zeros((len(problems), len(names), n))
    hi = np.zeros((len(problems), len(nl), n, n))
    for i, (p, u) in enumerate(zip(problems, demos)):
        x = to_block(u)
        r = M @ x + offsets(names, p)
        g[i, qi] = 2 * np.einsum("kti,kt->ki", M, r)
        if nl:
            _, gn, hn = unit.nonlinear(x, p, hessian=True)
            for j, (k, m) in enumerate(nl):
                g[i, k] = gn[m]
                hi[i, j] = positive_part(hn[m])
    return g, hq, hi


def laplace_loglik(theta, g, hq, hi, scales, names, per_demo=False):
    """Mean (or per-demonstration) Laplace log-likelihood of the demonstrations' controls under θ
    (torch, differentiable in θ)."""
    th = torch.as_tensor(theta, dtype=torch.float64) / torch.as_tensor(np.asarray(scales), dtype=torch.float64)
    g, hq, hi = (torch.as_tensor(v, dtype=torch.float64) for v in (g, hq, hi))
    G = torch.einsum("k,nki->ni", th, g)
    Hm = torch.einsum("k,kij->ij", th, hq)[None].expand(hi.shape[0], -1, -1)
    nl = [k for k, name in enumerate(names) if name in NONLINEAR]
    if nl:
        Hm = Hm + torch.einsum("k,nkij->nij", th[nl], hi)
    L = torch.linalg.cholesky(Hm + 1e-12 * torch.eye(Hm.shape[-1], dtype=torch.float64))
    y = torch.cholesky_solve(G[..., None], L)[..., 0]
    quad = (G * y).sum(-1)
    logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    n = G.shape[-1]
    ll = -0.5 * quad + 0.5 * logdet - 0.5 * n * math.log(2 * math.pi)
    return ll if per_demo else ll.mean()


def position_loglik(control_loglik, F, dt):
    """Log density of the future positions (s, d) from that of the controls: minus log|det B|,
    B the linear rollout (dt² on the diagonal for s, dt for d)."""
    return control_loglik - 3 * F * math.log(dt)


def fit_theta(g, hq, hi, scales, names, theta0=None, floor=1e-4, fixed=None):
    """Maximise the Laplace log-likelihood over θ >= ``floor`` (a habit weight of exactly 0 would
    make H singular); returns (θ, mean log-likelihood).

    ``fixed`` maps feature names to θ values held out of the fit (e.g. an interaction weight the
    data at hand cannot identify, taken from a fit where it can be).
    """
    K = g.shape[1]
    fixed = fixed or {}
    x0 = np.ones(K) if theta0 is None else np.asarray(theta0, dtype=np.float64)
    lo = [0.0 if k == "interaction" else floor for k in names]
    bnds = [(fixed[k], fixed[k]) if k in fixed else (b, None) for k, b in zip(names, lo)]
    x0 = np.array([fixed.get(k, v) for k, v in zip(names, x0)])

    def f(x):
        t = torch.tensor(x, dtype=torch.float64, requires_grad=True)
        val = -laplace_loglik(t, g, hq, hi, scales, names)
        val.backward()
        return float(val.detach()), t.grad.numpy().copy()

    from scipy.optimize import minimize  # here, not at import: scipy.optimize costs 0.6 s, and only fits need it

    res = minimize(f, x0, jac=True, method="L-BFGS-B", bounds=bnds)
    return res.x, float(-res.fun)


from particlepred.planning.costmodel import CostModel  # noqa: E402,F401  (its historical home)
