"""Continuous maximum-entropy IRL with the Laplace approximation (Levine & Koltun 2012).

With C = θᵀ Σ_t φ linear in θ, the gradient and Hessian of C with respect to the pred's
controls at demonstration i are g_i = Σ_k θ_k g_ik and H_i = Σ_k θ_k H_ik, where g_ik, H_ik
belong to feature k alone. They are computed once per demonstration (autograd), after which
the approximate log-likelihood

    log P(u_i) ≈ -½ g_iᵀ H_i⁻¹ g_i + ½ log det H_i - (n/2) log 2π

is cheap to evaluate for any θ. H_i is made positive definite by clamping its eigenvalues at
``eig_floor`` (the interaction term can be locally concave). θ ≥ 0 is kept by L-BFGS-B bounds.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import minimize

from particlepred._atomic import atomic_path
from particlepred.errors import DataError
from particlepred.planning.features import FEATURES, feature_sums

EIG_FLOOR = 1e-6


def derivatives(problems, demos, v_limit):
    """Per-feature gradient (N, K, n) and Hessian (N, K, n, n) of Σ_t φ at each demonstration."""
    from torch.func import jacfwd, jacrev

    gs, hs = [], []
    for p, u in zip(problems, demos):
        u0 = torch.as_tensor(u, dtype=torch.float64).reshape(-1)

        def f(x, p=p):
            return feature_sums(x.reshape(-1, 2), p, v_limit)

        gs.append(jacrev(f)(u0))
        hs.append(jacfwd(jacrev(f))(u0))
    return torch.stack(gs), torch.stack(hs)


def laplace_loglik(theta, g, h, scales, eig_floor=EIG_FLOOR):
    """Mean Laplace log-likelihood of the demonstrations under θ (torch, differentiable)."""
    th = torch.as_tensor(theta, dtype=torch.float64) / torch.as_tensor(scales, dtype=torch.float64)
    G = torch.einsum("k,nki->ni", th, g)
    Hm = torch.einsum("k,nkij->nij", th, h)
    Hm = 0.5 * (Hm + Hm.transpose(-1, -2))
    lam, vec = torch.linalg.eigh(Hm)
    lam = torch.clamp(lam, min=eig_floor)
    proj = torch.einsum("nji,nj->ni", vec, G)
    quad = (proj**2 / lam).sum(-1)
    n = G.shape[-1]
    return (-0.5 * quad + 0.5 * torch.log(lam).sum(-1) - 0.5 * n * math.log(2 * math.pi)).mean()


def fit_theta(g, h, scales, theta0=None, eig_floor=EIG_FLOOR):
    """Maximise the Laplace log-likelihood over θ ≥ 0; returns (θ, mean log-likelihood)."""
    K = g.shape[1]
    x0 = np.ones(K) if theta0 is None else np.asarray(theta0, dtype=np.float64)

    def f(x):
        t = torch.tensor(x, dtype=torch.float64, requires_grad=True)
        val = -laplace_loglik(t, g, h, scales, eig_floor)
        val.backward()
        return float(val.detach()), t.grad.numpy().copy()

    res = minimize(f, x0, jac=True, method="L-BFGS-B", bounds=[(0.0, None)] * K)
    return res.x, float(-res.fun)


@dataclass
class CostModel:
    """A fitted cost: θ by feature, the feature scales and the speed limit."""

    theta: np.ndarray
    scales: np.ndarray
    v_limit: float
    meta: dict

    def save(self, path):
        obj = {
            "format": "particlepred-irl-1",
            "features": list(FEATURES),
            "theta": {k: float(v) for k, v in zip(FEATURES, self.theta)},
            "scales": {k: float(v) for k, v in zip(FEATURES, self.scales)},
            "v_limit": self.v_limit,
            **self.meta,
        }
        with atomic_path(path) as tmp:
            with open(tmp, "w") as fh:
                json.dump(obj, fh, indent=2)

    @classmethod
    def load(cls, path):
        try:
            with open(path) as fh:
                obj = json.load(fh)
            if obj.get("format") != "particlepred-irl-1":
                raise DataError(f"{path}: not a particlepred IRL cost file")
            theta = np.array([obj["theta"][k] for k in FEATURES])
            scales = np.array([obj["scales"][k] for k in FEATURES])
            v_limit = float(obj["v_limit"])
        except DataError:
            raise
        except FileNotFoundError:
            raise DataError(f"{path}: IRL cost file not found") from None
        except Exception as exc:
            raise DataError(f"{path}: corrupt IRL cost file ({type(exc).__name__}: {exc})") from None
        if not (np.all(np.isfinite(theta)) and np.all(theta >= 0) and np.all(scales > 0)):
            raise DataError(f"{path}: theta must be finite and >= 0, scales > 0")
        meta = {k: v for k, v in obj.items() if k not in ("format", "features", "theta", "scales", "v_limit")}
        return cls(theta, scales, v_limit, meta)
