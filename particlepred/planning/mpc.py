"""The rational optimum: ξ_opt = argmin C over the pred's controls, given the ego's plan.

The convex part of C (acceleration, jerk, speed gap, lateral deviation: sums of squares of
affine functions of the controls) and the bounds (braking up to 4 m/s², an acceleration
limit, |lateral speed| <= 1 m/s, v >= 0) form a QP whose matrices are fixed per cost: by
default it is set up once on OSQP's own API and each solve only updates the linear term and
the bounds; the same QP is also kept as a cvxpy problem in DPP form (square-rooted weights and
state-dependent offsets as Parameters), the readable reference. The non-convex interaction term is handled
by sequential convex programming: linearise it at the current iterate, add a proximal term and
a trust region, solve, keep the step if the true cost fell, otherwise shrink the region.

If the problem cannot be solved (infeasible, solver error), :meth:`MPC.optimum` returns the
fallback trajectory, flagged: constant speed max(v0, 0) along the path with the lateral offset
held. It never raises mid-stream.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import torch

from particlepred.planning.fastcost import control_cost, path_point
from particlepred.planning.fastcost import rollout as fast_rollout
from particlepred.planning.features import FEATURES, GAP_SCALE_M, cost

A_MIN, A_MAX, W_MAX = -4.0, 2.5, 1.0


@dataclass
class MPCResult:
    """The optimum (or the fallback) of one problem."""

    u: np.ndarray  # (F, 2) acceleration, lateral speed
    s: np.ndarray
    d: np.ndarray
    v: np.ndarray
    xy: np.ndarray  # (F, 2)
    cost: float
    fallback: bool
    status: str
    iterations: int
    seconds: float


class _OSQPSubproblem:
    """The SCP subproblem on OSQP's own API: P and A are fixed per MPC object, only q and the
    bounds change, so each solve is an in-place update (tens of µs, against ~1.5 ms for the
    same problem through cvxpy)."""

    def __init__(self, F, dt, w, rho):
        import osqp
        from scipy import sparse

        L = np.tril(np.ones((F, F)))
        D = np.eye(F) - np.eye(F, k=-1)
        I = np.eye(F)
        self.F, self.dt, self.rho, self.L, self.D = F, dt, rho, L, D
        self.sv, self.sa, self.sd, self.sj = (np.sqrt(w[k]) for k in ("speed_gap", "acceleration", "lateral", "jerk"))
        Pa = 2 * (self.sa**2 * I + self.sj**2 * D.T @ D + self.sv**2 * dt**2 * L.T @ L + rho * I)
        Pw = 2 * (self.sd**2 * dt**2 * L.T @ L + rho * I)
        P = sparse.block_diag([Pa, Pw], format="csc")
        A = sparse.vstack([sparse.eye(2 * F), sparse.csc_matrix(np.hstack([dt * L, np.zeros((F, F))]))], format="csc")
        # q is affine in (a0, v0 - v_limit, d0) and the iterate: precompute its fixed parts
        e0 = np.zeros(F)
        e0[0] = 1.0
        self.qa_a0 = -2 * self.sj**2 * D.T @ e0
        self.qa_v = 2 * self.sv**2 * dt * L.T @ np.ones(F)
        self.qw_d = 2 * self.sd**2 * dt * L.T @ np.ones(F)
        self.solver = osqp.OSQP()
        self.solver.setup(sparse.triu(P, format="csc"), np.zeros(2 * F), A, -np.ones(3 * F), np.ones(3 * F),
                          verbose=False, eps_abs=1e-7, eps_rel=1e-7, polishing=False, warm_starting=True,
                          max_iter=20000)

    def solve(self, p, v_limit, g, u_k, delta):
        F, rho = self.F, self.rho
        qa = p.a0 * self.qa_a0 + (p.v0 - v_limit) * self.qa_v - 2 * rho * u_k[:, 0] + g[:, 0]
        qw = p.d0 * self.qw_d - 2 * rho * u_k[:, 1] + g[:, 1]
        box = np.array([[A_MIN, A_MAX], [-W_MAX, W_MAX]])
        lo = np.empty(3 * F)
        hi = np.empty(3 * F)
        lo[: 2 * F] = np.maximum(box[:, 0], u_k - delta).T.ravel()
        hi[: 2 * F] = np.minimum(box[:, 1], u_k + delta).T.ravel()
        lo[2 * F:], hi[2 * F:] = -p.v0, np.inf
        if (lo > hi).any():
            return None, "infeasible trust region"
        self.solver.update(q=np.concatenate([qa, qw]), l=lo, u=hi)
        res = self.solver.solve(raise_error=False)
        status = res.info.status
        if res.x is None or not status.startswith("solved") or not np.isfinite(res.x).all():
            return None, status
        return np.stack([res.x[:F], res.x[F:]], -1), "optimal"


class _CvxpySubproblem:
    """The same subproblem as a cvxpy problem in DPP form (the readable reference)."""

    def __init__(self, F, dt, w, rho, solver):
        L = np.tril(np.ones((F, F)))
        D = np.eye(F) - np.eye(F, k=-1)
        self.F, self.solver_name = F, solver
        self.a, self.lat = cp.Variable(F), cp.Variable(F)
        P = {k: cp.Parameter(F) for k in ("v_off", "d_off", "j_off", "g_a", "g_w", "a_k", "w_k")}
        P["v0"] = cp.Parameter()
        P["delta"] = cp.Parameter(nonneg=True)
        self.P = P
        self.sv, sa, self.sd, self.sj = (np.sqrt(w[k]) for k in ("speed_gap", "acceleration", "lateral", "jerk"))
        obj = (
            cp.sum_squares(sa * self.a)
            + cp.sum_squares(self.sj * (D @ self.a) - P["j_off"])
            + cp.sum_squares(self.sv * dt * (L @ self.a) + P["v_off"])
            + cp.sum_squares(self.sd * dt * (L @ self.lat) + P["d_off"])
            + P["g_a"] @ self.a
            + P["g_w"] @ self.lat
            + rho * (cp.sum_squares(self.a - P["a_k"]) + cp.sum_squares(self.lat - P["w_k"]))
        )
        cons = [
            self.a >= A_MIN, self.a <= A_MAX, cp.abs(self.lat) <= W_MAX,
            dt * (L @ self.a) >= -P["v0"],
            cp.abs(self.a - P["a_k"]) <= P["delta"], cp.abs(self.lat - P["w_k"]) <= P["delta"],
        ]
        self.problem = cp.Problem(cp.Minimize(obj), cons)

    def solve(self, p, v_limit, g, u_k, delta):
        P, F = self.P, self.F
        P["v0"].value = float(p.v0)
        P["v_off"].value = np.full(F, self.sv * (p.v0 - v_limit))
        P["d_off"].value = np.full(F, self.sd * p.d0)
        j = np.zeros(F)
        j[0] = self.sj * p.a0
        P["j_off"].value = j
        P["g_a"].value, P["g_w"].value = g[:, 0], g[:, 1]
        P["a_k"].value, P["w_k"].value = u_k[:, 0], u_k[:, 1]
        P["delta"].value = delta
        self.problem.solve(solver=self.solver_name, warm_start=True)
        if self.problem.status not in ("optimal", "optimal_inaccurate") or self.a.value is None:
            return None, self.problem.status
        return np.stack([self.a.value, self.lat.value], -1), "optimal"


class MPC:
    """Sequential convex MPC under a fitted :class:`~particlepred.planning.irl.CostModel`.

    Parameters
    ----------
    cost_model : CostModel
    n_steps : int
        Horizon in 0.2 s steps.
    max_iter : int
        SCP iterations.
    backend : {"osqp", "cvxpy"}
        ``"osqp"`` (default) solves the convex subproblems on OSQP's own API with the merit
        function and linearisation in numpy (:mod:`~particlepred.planning.fastcost`);
        ``"cvxpy"`` is the same SCP written as a DPP cvxpy problem with the torch cost, kept
        as the readable reference (``tests/test_planning.py`` checks they agree).
    solver : str
        cvxpy solver for the ``"cvxpy"`` backend.
    tol : float
        Stop when an accepted step lowers C by less than ``tol`` · max(1, |C|). On the 125
        problems of ``benchmarks/bench_mpc.py`` 1e-5 ends within 3e-4 of a 40-iteration,
        1e-10 reference (as 1e-7 does) in 4 iterations instead of 6.
    """

    def __init__(self, cost_model, n_steps=5, dt=0.2, max_iter=8, backend="osqp", solver="OSQP", tol=1e-5):
        if backend not in ("osqp", "cvxpy"):
            raise ValueError(f"MPC backend must be 'osqp' or 'cvxpy', got {backend!r}")
        self.cm, self.F, self.dt, self.max_iter, self.backend = cost_model, n_steps, dt, max_iter, backend
        self.tol = tol
        w = dict(zip(FEATURES, cost_model.theta / cost_model.scales))
        self.w = w
        self.weights = np.asarray(cost_model.theta / cost_model.scales, dtype=np.float64)
        # proximal weight: keeps each subproblem strictly convex and the step local
        rho = 1e-3 + 0.05 * max(w["acceleration"], 1e-3)
        self.sub = _OSQPSubproblem(n_steps, dt, w, rho) if backend == "osqp" else _CvxpySubproblem(n_steps, dt, w, rho, solver)

    def true_cost(self, u, p):
        """C(u) under the fitted cost (the SCP's merit function)."""
        if self.backend == "osqp":
            return float(control_cost(np.asarray(u, dtype=np.float64), p, self.weights, self.cm.v_limit))
        return float(cost(torch.as_tensor(u, dtype=torch.float64), p, self.cm.theta, self.cm.scales, self.cm.v_limit))

    def _path_args(self, p):
        """The problem's path and plan as the numba kernels take them."""
        a = np.ascontiguousarray
        return (a(p.path_s, dtype=np.float64), a(p.path_xy, dtype=np.float64), a(p.path_heading, dtype=np.float64),
                a(p.ego_xy, dtype=np.float64), p.r_sum, self.weights, self.cm.v_limit, GAP_SCALE_M)

    def _cost_grad(self, u, p):
        """(C(u), ∂ interaction / ∂u): one fused numba pass for ``"osqp"``, torch for ``"cvxpy"``."""
        if self.backend == "osqp":
            from particlepred.planning import _kernels

            return _kernels.cost_and_grad(np.ascontiguousarray(u, dtype=np.float64), p.s0, p.v0, p.d0, p.a0, p.dt,
                                          *self._path_args(p))
        return self.true_cost(u, p), self._interaction_grad(u, p)

    def state_costs(self, s, d, p):
        """C of K futures given as absolute arc lengths and offsets (K, F) on ``p``'s path -> (K,):
        :func:`~particlepred.planning.fastcost.state_cost` as one numba loop (numpy spends
        about 1 ms on temporaries for K = 1000), for weighting particles."""
        from particlepred.planning import _kernels

        a = np.ascontiguousarray
        return _kernels.state_costs(a(s, dtype=np.float64), a(d, dtype=np.float64), p.s0, p.v0, p.a0, p.dt,
                                    *self._path_args(p))

    def _interaction_grad(self, u, p):
        """∂ interaction / ∂u by torch autograd (the ``"cvxpy"`` reference backend)."""
        t = torch.as_tensor(u, dtype=torch.float64).clone().requires_grad_(True)
        th = np.zeros(len(FEATURES))
        th[0] = self.cm.theta[0]
        cost(t, p, th, self.cm.scales, self.cm.v_limit).backward()
        return t.grad.numpy()

    def feasible(self, u, p, tol=1e-9):
        """Whether controls (F, 2) satisfy the bounds and keep v >= 0 from ``p``'s state."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.F, 2) or not np.isfinite(u).all():
            return False
        v = p.v0 + self.dt * np.cumsum(u[:, 0])
        return bool((u[:, 0] >= A_MIN - tol).all() and (u[:, 0] <= A_MAX + tol).all()
                    and (np.abs(u[:, 1]) <= W_MAX + tol).all() and (v >= -tol).all())

    def fallback(self, p):
        """Constant speed max(v0, 0) along the path, lateral offset held (bounds not enforced)."""
        a = np.zeros(self.F)
        if p.v0 < 0:  # a negative speed estimate is noise: stand still instead
            a[0] = -p.v0 / self.dt
        return np.stack([a, np.zeros(self.F)], -1)

    def _result(self, u, p, fallback, status, it, t0):
        u = np.asarray(u, dtype=np.float64)
        v, s, d = fast_rollout(u, p)
        xy = path_point(p, s, d)[0]
        return MPCResult(u, s, d, v, xy, self.true_cost(u, p), fallback, status, it, time.perf_counter() - t0)

    def optimum(self, p, u0=None):
        """Solve one problem; never raises on a bad problem (returns the flagged fallback).

        ``u0`` (F, 2) warm-starts the SCP, e.g. the previous step's optimum shifted by one step.
        """
        t0 = time.perf_counter()
        try:
            if not (np.isfinite([p.s0, p.v0, p.d0, p.a0]).all() and np.isfinite(p.ego_xy).all()):
                raise ValueError("non-finite state")
            if u0 is not None and not self.feasible(u0, p):
                u0 = None  # an infeasible guess could be returned as "best": start from zero
            u = np.zeros((self.F, 2)) if u0 is None else np.asarray(u0, dtype=np.float64)
            best, (best_c, best_g) = u, self._cost_grad(u, p)
            delta, status, it = 2.0, "optimal", 0
            for it in range(1, self.max_iter + 1):
                cand, st = self.sub.solve(p, self.cm.v_limit, best_g, best, delta)
                if cand is None:
                    if it == 1 and u0 is None:
                        raise RuntimeError(f"solver status {st}")
                    status = st
                    break
                if np.max(np.abs(cand - best)) < 1e-5:
                    break  # converged: the subproblem's optimum is the current iterate
                c, g = self._cost_grad(cand, p)
                if c < best_c - 1e-9:
                    gain = best_c - c
                    best, best_c, best_g = cand, c, g
                    if gain < self.tol * max(1.0, abs(c)):
                        break
                else:
                    delta *= 0.5
                    if delta < 1e-4:
                        break
            return self._result(best, p, False, status, it, t0)
        except Exception as exc:  # solver failure, infeasible start: the documented fallback
            return self._result(self.fallback(p), p, True, f"fallback: {type(exc).__name__}: {exc}", 0, t0)


def scipy_optimum(mpc, p, u0=None):
    """The same problem solved by scipy's SLSQP on the full non-linear cost (a reference)."""
    from scipy.optimize import minimize

    F, dt = mpc.F, mpc.dt
    L = np.tril(np.ones((F, F)))

    def f(x):
        t = torch.tensor(x.reshape(F, 2), dtype=torch.float64, requires_grad=True)
        c = cost(t, p, mpc.cm.theta, mpc.cm.scales, mpc.cm.v_limit)
        c.backward()
        return float(c.detach()), t.grad.numpy().ravel()

    cons = [{"type": "ineq", "fun": lambda x: p.v0 + dt * L @ x.reshape(F, 2)[:, 0],
             "jac": lambda x: np.kron(dt * L, np.array([[1.0, 0.0]]))}]
    bounds = [(A_MIN, A_MAX), (-W_MAX, W_MAX)] * F
    x0 = np.zeros(2 * F) if u0 is None else np.asarray(u0).ravel()
    res = minimize(f, x0, jac=True, method="SLSQP", bounds=bounds, constraints=cons, options={"maxiter": 200, "ftol": 1e-10})
    return res.x.reshape(F, 2), float(res.fun)
