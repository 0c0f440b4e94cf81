"""IRL features of the pred's future and the cost C = θᵀ Σ_t φ (paper Sec. III-C).

The pred's controls are ``u = (a_t, w_t)`` for t = 1..F: longitudinal acceleration along its
reference path and lateral velocity. A semi-implicit Euler rollout turns them into speed,
arc length and lateral offset, so a recorded future is reproduced exactly by its controls
(:func:`controls_from_states`). Features per step:

- ``interaction``: exp(-gap / 1 m), gap the distance between the two vehicles' centres minus
  the sum of their footprint radii (three-circle radius): near 1 when they touch, ~0 apart;
- ``speed_gap``: (v - v_limit)^2, the limit estimated from the training data;
- ``acceleration``: a^2;
- ``lateral``: d^2, the deviation from the target lane (the route's reference path);
- ``jerk``: (a_t - a_{t-1})^2 (a_0 from the history): human drivers change acceleration
  smoothly. Measured on the validation recordings: without it the held-out Laplace
  log-likelihood drops from -17.39 to -19.51 per demonstration, and the MPC optimum's mean
  |Δa| per step rises from 0.12 to 0.16 m/s² (its 1 s error from 0.70 to 0.75 m).

Each feature is divided by its mean over the training demonstrations (``scales``), so θ = 1 is
a neutral hand-set reference. Everything is torch, so gradients and Hessians with respect to
the controls come from autograd.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

FEATURES = ("interaction", "speed_gap", "acceleration", "lateral", "jerk")
GAP_SCALE_M = 1.0


@dataclass
class PlanProblem:
    """One pred vehicle's planning problem, given the ego's plan.

    Attributes
    ----------
    path_xy, path_s, path_heading : ndarray
        The pred's reference path (vertices, arc length, heading).
    s0, v0, d0, a0 : float
        Current arc length, speed along the path, lateral offset, last acceleration.
    ego_xy : ndarray, shape (F, 2)
        The ego's planned (or recorded) future positions.
    r_sum : float
        Sum of the two footprint radii, m.
    dt : float
    """

    path_xy: np.ndarray
    path_s: np.ndarray
    path_heading: np.ndarray
    s0: float
    v0: float
    d0: float
    a0: float
    ego_xy: np.ndarray
    r_sum: float
    dt: float = 0.2

    @property
    def n(self):
        return len(self.ego_xy)


def rollout(u, p):
    """Controls (..., F, 2) -> speed, arc length and lateral offset, each (..., F)."""
    a, w = u[..., 0], u[..., 1]
    v = p.v0 + p.dt * torch.cumsum(a, -1)
    s = p.s0 + p.dt * torch.cumsum(v, -1)
    d = p.d0 + p.dt * torch.cumsum(w, -1)
    return v, s, d


def _path_point(p, s, d):
    # the path arrays are read-only views; torch wants its own (writable) copies
    S = torch.tensor(np.array(p.path_s), dtype=s.dtype)
    P = torch.tensor(np.array(p.path_xy), dtype=s.dtype)
    TH = torch.tensor(np.array(p.path_heading), dtype=s.dtype)
    i = torch.clamp(torch.searchsorted(S, s.detach().contiguous()) - 1, 0, len(S) - 2)
    h = S[i + 1] - S[i]
    t = (s - S[i]) / h  # beyond the ends this extrapolates the end segments linearly
    xy = P[i] + t[..., None] * (P[i + 1] - P[i])
    ang = TH[i] + t * (TH[i + 1] - TH[i])
    n = torch.stack([-torch.sin(ang), torch.cos(ang)], -1)
    return xy + d[..., None] * n


def features(u, p, v_limit):
    """Per-step features (..., F, K), in the order of :data:`FEATURES` (unscaled)."""
    v, s, d = rollout(u, p)
    xy = _path_point(p, s, d)
    ego = torch.as_tensor(p.ego_xy, dtype=u.dtype)
    dist = torch.sqrt(((xy - ego) ** 2).sum(-1) + 1e-9)
    a = u[..., 0]
    a_prev = torch.cat([torch.full_like(a[..., :1], p.a0), a[..., :-1]], -1)
    return torch.stack(
        [torch.exp(-(dist - p.r_sum) / GAP_SCALE_M), (v - v_limit) ** 2, a**2, d**2, (a - a_prev) ** 2], -1
    )


def cost(u, p, theta, scales, v_limit):
    """C(u) = Σ_t Σ_k θ_k φ_tk / scale_k; u (..., F, 2) -> (...)."""
    th = torch.as_tensor(np.asarray(theta) / np.asarray(scales), dtype=u.dtype)
    return (features(u, p, v_limit) * th).sum((-1, -2))


def feature_sums(u, p, v_limit):
    """Σ_t φ (..., K): C is linear in these."""
    return features(u, p, v_limit).sum(-2)


def controls_from_states(s0, v0, d0, s, d, dt=0.2):
    """Controls (..., F, 2) that reproduce arc lengths and offsets (..., F) under :func:`rollout`."""
    s, d = np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64)
    v = np.diff(s, axis=-1, prepend=np.full(s.shape[:-1] + (1,), s0)) / dt
    a = np.diff(v, axis=-1, prepend=np.full(v.shape[:-1] + (1,), v0)) / dt
    w = np.diff(d, axis=-1, prepend=np.full(d.shape[:-1] + (1,), d0)) / dt
    return np.stack([a, w], -1)
