"""numba kernels of the interaction feature: its value per step, and its exact gradient and
Hessian with respect to the path coordinates (s, d), on the path's piecewise-linear
interpolation (:meth:`particlepred.geometry.refpath.ReferencePath.to_cartesian` inside the
path; beyond its ends the end segments are extended, heading included).

The two vehicles are their three-circle footprints (:mod:`particlepred.geometry.footprint`):
the pred's circles sit at offsets c ∈ {−L/3, 0, L/3} along the path's heading θ(s), the ego's
are given per step. Two features come from the same pass over the 3 × 3 circle pairs, with
γ_ij = ‖p_i − e_j‖ − r_sum the gap of a pair:

- interaction, φ_t = Σ_{i,j} exp(−γ_ij / g): a smooth soft-min of the footprint gap, near 1
  when two circles touch, ~0 apart;
- collision, ψ_t = Σ_{i,j} b(γ_ij)², b(γ) = ε·log(1 + exp(−γ/ε)) with ε = 5 cm: the squared
  penetration depth, smoothed (~0 while the footprints are apart).
 With p_i(s, d) = P_k + q·seg + d·n(θ)
+ c_i·t(θ), θ = θ_k + q·Δθ, q = (s − S_k) / h and κ = Δθ / h, the chain rule needs
∂p/∂s = seg/h + κ(−d·t + c·n), ∂p/∂d = n, ∂²p/∂s² = κ²(−d·n − c·t), ∂²p/∂s∂d = −κ·t.
``tests/test_fastcost.py`` checks them against torch autograd. Imported lazily, so
``import particlepred`` never pays numba's start-up.
"""

import math

import numpy as np

from particlepred._aot import kernels_for

# compiled ahead of time at install where possible (particlepred._aot), else numba.njit with
# cache=True, settled before the first kernel
kernel = kernels_for(__file__)

# What keeps the first call cheap on a fresh install, as in particlepred.geometry._kernels: one
# explicit signature per kernel, so each compiles once, when this module is imported (lazily,
# by the cost's first evaluation), whatever arrays it is given: C-contiguous float64 typed
# read-only, which writable arrays convert to (the path's arrays are read-only, the rollout's
# are not). And no allocation, min(), max() or np.searchsorted inside a kernel, each of which
# compiles an implementation of its own (an np.zeros per dimension): the public functions
# allocate the outputs with numpy and call the ``_..._into`` kernels. Signature codes as in
# particlepred._aot ("R2": read-only float64 2-D, "W1": writable float64 1-D, "f8": a float).


EPS = 0.05  # m, the smoothing of the penetration depth


@kernel("f8", "f8")
def _pair_terms(gap, gap_scale):
    """(φ, ∂φ/∂γ, ∂²φ/∂γ²) of the interaction and of the collision feature for one gap γ."""
    f = math.exp(-gap / gap_scale)
    z = -gap / EPS
    if z < -40.0:  # 2 m apart: b < 1e-19 m, its square and derivatives vanish in float64 sums
        return f, -f / gap_scale, f / (gap_scale * gap_scale), 0.0, 0.0, 0.0
    if z > 30.0:
        b, sg = -gap, 1.0
    else:
        e = math.exp(z)
        b, sg = EPS * math.log1p(e), e / (1.0 + e)
    # b' = -σ, b'' = σ(1 - σ)/ε
    return f, -f / gap_scale, f / (gap_scale * gap_scale), b * b, -2.0 * b * sg, 2.0 * sg * sg + 2.0 * b * sg * (1.0 - sg) / EPS


@kernel("R1", "f8")
def _segment(S, v):
    """The path segment of arc length ``v``: ``np.searchsorted(S, v) - 1`` clipped to
    [0, M - 2], by bisection (numpy's generic searchsorted costs more to compile than it
    saves; a NaN ``v`` goes after every vertex, as in numpy)."""
    lo = 0
    hi = S.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if S[mid] < v or (v != v and S[mid] == S[mid]):
            lo = mid + 1
        else:
            hi = mid
    i = lo - 1 if lo > 1 else 0
    return i if i < S.shape[0] - 2 else S.shape[0] - 2


def interaction_derivs(s, d, S, P, TH, offsets, ego, r_sum, gap_scale):
    """Per step, for the interaction (index 0) and the collision feature (index 1): the values
    (F, 2), gradients in (s_t, d_t) (F, 2, 2) and Hessians (F, 2, 2, 2) for one future.

    ``offsets`` (I,): the pred's circle offsets along its heading; ``ego`` (F, J, 2): the ego's
    circle centres per step.
    """
    # the rollout's positions may come as any float64 view: the kernel takes C order only
    s, d = np.ascontiguousarray(s, dtype=np.float64), np.ascontiguousarray(d, dtype=np.float64)
    F = s.shape[0]
    phi = np.zeros((F, 2))
    g = np.zeros((F, 2, 2))
    h = np.zeros((F, 2, 2, 2))
    _derivs_into(s, d, S, P, TH, offsets, ego, float(r_sum), float(gap_scale), phi, g, h)
    return phi, g, h


