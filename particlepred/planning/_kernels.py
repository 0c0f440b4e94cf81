"""numba kernel of the MPC's inner loop: C(u) and ∂(interaction)/∂u for one control sequence.

The same arithmetic as :func:`particlepred.planning.fastcost.control_cost` and torch
autograd of the interaction term (``tests/test_fastcost.py`` checks both), fused into one
pass over the F steps: the SCP evaluates it once per
iteration, where the numpy version's dozens of small array calls cost ~100 µs. Imported lazily
by the MPC, so ``import particlepred`` never pays numba's start-up.
"""

import math

import numpy as np
from numba import njit


@njit(cache=True)
def cost_and_grad(u, s0, v0, d0, a0, dt, S, P, TH, ego, r_sum, w, v_limit, gap_scale):
    """(C(u), ∂ interaction / ∂u (F, 2)) for controls ``u`` (F, 2)."""
    F = u.shape[0]
    M = S.shape[0]
    gs = np.zeros(F)
    gd = np.zeros(F)
    c = 0.0
    v, s, d, a_prev = v0, s0, d0, a0
    for t in range(F):
        a = u[t, 0]
        v = v + dt * a
        s = s + dt * v
        d = d + dt * u[t, 1]
        i = np.searchsorted(S, s) - 1
        i = min(max(i, 0), M - 2)
        h = S[i + 1] - S[i]
        q = (s - S[i]) / h
        dth = TH[i + 1] - TH[i]
        ang = TH[i] + q * dth
        nx, ny = -math.sin(ang), math.cos(ang)
        segx, segy = P[i + 1, 0] - P[i, 0], P[i + 1, 1] - P[i, 1]
        x = P[i, 0] + q * segx + d * nx
        y = P[i, 1] + q * segy + d * ny
        dx, dy = x - ego[t, 0], y - ego[t, 1]
        dist = math.sqrt(dx * dx + dy * dy + 1e-9)
        e = math.exp(-(dist - r_sum) / gap_scale)
        c += (w[0] * e + w[1] * (v - v_limit) ** 2 + w[2] * a * a + w[3] * d * d + w[4] * (a - a_prev) ** 2)
        a_prev = a
        k = -w[0] * e / gap_scale / dist  # ∂cost/∂xy = k * (dx, dy)
        # ∂xy/∂s = seg / h + d * dth / h * ∂n/∂ang, ∂n/∂ang = (-cos, -sin); ∂xy/∂d = n
        dsx = segx / h + d * dth / h * (-math.cos(ang))
        dsy = segy / h + d * dth / h * (-math.sin(ang))
        gs[t] = k * (dx * dsx + dy * dsy)
        gd[t] = k * (dx * nx + dy * ny)
    g = np.zeros((F, 2))
    # ∂s_t/∂a_j = dt² (t - j + 1) for j <= t; ∂d_t/∂w_j = dt for j <= t
    for j in range(F):
        acc_a = 0.0
        acc_w = 0.0
        for t in range(j, F):
            acc_a += dt * dt * (t - j + 1) * gs[t]
            acc_w += dt * gd[t]
        g[j, 0] = acc_a
        g[j, 1] = acc_w
    return c, g


@njit(cache=True)
def state_costs(s, d, s0, v0, a0, dt, S, P, TH, ego, r_sum, w, v_limit, gap_scale):
    """C of N futures given as absolute arc lengths and offsets (N, F) -> (N,)."""
    N, F = s.shape
    M = S.shape[0]
    out = np.empty(N)
    for n in range(N):
        c = 0.0
        s_prev, v_prev, a_prev = s0, v0, a0
        for t in range(F):
            v = (s[n, t] - s_prev) / dt
            a = (v - v_prev) / dt
            i = np.searchsorted(S, s[n, t]) - 1
            i = min(max(i, 0), M - 2)
            q = (s[n, t] - S[i]) / (S[i + 1] - S[i])
            ang = TH[i] + q * (TH[i + 1] - TH[i])
            x = P[i, 0] + q * (P[i + 1, 0] - P[i, 0]) - d[n, t] * math.sin(ang)
            y = P[i, 1] + q * (P[i + 1, 1] - P[i, 1]) + d[n, t] * math.cos(ang)
            dx, dy = x - ego[t, 0], y - ego[t, 1]
            gap = math.sqrt(dx * dx + dy * dy + 1e-9) - r_sum
            c += (w[0] * math.exp(-gap / gap_scale) + w[1] * (v - v_limit) ** 2 + w[2] * a * a
                  + w[3] * d[n, t] ** 2 + w[4] * (a - a_prev) ** 2)
            s_prev, v_prev, a_prev = s[n, t], v, a
        out[n] = c
    return out
