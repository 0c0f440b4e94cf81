"""The rational optimum: ξ_opt = argmin C over the pred's controls, given the ego's plan.

The quadratic part of C (every feature but the interaction: sums of squares of affine
functions of the controls, :data:`~particlepred.planning.features.REGISTRY`) and the bounds form
a QP whose matrix is fixed per cost: by default it is set up once on OSQP's own API and each
solve only updates the linear term and the bounds; the same QP is also kept as a cvxpy problem
in DPP form (square-rooted weights as constants, the problem's offsets as Parameters), the
readable reference. The non-convex interaction and collision terms are handled by sequential
quadratic programming: at the current iterate, their gradient and their Hessian's positive
part enter the QP (P's values are updated in place), with a tiny proximal term and a trust
region (1 to start, doubled after an accepted step, halved after a rejected one); keep the step
if the true cost fell.

Bounds, on the absolute controls: braking up to 4 m/s² (the paper's), accelerating up to
2.5 m/s², ``|lateral speed| <= 1 m/s``, v >= 0. Each box bound is widened to include the nominal's
own value where the nominal exceeds it (the KF's extrapolation of a real driver is feasible by
definition); v >= 0 is kept as it is, so a braking nominal that would reverse stops instead.

If the problem cannot be solved (infeasible, solver error), :meth:`MPC.optimum` returns the
nominal (stopped where it would reverse), flagged. It never raises mid-stream. Its ``status`` is
``"optimal"`` when the SCP converged and ``"max_iter"`` when it ran out of iterations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from particlepred.planning.cost import from_block, to_block
from particlepred.planning.features import offsets, rollout, stacked_matrices

A_MIN, A_MAX, W_MAX = -4.0, 2.5, 1.0
RHO0 = 0.1  # OSQP's initial ADMM step size (its default)


@dataclass
class MPCResult:
    """The optimum (or the fallback) of one problem."""

    u: np.ndarray  # (F, 2) deviation controls (acceleration, lateral speed)
    s: np.ndarray
    d: np.ndarray
    v: np.ndarray
    cost: float
    fallback: bool
    status: str
    iterations: int
    seconds: float
    problem: object = field(default=None, repr=False)

    @cached_property
    def xy(self):
        """The optimum in x, y (F, 2), on the problem's path (:func:`path_xy`). Computed on first
        use: the filter reads only (s, d), and three conversions a step cost about 0.1 ms."""
        return path_xy(self.problem, self.s, self.d)


def bounds(p):
    """(lo, hi) on x = (u_a, u_w) (2F,), and the lower bound of dt·cumsum(u_a) (F,) that keeps v >= 0."""
    if "bounds" not in p.cache:
        p.cache["bounds"] = _bounds(p)
    return p.cache["bounds"]


def _bounds(p):
    a, w = p.a_nom, p.w_nom
    lo = np.concatenate([np.minimum(A_MIN - a, 0.0), np.minimum(-W_MAX - w, 0.0)])
    hi = np.concatenate([np.maximum(A_MAX - a, 0.0), np.maximum(W_MAX - w, 0.0)])
    return lo, hi, -p.v_nom


class _OSQPSubproblem:
    """The SCP subproblem on OSQP's own API: P and A are fixed per MPC object, only q and the
    bounds change, so each solve is an in-place update."""

    def __init__(self, Hq, F, dt, rho):
        from scipy import sparse

        self.F, self.dt, self.rho = F, dt, rho
        n = 2 * F
        # the whole upper triangle as the pattern (explicit zeros kept), so that an SQP step can
        # add the safety terms' curvature by updating P's values in place
        iu = np.triu_indices(n)
        self.P0 = Hq + 2 * rho * np.eye(n)
        # the QP's unconstrained minimiser is -P0⁻¹ q: where it satisfies the bounds it is the
        # QP's optimum exactly, and most subproblems far from the bounds need no solver at all
        self.P0_inv = np.linalg.inv(self.P0)
        self.L = np.tril(np.ones((F, F)))
        self.P = sparse.coo_matrix((self.P0[iu], iu), shape=(n, n)).tocsc()
        self._rows, self._cols = self.P.indices.copy(), np.repeat(np.arange(n), np.diff(self.P.indptr))
        self._curved = False
        self._restart_x = None  # a restart not yet passed to the solver (see restart)
        L = np.tril(np.ones((F, F)))
        self.A = sparse.vstack([sparse.eye(2 * F), sparse.csc_matrix(np.hstack([dt * L, np.zeros((F, F))]))],
                               format="csc")
        self._setup()

    def _setup(self):
        import osqp

        n = 2 * self.F
        self.solver = osqp.OSQP()
        self.solver.setup(self.P, np.zeros(n), self.A, -np.ones(n + self.F), np.ones(n + self.F), verbose=False,
                          eps_abs=1e-7, eps_rel=1e-7, polishing=False, warm_starting=True, max_iter=20000, rho=RHO0)

    def __getstate__(self):  # an OSQP solver object cannot be pickled: rebuild it on unpickle
        return {k: v for k, v in self.__dict__.items() if k != "solver"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._setup()

    def restart(self, x):
        """Forget the last problem's solution: the solver warm-starts from ``x`` (2F,) and zero
        duals, so a problem's optimum does not depend on which problem was solved before.

        The restart reaches the solver just before its next use in :meth:`solve`: most problems
        are solved in closed form and never use it. Where one does, the solver gets the same
        calls in the same order as with an immediate restart; where none does, a restart it
        never got changes nothing (the next one overwrites its state)."""
        self._restart_x = np.array(x, dtype=np.float64)  # a copy: the caller may go on to edit its own

    def _restart_now(self):
        x, self._restart_x = self._restart_x, None
        self.solver.warm_start(x=x, y=np.zeros(3 * self.F))
        self.solver.update_settings(rho=RHO0)  # OSQP adapts its step size across solves: start it afresh

    def solve(self, q_lin, lo, hi, vlo, H_extra=None):
        n = 2 * self.F
        if H_extra is None:
            x = -self.P0_inv @ q_lin
            if (x >= lo).all() and (x <= hi).all() and (self.dt * (self.L @ x[: self.F]) >= vlo).all():
                return x, "optimal"
        if getattr(self, "_restart_x", None) is not None:  # (getattr: a solver pickled before it had one)
            self._restart_now()
        if H_extra is not None or self._curved:
            P = self.P0 if H_extra is None else self.P0 + H_extra
            self.solver.update(Px=P[self._rows, self._cols])
            self._curved = H_extra is not None
        self.solver.update(q=q_lin, l=np.concatenate([lo, vlo]), u=np.concatenate([hi, np.full(self.F, np.inf)]))
        res = self.solver.solve(raise_error=False)
        status = res.info.status
        if res.x is None or not status.startswith("solved") or not np.isfinite(res.x).all():
            return None, status
        return np.asarray(res.x[:n], dtype=np.float64), "optimal"


class _CvxpySubproblem:
    """The same subproblem as a cvxpy problem in DPP form (the readable reference)."""

    def __init__(self, names, w_quad, F, dt, rho, solver):
        import cvxpy as cp

        M = stacked_matrices(names, F, dt)
        self.F, self.solver_name, self.cp = F, solver, cp
        self.x = cp.Variable(2 * F)
        self.c = [cp.Parameter(F) for _ in range(len(M))]
        self.q, self.lo, self.hi, self.vlo = (cp.Parameter(2 * F), cp.Parameter(2 * F), cp.Parameter(2 * F),
                                              cp.Parameter(F))
        L = np.tril(np.ones((F, F)))
        # the SQP curvature of the safety terms, H = RᵀR, as ½‖R x − R x_k‖² (R a Parameter: DPP)
        self.R, self.Rx = cp.Parameter((2 * F, 2 * F)), cp.Parameter(2 * F)
        obj = sum(cp.sum_squares(np.sqrt(w) * Mk @ self.x + ck) for w, Mk, ck in zip(w_quad, M, self.c))
        obj = obj + self.q @ self.x + rho * cp.sum_squares(self.x) + 0.5 * cp.sum_squares(self.R @ self.x - self.Rx)
        cons = [self.x >= self.lo, self.x <= self.hi, dt * (L @ self.x[:F]) >= self.vlo]
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self.sqrt_w = np.sqrt(w_quad)

    def solve(self, c, q_extra, lo, hi, vlo, H_extra=None, x_k=None):
        for par, ck, sw in zip(self.c, c, self.sqrt_w):
            par.value = sw * ck
        self.q.value, self.lo.value, self.hi.value, self.vlo.value = q_extra, lo, hi, vlo
        n = 2 * self.F
        if H_extra is None:
            self.R.value, self.Rx.value = np.zeros((n, n)), np.zeros(n)
        else:  # a symmetric square root of the positive semi-definite curvature
            lam, vec = np.linalg.eigh(0.5 * (H_extra + H_extra.T))
            R = (vec * np.sqrt(np.maximum(lam, 0.0))) @ vec.T
            self.R.value, self.Rx.value = R, R @ x_k
        tol = {"eps_abs": 1e-7, "eps_rel": 1e-7} if self.solver_name == "OSQP" else {}
        self.problem.solve(solver=self.solver_name, warm_start=True, **tol)
        if self.problem.status not in ("optimal", "optimal_inaccurate") or self.x.value is None:
            return None, self.problem.status
        return np.asarray(self.x.value, dtype=np.float64), "optimal"


class MPC:
    """Sequential convex MPC under a fitted :class:`~particlepred.planning.costmodel.CostModel`.

    Parameters
    ----------
    cost_model : CostModel
    n_steps : int, optional
        Horizon in 0.2 s steps (default: the cost model's).
    max_iter : int
        SCP iterations.
    backend : {"osqp", "cvxpy"}
        ``"osqp"`` (default) solves the convex subproblems on OSQP's own API; ``"cvxpy"`` is the
        same SCP through a DPP cvxpy problem, kept as the readable reference
        (``tests/test_planning.py`` checks they agree).
    solver : str
        cvxpy solver for the ``"cvxpy"`` backend.
    tol : float
        Stop when an accepted step lowers C by less than ``tol`` · ``max(1, |C|)``.
    """

    def __init__(self, cost_model, n_steps=None, max_iter=15, backend="osqp", solver="OSQP", tol=1e-5):
        if backend not in ("osqp", "cvxpy"):
            raise ValueError(f"MPC backend must be 'osqp' or 'cvxpy', got {backend!r}")
        self.cm, self.F, self.dt = cost_model, int(n_steps or cost_model.n_steps), cost_model.dt
        self.max_iter, self.backend, self.tol = max_iter, backend, tol
        self.cost = cost_model.cost
        self.Hq = self.cost.quad_hessian(self.F, self.dt)
        # a tiny proximal weight keeps each subproblem strictly convex even where habit weights
        # sit at their floor; the trust region keeps the step local (a larger proximal term
        # only slows the SCP down: 8 iterations instead of 2 on the embedded windows)
        self.rho = 1e-6 * max(float(np.trace(self.Hq)) / (2 * self.F), 1.0)
        self.sub = (_OSQPSubproblem(self.Hq, self.F, self.dt, self.rho) if backend == "osqp" else
                    _CvxpySubproblem(self.cost.names, self.cost.w_quad, self.F, self.dt, self.rho, solver))

    def true_cost(self, u, p):
        """C(u) under the fitted cost (the SCP's merit function)."""
        return self.cost(u, p)

    def state_costs(self, s, d, p, terms="all", cutoff=None):
        """C of N futures given as absolute arc lengths and offsets (N, F) on ``p``'s path -> (N,)."""
        return self.cost.state_costs(s, d, p, terms, cutoff)

    def feasible(self, u, p, tol=1e-6):
        """Whether controls (F, 2) satisfy the bounds from ``p``'s nominal."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.F, 2) or not np.isfinite(u).all():
            return False
        return self._feasible_x(to_block(u), p, tol)

    def _feasible_x(self, x, p, tol=1e-6):
        """:meth:`feasible` of finite controls in block layout x (2F,)."""
        lo, hi, vlo = bounds(p)
        return bool((x >= lo - tol).all() and (x <= hi + tol).all()
                    and (self.dt * np.cumsum(x[: self.F]) >= vlo - tol).all())

    def _result(self, x, p, fallback, status, it, t0, cost=None):
        u = from_block(x)
        v, s, d = rollout(u, p)
        c = self.cost(u, p) if cost is None else cost
        return MPCResult(u, s, d, v, c, fallback, status, it, time.perf_counter() - t0, p)

    def _subsolve(self, x_k, g_int, p, delta, h_int=None):
        lo, hi, vlo = bounds(p)
        lo, hi = np.maximum(lo, x_k - delta), np.minimum(hi, x_k + delta)
        if (lo > hi).any():
            return None, "infeasible trust region"
        lin = g_int - 2 * self.rho * x_k
        if self.backend == "osqp":
            q = self._quad_linear(p) + lin
            if h_int is not None:  # SQP: the safety terms' (convexified) curvature around x_k
                q = q - h_int @ x_k
            return self.sub.solve(q, lo, hi, vlo, h_int)
        # cvxpy: rho ||x||^2 - 2 rho x_k.x == rho ||x - x_k||^2 up to a constant
        return self.sub.solve(offsets(self.cost.names, p), lin, lo, hi, vlo, h_int, x_k)

    def _quad_linear(self, p):
        """The quadratic part's linear term 2 Σ_k w_k M_kᵀ c_k (2F,) on ``p``: the same at every
        SCP iterate, so made once per problem (and cost: a problem may meet several)."""
        key = ("quad_linear", self.cost.names, self.cost.w_quad.tobytes())
        if key not in p.cache:
            M = stacked_matrices(self.cost.names, p.n, p.dt)
            p.cache[key] = 2 * np.einsum("k,kti,kt->i", self.cost.w_quad, M, offsets(self.cost.names, p))
        return p.cache[key]

    def optimum(self, p, u0=None):
        """Solve one problem; never raises on a bad problem (returns the flagged nominal).

        ``u0`` (F, 2) warm-starts the SCP, e.g. the previous step's optimum shifted by one step.
        """
        t0 = time.perf_counter()
        try:
            if not (np.isfinite([p.s0, p.v0, p.d0, p.v_des]).all() and np.isfinite(p.s_nom).all()
                    and np.isfinite(p.d_nom).all() and np.isfinite(p.ego_xy).all()):
                raise ValueError("non-finite state or plan")
            x = np.zeros(2 * self.F) if u0 is None or not self.feasible(u0, p) else to_block(u0)
            if self.backend == "osqp":
                self.sub.restart(x)
            best = x
            best_c, best_g, best_h = self._cost_grad(best, p)
            best_ok = bool(np.isfinite(best).all()) and self._feasible_x(best, p)
            delta, status, it, converged = 1.0, "max_iter", 0, False
            for it in range(1, self.max_iter + 1):
                cand, st = self._subsolve(best, best_g, p, delta, best_h)
                if cand is None and not best_ok and delta < 10.0:
                    delta = 10.0  # an infeasible start (a nominal that would reverse): reach further
                    cand, st = self._subsolve(best, best_g, p, delta, best_h)
                if cand is None:
                    if not best_ok:
                        raise RuntimeError(f"solver status {st}")
                    status = st
                    break
                step = np.max(np.abs(cand - best))
                if step < 1e-6:
                    converged = True  # the subproblem's optimum is the current iterate
                    break
                c, g, h = self._cost_grad(cand, p)
                if c < best_c - 1e-12 or not best_ok:
                    gain = best_c - c
                    best, best_c, best_g, best_h, best_ok = cand, c, g, h, True
                    # small gain with room left in the trust region: converged; a step cut short
                    # by the region says nothing about convergence
                    if 0 <= gain < self.tol * max(1.0, abs(c)) and step < 0.99 * delta:
                        converged = True
                        break
                    delta = min(2.0 * delta, 10.0)  # the model was good: trust it further
                else:
                    delta *= 0.5
                    if delta < 1e-4:
                        converged = True
                        break
            if converged:
                status = "optimal"
            return self._result(best, p, False, status, it, t0, best_c)
        except Exception as exc:  # solver failure, bad input: the documented fallback
            return self._result(self.fallback(p), p, True, f"fallback: {type(exc).__name__}: {exc}", 0, t0)

    def fallback(self, p):
        """The nominal, but stopping where its speed would turn negative: x (2F,)."""
        F, dt = self.F, self.dt
        x = np.zeros(2 * F)
        v = p.v_nom
        if np.isfinite(v).all() and (v < 0).any():
            # the speed deviation that holds v at max(v_nom, 0): δa = Δ(max(v, 0) − v) / dt
            dv = np.maximum(v, 0.0) - v
            x[:F] = np.diff(dv, prepend=0.0) / dt
        return x

    def _cost_grad(self, x, p):
        """(C(x), ∂ safety terms / ∂x, their curvature or None): the quadratic part's gradient is
        the QP's own. The safety terms' Hessian, projected to its positive part, makes each
        subproblem an SQP step (Newton-like where the collision term's steep wall dominates: 6
        iterations to SLSQP's optimum on a parked-ego problem where linearising alone stopped 1 %
        above it after 15); it is used only while the footprints overlap (the collision term above
        1e-6), elsewhere the interaction is linearised."""
        cq = self.cost.quad_value(x, p)
        w = self.cost.w_nl
        if not w.any():
            return cq, np.zeros_like(x), None
        v, g, _ = self.cost.nonlinear(x, p)
        ci, gi = float(w @ v), w @ g
        if w[1] * v[1] < 1e-6:  # no penetration: the interaction's mild curvature is linearised away
            return cq + ci, gi, None
        from particlepred.planning.irl import positive_part

        hi = np.einsum("m,mij->ij", w, self.cost.nonlinear(x, p, hessian=True)[2])
        return cq + ci, gi, positive_part(hi) if np.isfinite(hi).all() else None


def path_xy(p, s, d):
    """Cartesian points (..., 2) of absolute arc lengths and offsets (...) on ``p``'s path, with the
    kernels' interpolation (end segments extended, heading included)."""
    s, d = np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64)
    S, P, TH = p.path_s, p.path_xy, p.path_heading
    # minimum/maximum: np.clip's argument handling costs more than the clipping, for the same integers
    i = np.minimum(np.maximum(np.searchsorted(S, s) - 1, 0), len(S) - 2)
    q = (s - S[i]) / (S[i + 1] - S[i])
    ang = TH[i] + q * (TH[i + 1] - TH[i])
    # each coordinate on its own: the same arithmetic as the stacked (..., 2) form, in fewer numpy calls
    x, y = (P[i, k] + q * (P[i + 1, k] - P[i, k]) + d * nk for k, nk in ((0, -np.sin(ang)), (1, np.cos(ang))))
    out = np.empty(x.shape + (2,))
    out[..., 0], out[..., 1] = x, y
    return out


def scipy_optimum(mpc, p, u0=None):
    """The same problem solved by scipy's SLSQP on the full non-linear cost (a reference)."""
    from scipy.optimize import minimize

    F, dt = mpc.F, mpc.dt
    L = np.tril(np.ones((F, F)))
    lo, hi, vlo = bounds(p)

    def f(x):
        return mpc.cost.value_and_grad(x, p)

    cons = [{"type": "ineq", "fun": lambda x: dt * L @ x[:F] - vlo,
             "jac": lambda x: np.hstack([dt * L, np.zeros((F, F))])}]
    x0 = np.zeros(2 * F) if u0 is None else to_block(u0)
    res = minimize(f, x0, jac=True, method="SLSQP", bounds=list(zip(lo, hi)), constraints=cons,
                   options={"maxiter": 300, "ftol": 1e-12})
    return from_block(res.x), float(res.fun)