@kernel("R1", "R1", "R1", "R2", "R1", "R1", "R3", "f8", "f8", "W2", "W3", "W4")
def _derivs_into(s, d, S, P, TH, offsets, ego, r_sum, gap_scale, phi, g, h):
    """Add :func:`interaction_derivs`'s values, gradients and Hessians into ``phi``, ``g``, ``h``."""
    F = s.shape[0]
    for t in range(F):
        i = _segment(S, s[t])
        hh = S[i + 1] - S[i]
        q = (s[t] - S[i]) / hh
        k = (TH[i + 1] - TH[i]) / hh  # dθ/ds on this segment
        ang = TH[i] + q * (TH[i + 1] - TH[i])
        tx, ty = math.cos(ang), math.sin(ang)
        nx, ny = -ty, tx
        bx = P[i, 0] + q * (P[i + 1, 0] - P[i, 0]) + d[t] * nx
        by = P[i, 1] + q * (P[i + 1, 1] - P[i, 1]) + d[t] * ny
        for c in offsets:
            px, py = bx + c * tx, by + c * ty
            jsx = (P[i + 1, 0] - P[i, 0]) / hh + k * (-d[t] * tx + c * nx)
            jsy = (P[i + 1, 1] - P[i, 1]) / hh + k * (-d[t] * ty + c * ny)
            sssx, sssy = k * k * (-d[t] * nx - c * tx), k * k * (-d[t] * ny - c * ty)  # ∂²p/∂s²
            ssdx, ssdy = -k * tx, -k * ty  # ∂²p/∂s∂d
            for j in range(ego.shape[1]):
                dx, dy = px - ego[t, j, 0], py - ego[t, j, 1]
                dist = math.sqrt(dx * dx + dy * dy + 1e-9)
                ux, uy = dx / dist, dy / dist  # ∂γ/∂p
                terms = _pair_terms(dist - r_sum, gap_scale)
                for m in range(2):
                    v, v1, v2 = terms[3 * m], terms[3 * m + 1], terms[3 * m + 2]
                    phi[t, m] += v
                    gx, gy = v1 * ux, v1 * uy  # ∂φ/∂p
                    # ∂²φ/∂p² = v2 uuᵀ + v1 (I − uuᵀ) / dist
                    a0 = v1 / dist
                    hxx, hxy, hyy = v2 * ux * ux + a0 * (1 - ux * ux), (v2 - a0) * ux * uy, v2 * uy * uy + a0 * (1 - uy * uy)
                    g[t, m, 0] += gx * jsx + gy * jsy
                    g[t, m, 1] += gx * nx + gy * ny
                    ass = jsx * (hxx * jsx + hxy * jsy) + jsy * (hxy * jsx + hyy * jsy) + gx * sssx + gy * sssy
                    asd = jsx * (hxx * nx + hxy * ny) + jsy * (hxy * nx + hyy * ny) + gx * ssdx + gy * ssdy
                    add = nx * (hxx * nx + hxy * ny) + ny * (hxy * nx + hyy * ny)
                    h[t, m, 0, 0] += ass
                    h[t, m, 0, 1] += asd
                    h[t, m, 1, 0] += asd
                    h[t, m, 1, 1] += add


def interaction_values(s, d, S, P, TH, offsets, ego, r_sum, gap_scale, cutoff=-1.0):
    """Σ_t of the interaction and the collision feature for N futures given as absolute arc
    lengths and offsets (N, F) -> (N, 2).

    ``cutoff`` > 0 skips a step whose footprints are surely more than ``cutoff`` metres apart
    (each skipped pair would add less than exp(−cutoff / g)): the filter's weights use 20 m,
    an error below 1e-7 nats; the default computes every pair.
    """
    s, d = np.ascontiguousarray(s, dtype=np.float64), np.ascontiguousarray(d, dtype=np.float64)
    N, F = s.shape
    out = np.zeros((N, 2))
    # (a plain function also for the default: a kernel with an explicit signature takes no
    # omitted argument, and a second signature would compile the whole kernel again)
    _values_into(s, d, S, P, TH, offsets, ego, float(r_sum), float(gap_scale), float(cutoff), out, np.zeros((F, 2)),
                 np.zeros(F))
    return out


@kernel("R2", "R2", "R1", "R2", "R1", "R1", "R3", "f8", "f8", "f8", "W2", "W2", "W1")
def _values_into(s, d, S, P, TH, offsets, ego, r_sum, gap_scale, cutoff, out, ec, reach_e):
    """Add :func:`interaction_values` into ``out`` (N, 2); ``ec`` (F, 2) and ``reach_e`` (F,):
    zeroed scratch for the ego's centre and reach per step."""
    N, F = s.shape
    J = ego.shape[1]
    reach_p = 0.0
    for c in offsets:
        # (conditionals rather than max(): the same value, nothing more to compile)
        reach_p = abs(c) if abs(c) > reach_p else reach_p
    for t in range(F):
        for j in range(J):
            ec[t, 0] += ego[t, j, 0] / J
            ec[t, 1] += ego[t, j, 1] / J
        for j in range(J):
            rj = math.hypot(ego[t, j, 0] - ec[t, 0], ego[t, j, 1] - ec[t, 1])
            reach_e[t] = rj if rj > reach_e[t] else reach_e[t]
    for n in range(N):
        for t in range(F):
            i = _segment(S, s[n, t])
            q = (s[n, t] - S[i]) / (S[i + 1] - S[i])
            ang = TH[i] + q * (TH[i + 1] - TH[i])
            tx, ty = math.cos(ang), math.sin(ang)
            bx = P[i, 0] + q * (P[i + 1, 0] - P[i, 0]) - d[n, t] * ty
            by = P[i, 1] + q * (P[i + 1, 1] - P[i, 1]) + d[n, t] * tx
            if cutoff > 0 and math.hypot(bx - ec[t, 0], by - ec[t, 1]) - reach_p - reach_e[t] - r_sum > cutoff:
                continue
            for c in offsets:
                px, py = bx + c * tx, by + c * ty
                for j in range(J):
                    dx, dy = px - ego[t, j, 0], py - ego[t, j, 1]
                    terms = _pair_terms(math.sqrt(dx * dx + dy * dy + 1e-9) - r_sum, gap_scale)
                    out[n, 0] += terms[0]
                    out[n, 1] += terms[3]
