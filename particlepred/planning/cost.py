"""The cost C(u) = Σ_k θ_k / scale_k Σ_t φ_k,t of :mod:`~particlepred.planning.features`, its
gradient and exact Hessian in the controls, and C of N futures given as (s, d).

Quadratic features come from the registry's matrices (C_q = Σ_k w_k ‖M_k x + c_k‖²,
gradient 2 Σ w_k M_kᵀ(M_k x + c_k), Hessian 2 Σ w_k M_kᵀM_k), the interaction from the numba
kernel of :mod:`~particlepred.planning._kernels` pushed through the linear rollout. x is the
controls in block layout (u_a, u_w), (2F,).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from particlepred.planning.features import (GAP_SCALE_M, NONLINEAR, controls_from_states, offsets,
                                           rollout_matrices, stacked_matrices)


def _path_args(p):
    """The kernels' path and footprint arguments of ``p``, made once per problem (the SCP asks
    for them at every iterate)."""
    if "path_args" not in p.cache:
        a = np.ascontiguousarray
        p.cache["path_args"] = (a(p.path_s, dtype=np.float64), a(p.path_xy, dtype=np.float64),
                                a(p.path_heading, dtype=np.float64), a(p.pred_offsets, dtype=np.float64),
                                a(p.ego_circles, dtype=np.float64), float(p.r_sum))
    return p.cache["path_args"] + (GAP_SCALE_M,)


DERIVS_PER_PROBLEM = 16  # the kernel's outputs kept per problem (an SCP evaluates a handful of iterates)


def _derivs(x, p):
    """The interaction kernel's per-step (values, gradients, Hessians) at controls x (2F,) on
    ``p``, kept per problem by x's bytes: the rational density asks again at the MPC's
    optimum, an iterate the SCP has already evaluated (the kernel is deterministic, so a kept
    result is the one it would compute again). Callers must not edit them."""
    from particlepred.planning import _kernels

    x = np.asarray(x, dtype=np.float64)
    kept = p.cache.setdefault("derivs", {})
    key = (x.shape, x.tobytes())
    if key not in kept:
        F = p.n
        Bs, Bd = rollout_matrices(F, p.dt)
        s, d = p.s_nom + Bs @ x[:F], p.d_nom + Bd @ x[F:]  # the rollout's positions (rollout())
        if len(kept) >= DERIVS_PER_PROBLEM:
            kept.clear()  # a bounded memory (a long SLSQP run on one problem)
        kept[key] = _kernels.interaction_derivs(s, d, *_path_args(p))
    return kept[key]


@lru_cache(maxsize=64)
def _step_jacobian(F, dt):
    """B (F, 2, 2F): ∂(s_t, d_t)/∂x of the linear rollout (read-only)."""
    Bs, Bd = rollout_matrices(F, dt)
    B = np.zeros((F, 2, 2 * F))
    B[:, 0, :F], B[:, 1, F:] = Bs, Bd
    B.flags.writeable = False
    return B


def to_block(u):
    """Controls (F, 2) -> x (2F,) = (u_a, u_w)."""
    u = np.asarray(u, dtype=np.float64)
    return np.concatenate([u[:, 0], u[:, 1]])


def from_block(x):
    """x (..., 2F) -> controls (..., F, 2)."""
    F = x.shape[-1] // 2
    u = np.empty(x.shape[:-1] + (F, 2), dtype=x.dtype)  # filled in place: np.stack's numbers, fewer calls
    u[..., 0], u[..., 1] = x[..., :F], x[..., F:]
    return u


class Cost:
    """C for one cost model's feature names and weights w = θ / scales (by name).

    Parameters
    ----------
    names : tuple of str
        Feature names (:data:`~particlepred.planning.features.ALL_FEATURES`).
    weights : array (K,)
        θ_k / scale_k in the order of ``names``.
    """

    def __init__(self, names, weights):
        self.names = tuple(names)
        self.weights = np.asarray(weights, dtype=np.float64)
        self.w_nl = np.array([float(self.weights[self.names.index(k)]) if k in self.names else 0.0 for k in NONLINEAR])
        self.w_int = float(self.w_nl[0])
        self.w_quad = np.array([w for k, w in zip(self.names, self.weights) if k not in NONLINEAR])

    def quad_hessian(self, F, dt):
        """2 Σ w_k M_kᵀ M_k (2F, 2F): the Hessian of the quadratic part, the same for every problem."""
        M = stacked_matrices(self.names, F, dt)
        return 2 * np.einsum("k,kti,ktj->ij", self.w_quad, M, M)

    def quad_parts(self, x, p):
        """(C_q, ∇C_q) at x (2F,)."""
        M = stacked_matrices(self.names, p.n, p.dt)
        r = M @ x + offsets(self.names, p)
        return float(np.dot(self.w_quad, (r**2).sum(-1))), 2 * np.einsum("k,kti,kt->i", self.w_quad, M, r)

    def quad_value(self, x, p):
        """C_q at x (2F,): :meth:`quad_parts`'s value without its gradient (the SCP's merit
        function needs the value only)."""
        r = stacked_matrices(self.names, p.n, p.dt) @ x + offsets(self.names, p)
        return float(np.dot(self.w_quad, (r**2).sum(-1)))

    def nonlinear(self, x, p, hessian=False):
        """Unweighted (Σ_t φ (2,), ∇ (2, 2F), ∇² (2, 2F, 2F) or None) of the interaction and the
        collision feature at x."""
        F = p.n
        Bs, Bd = rollout_matrices(F, p.dt)
        phi, g, h = _derivs(x, p)
        grad = np.concatenate([g[:, :, 0].T @ Bs, g[:, :, 1].T @ Bd], -1)
        if not hessian:
            return phi.sum(0), grad, None
        B = _step_jacobian(F, p.dt)
        return phi.sum(0), grad, np.einsum("tai,tmab,tbj->mij", B, h, B)

    def safety(self, x, p, hessian=False):
        """The weighted interaction and collision terms: (value, ∇ (2F,), ∇² (2F, 2F) or None)."""
        v, g, h = self.nonlinear(x, p, hessian)
        return float(self.w_nl @ v), self.w_nl @ g, None if h is None else np.einsum("m,mij->ij", self.w_nl, h)

    def value_and_grad(self, x, p):
        """(C(x), ∇C(x)) for x (2F,)."""
        cq, gq = self.quad_parts(x, p)
        if not self.w_nl.any():
            return cq, gq
        ci, gi, _ = self.safety(x, p)
        return cq + ci, gq + gi

    def __call__(self, u, p):
        """C of controls (F, 2)."""
        return self.value_and_grad(to_block(u), p)[0]

    def feature_sums(self, x, p):
        """Σ_t φ_k (K,) in the order of ``names`` (C is linear in these)."""
        M = stacked_matrices(self.names, p.n, p.dt)
        q = iter(((M @ x + offsets(self.names, p)) ** 2).sum(-1))
        nl = self.nonlinear(x, p)[0]
        return np.array([nl[NONLINEAR.index(k)] if k in NONLINEAR else next(q) for k in self.names])

    def state_costs(self, s, d, p, terms="all", cutoff=None):
        """C of N futures given as absolute arc lengths and offsets (N, F) on ``p``'s path -> (N,).

        ``terms``: ``"all"``, ``"safety"`` (the weighted interaction and collision terms) or
        ``"habit"`` (the quadratic part). ``cutoff`` (m) skips steps whose footprints are surely
        farther apart (see :func:`~particlepred.planning._kernels.interaction_values`).
        """
        from particlepred.planning import _kernels

        s, d = np.ascontiguousarray(s, dtype=np.float64), np.ascontiguousarray(d, dtype=np.float64)
        out = np.zeros(len(s))
        if terms in ("all", "habit") and len(self.w_quad):
            u = controls_from_states(p, s, d)
            x = np.concatenate([u[..., 0], u[..., 1]], -1)
            M = stacked_matrices(self.names, p.n, p.dt)
            r = np.einsum("kti,ni->nkt", M, x) + offsets(self.names, p)
            out += (r**2).sum(-1) @ self.w_quad
        if terms in ("all", "safety") and self.w_nl.any():
            out += _kernels.interaction_values(s, d, *_path_args(p), -1.0 if cutoff is None else float(cutoff)) @ self.w_nl
        return out

