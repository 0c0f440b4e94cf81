"""The rational optimum: ξ_opt = argmin C over the pred's controls, given the ego's plan.

The convex part of C (acceleration, jerk, speed gap, lateral deviation: sums of squares of
affine functions of the controls) and the bounds (braking up to 4 m/s², an acceleration
limit, |lateral speed| <= 1 m/s, v >= 0) form a cvxpy problem built once, in DPP form:
square-rooted weights and the state-dependent offsets are Parameters, never a product of two
Parameters, so each re-solve only updates numbers. The non-convex interaction term is handled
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

from particlepred.planning.features import FEATURES, _path_point, cost, rollout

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


class MPC:
    """Sequential convex MPC under a fitted :class:`~particlepred.planning.irl.CostModel`.

    Parameters
    ----------
    cost_model : CostModel
    n_steps : int
        Horizon in 0.2 s steps.
    max_iter : int
        SCP iterations.
    solver : str
        cvxpy solver for the convex subproblems.
    """

    def __init__(self, cost_model, n_steps=5, dt=0.2, max_iter=8, solver="OSQP"):
        self.cm, self.F, self.dt, self.max_iter, self.solver = cost_model, n_steps, dt, max_iter, solver
        F = n_steps
        w = dict(zip(FEATURES, cost_model.theta / cost_model.scales))
        self.w = w
        L = np.tril(np.ones((F, F)))
        D = np.eye(F) - np.eye(F, k=-1)
        self.a, self.lat = cp.Variable(F), cp.Variable(F)
        P = {k: cp.Parameter(F) for k in ("v_off", "d_off", "j_off", "g_a", "g_w", "a_k", "w_k")}
        P["v0"] = cp.Parameter()
        P["delta"] = cp.Parameter(nonneg=True)
        self.P = P
        sv, sa, sd, sj = (np.sqrt(w[k]) for k in ("speed_gap", "acceleration", "lateral", "jerk"))
        # The weights are fixed per MPC object (they are the fitted cost), the states are Parameters.
        rho = 1e-3 + 0.05 * max(w["acceleration"], 1e-3)
        obj = (
            cp.sum_squares(sa * self.a)
            + cp.sum_squares(sj * (D @ self.a) - P["j_off"])
            + cp.sum_squares(sv * dt * (L @ self.a) + P["v_off"])
            + cp.sum_squares(sd * dt * (L @ self.lat) + P["d_off"])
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
        self.sj = sj

    def true_cost(self, u, p):
        """C(u) under the fitted cost (the SCP's merit function)."""
        return float(cost(torch.as_tensor(u, dtype=torch.float64), p, self.cm.theta, self.cm.scales, self.cm.v_limit))

    def _interaction_grad(self, u, p):
        t = torch.as_tensor(u, dtype=torch.float64).clone().requires_grad_(True)
        th = np.zeros(len(FEATURES))
        th[0] = self.cm.theta[0]
        cost(t, p, th, self.cm.scales, self.cm.v_limit).backward()
        return t.grad.numpy()

    def fallback(self, p):
        """Constant speed max(v0, 0) along the path, lateral offset held (bounds not enforced)."""
        a = np.zeros(self.F)
        if p.v0 < 0:  # a negative speed estimate is noise: stand still instead
            a[0] = -p.v0 / self.dt
        return np.stack([a, np.zeros(self.F)], -1)

    def _result(self, u, p, fallback, status, it, t0):
        ut = torch.as_tensor(u, dtype=torch.float64)
        v, s, d = (x.numpy() for x in rollout(ut, p))
        xy = _path_point(p, torch.as_tensor(s), torch.as_tensor(d)).numpy()
        return MPCResult(u, s, d, v, xy, self.true_cost(u, p), fallback, status, it, time.perf_counter() - t0)

    def optimum(self, p, u0=None):
        """Solve one problem; never raises on a bad problem (returns the flagged fallback)."""
        t0 = time.perf_counter()
        P, F = self.P, self.F
        try:
            if not (np.isfinite([p.s0, p.v0, p.d0, p.a0]).all() and np.isfinite(p.ego_xy).all()):
                raise ValueError("non-finite state")
            P["v0"].value = float(p.v0)
            P["v_off"].value = np.full(F, np.sqrt(self.w["speed_gap"]) * (p.v0 - self.cm.v_limit))
            P["d_off"].value = np.full(F, np.sqrt(self.w["lateral"]) * p.d0)
            j = np.zeros(F)
            j[0] = self.sj * p.a0
            P["j_off"].value = j
            u = np.zeros((F, 2)) if u0 is None else np.asarray(u0, dtype=np.float64)
            best, best_c = u, self.true_cost(u, p)
            delta, status, it = 2.0, "optimal", 0
            for it in range(1, self.max_iter + 1):
                g = self._interaction_grad(best, p)
                P["g_a"].value, P["g_w"].value = g[:, 0], g[:, 1]
                P["a_k"].value, P["w_k"].value = best[:, 0], best[:, 1]
                P["delta"].value = delta
                self.problem.solve(solver=self.solver, warm_start=True)
                if self.problem.status not in ("optimal", "optimal_inaccurate") or self.a.value is None:
                    if it == 1 and u0 is None:
                        raise RuntimeError(f"solver status {self.problem.status}")
                    status = self.problem.status
                    break
                cand = np.stack([self.a.value, self.lat.value], -1)
                if np.max(np.abs(cand - best)) < 1e-5:
                    break  # converged: the subproblem's optimum is the current iterate
                c = self.true_cost(cand, p)
                if c < best_c - 1e-9:
                    gain = best_c - c
                    best, best_c = cand, c
                    if gain < 1e-7 * max(1.0, abs(c)):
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
