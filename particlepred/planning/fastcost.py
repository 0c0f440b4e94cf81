"""The IRL cost in plain numpy: rollout, path points and C for the MPC's results.

:mod:`particlepred.planning.features` is the reference: torch, so the IRL fit gets Hessians
from autograd. A torch call on five time steps costs more in dispatch than in arithmetic, so
the MPC evaluates its result here, and the SCP loop and the weighting of N particles use the
fused numba versions in :mod:`particlepred.planning._kernels`. ``tests/test_fastcost.py``
checks all three against each other.
"""

from __future__ import annotations

import numpy as np

from particlepred.planning.features import GAP_SCALE_M


def path_point(p, s, d):
    """Cartesian points (..., 2) of arc lengths and offsets (...) on ``p``'s path, and
    ∂xy/∂s (..., 2) and ∂xy/∂d (..., 2); the same interpolation as the torch reference."""
    S, P, TH = p.path_s, p.path_xy, p.path_heading
    i = np.clip(np.searchsorted(S, s) - 1, 0, len(S) - 2)
    h = S[i + 1] - S[i]
    t = (s - S[i]) / h
    seg = P[i + 1] - P[i]
    dth = TH[i + 1] - TH[i]
    ang = TH[i] + t * dth
    n = np.stack([-np.sin(ang), np.cos(ang)], -1)
    dn = np.stack([-np.cos(ang), -np.sin(ang)], -1)  # ∂n/∂ang
    xy = P[i] + t[..., None] * seg + d[..., None] * n
    dxy_ds = seg / h[..., None] + (d * dth / h)[..., None] * dn
    return xy, dxy_ds, n


def state_cost(s, d, p, weights, v_limit, xy=None):
    """C of futures given as absolute arc lengths and offsets (..., F), -> (...).

    ``weights`` are θ / scales in the order of :data:`~particlepred.planning.features.FEATURES`.
    ``xy`` may be passed when already known (it must be ``path_point(p, s, d)``).
    """
    dt = p.dt
    v = np.diff(s, axis=-1, prepend=np.full(s.shape[:-1] + (1,), p.s0)) / dt
    a = np.diff(v, axis=-1, prepend=np.full(v.shape[:-1] + (1,), p.v0)) / dt
    if xy is None:
        xy = path_point(p, s, d)[0]
    gap = np.sqrt(((xy - p.ego_xy) ** 2).sum(-1) + 1e-9) - p.r_sum
    a_prev = np.concatenate([np.full(a.shape[:-1] + (1,), p.a0), a[..., :-1]], -1)
    w = weights
    return (w[0] * np.exp(-gap / GAP_SCALE_M) + w[1] * (v - v_limit) ** 2 + w[2] * a**2 + w[3] * d**2
            + w[4] * (a - a_prev) ** 2).sum(-1)


def rollout(u, p):
    """Controls (..., F, 2) -> speed, arc length, lateral offset (..., F) (semi-implicit Euler)."""
    v = p.v0 + p.dt * np.cumsum(u[..., 0], -1)
    s = p.s0 + p.dt * np.cumsum(v, -1)
    d = p.d0 + p.dt * np.cumsum(u[..., 1], -1)
    return v, s, d


def control_cost(u, p, weights, v_limit):
    """C(u) for controls (..., F, 2)."""
    _, s, d = rollout(u, p)
    return state_cost(s, d, p, weights, v_limit)
