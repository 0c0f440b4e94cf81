"""The rational driver's planning problem, its linear rollout and the named cost features.

The pred's controls are *deviations* from a nominal trajectory, ``u = (δa_t, δw_t)`` for
t = 1..F: the longitudinal acceleration along its reference path and the lateral speed, each
minus what the nominal does. The nominal is the driver keeping its state: the constant-
acceleration Kalman filter the CVAE's prior uses (:mod:`particlepred.kinematics`), expressed
in the path frame (:mod:`particlepred.planning.demos` builds it). The rollout is linear,

    s = s_nom + dt² · T u_a,    d = d_nom + dt · L u_w,

with L the lower-triangular ones matrix and T_tj = t − j + 1 for j <= t (semi-implicit Euler),
so a recorded future is reproduced exactly by its controls (:func:`controls_from_states`) and a
Gaussian over u is a Gaussian over (s, d).

Features per step (the registry :data:`REGISTRY`; C = Σ_k θ_k / scale_k Σ_t φ_k,t):

- ``interaction``: Σ_{i,j} exp(−gap_ij / 1 m) over the 3 × 3 circle pairs of the two
  vehicles' three-circle footprints (gap_ij the distance of two circle centres minus the two
  radii): a smooth soft-min of the footprint gap, near 1 when they touch, ~0 apart. (The
  distance of the vehicles' centres would call two cars bumper to bumper 2 m apart.) The one
  non-quadratic features; its value and its derivatives come from one numba kernel
  (:mod:`particlepred.planning._kernels`).
- ``collision``: Σ_{i,j} b(gap_ij)², b the penetration depth smoothed over 5 cm. The recorded
  futures never overlap (closest gap 0.28 m), so its weight cannot be learned from them: it
  is a constraint written as a penalty, set by hand (:data:`particlepred.planning.fit.COLLISION_WEIGHT`)
  and held out of the fit. Without it the fitted interaction (about 2.6 nats per step at
  contact) lets the optimum drive into a parked car rather than brake.
- ``speed_gap``: (v_t − v_des)², v_des the driver's own desired speed from its history.
- ``accel_change``: δa_t², the acceleration's departure from the nominal (acceleration
  persistence; a² would pull every driver's current acceleration to 0 at once).
- ``jerk``: (δa_t − δa_{t−1})², δa_0 = 0: deviations build up smoothly.
- ``snap``: (δa_t − 2δa_{t−1} + δa_{t−2})², zero before t = 1: a deviation that has started
  goes on (the KF's acceleration is uncertain, and its error persists).
- ``lateral_rate_change``: δw_t², the lateral speed's departure from the nominal (offset
  persistence: drivers keep their lateral drift instead of snapping to the path).
- ``lateral_accel``, ``lateral_jerk``: the first and second differences of δw, the lateral
  counterparts of ``jerk`` and ``snap``.
- ``lateral``: d_t², the pull toward the route's reference path.

The max-ent model with these features is a structured Gaussian over the deviations (exactly,
when the interaction is negligible): the fit chooses how each kind of deviation is allowed to
grow with the horizon. On the validation recordings, 1 s: the held-out log-likelihood of the
future positions per demonstration is 26.7 without ``snap``, ``lateral_accel`` and
``lateral_jerk``, 31.1 with ``lateral_accel``, 36.3 adding ``lateral_jerk`` and 38.1 adding
``snap``; without ``lateral_rate_change`` (the old model's only lateral term was d²) it falls
from 26.7 to 13.3 and the optimum's 1 s error rises from 0.24 to 0.60 m.

Every quadratic feature is the square of an affine function of the controls, r = M x + c with
x = (δa_1..F, δw_1..F): M depends on the horizon only, c on the problem. That one definition
serves every backend: the cost, its gradient and exact Hessian (the IRL fit), the OSQP and
cvxpy MPC and the weighting of N particles all read M and c from here, by feature name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

GAP_SCALE_M = 1.0


@dataclass
class PlanProblem:
    """One pred vehicle's planning problem, given the ego's plan.

    Attributes
    ----------
    path_xy, path_s, path_heading : ndarray
        The pred's reference path (vertices (M, 2), arc length (M,), heading (M,)).
    s0, d0, v0 : float
        Current arc length, lateral offset and speed along the path (from the KF).
    s_nom, d_nom : ndarray, shape (F,)
        The nominal (state-keeping) future, absolute arc length and offset.
    v_des : float
        The driver's desired speed, m/s.
    ego_xy : ndarray, shape (F, 2)
        The ego's planned (or recorded) future positions.
    r_sum : float
        Sum of the two footprint radii, m.
    dt : float
    pred_offsets : ndarray (I,)
        The pred's circle centres along its heading, m (default: its centre only).
    ego_circles : ndarray (F, J, 2), optional
        The ego's circle centres per step (default: ``ego_xy``, one circle).
    """

    path_xy: np.ndarray
    path_s: np.ndarray
    path_heading: np.ndarray
    s0: float
    d0: float
    v0: float
    s_nom: np.ndarray
    d_nom: np.ndarray
    v_des: float
    ego_xy: np.ndarray
    r_sum: float
    dt: float = 0.2
    pred_offsets: np.ndarray = field(default_factory=lambda: np.zeros(1))
    ego_circles: np.ndarray | None = None
    cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.ego_circles is None:
            self.ego_circles = np.asarray(self.ego_xy, dtype=np.float64)[:, None, :]

    @property
    def n(self):
        return len(self.s_nom)

    def _cached(self, key, fn):
        if key not in self.cache:
            self.cache[key] = fn()
        return self.cache[key]

    @property
    def v_nom(self):
        """Nominal speed along the path (F,)."""
        return self._cached("v_nom", lambda: _diff_from(self.s0, self.s_nom) / self.dt)

    @property
    def w_nom(self):
        """Nominal lateral speed (F,)."""
        return self._cached("w_nom", lambda: _diff_from(self.d0, self.d_nom) / self.dt)

    @property
    def a_nom(self):
        """Nominal acceleration along the path (F,)."""
        return self._cached("a_nom", lambda: _diff_from(self.v0, self.v_nom) / self.dt)


def _diff_from(first, a):
    """``np.diff(a, prepend=first)``: for a float ``first`` and a float64 1-D ``a`` (every
    problem's), the same subtractions without np.diff's argument handling (about 5 µs a call,
    nine calls a filter step)."""
    a = np.asarray(a)
    if not isinstance(first, float) or a.ndim != 1 or not len(a) or a.dtype != np.float64:
        return np.diff(a, prepend=first)
    out = np.empty(len(a))
    out[0] = a[0] - first
    np.subtract(a[1:], a[:-1], out=out[1:])
    return out


@lru_cache(maxsize=64)
def rollout_matrices(F, dt):
    """(Bs (F, F), Bd (F, F)): s − s_nom = Bs u_a, d − d_nom = Bd u_w (read-only)."""
    j = np.arange(F)
    T = np.where(j[:, None] >= j[None, :], j[:, None] - j[None, :] + 1, 0).astype(np.float64)
    Bs, Bd = dt * dt * T, dt * np.tril(np.ones((F, F)))
    Bs.flags.writeable = Bd.flags.writeable = False
    return Bs, Bd


def rollout(u, p):
    """Controls (..., F, 2) -> speed, arc length and lateral offset along ``p``'s path, each (..., F)."""
    u = np.asarray(u, dtype=np.float64)
    Bs, Bd = rollout_matrices(p.n, p.dt)
    s = p.s_nom + u[..., 0] @ Bs.T
    d = p.d_nom + u[..., 1] @ Bd.T
    v = p.v_nom + p.dt * np.cumsum(u[..., 0], -1)
    return v, s, d


def controls_from_states(p, s, d):
    """Controls (..., F, 2) that reproduce absolute arc lengths and offsets (..., F) under :func:`rollout`."""
    ds = (np.asarray(s, dtype=np.float64) - p.s_nom) / p.dt
    dv = np.diff(ds, axis=-1, prepend=0.0)
    ua = np.diff(dv, axis=-1, prepend=0.0) / p.dt
    uw = np.diff((np.asarray(d, dtype=np.float64) - p.d_nom) / p.dt, axis=-1, prepend=0.0)
    return np.stack([ua, uw], -1)


# -- the registry of quadratic features: r_t = (M x + c)_t, x = (u_a, u_w) -----------------------

def _zeros(F):
    return np.zeros((F, 2 * F))


def _speed_gap_M(F, dt):
    M = _zeros(F)
    M[:, :F] = dt * np.tril(np.ones((F, F)))
    return M


def _accel_M(F, dt):
    M = _zeros(F)
    M[:, :F] = np.eye(F)
    return M


def _jerk_M(F, dt):
    M = _zeros(F)
    M[:, :F] = np.eye(F) - np.eye(F, k=-1)
    return M


def _lat_rate_M(F, dt):
    M = _zeros(F)
    M[:, F:] = np.eye(F)
    return M


def _lat_accel_M(F, dt):
    M = _zeros(F)
    M[:, F:] = np.eye(F) - np.eye(F, k=-1)
    return M


def _second_difference(F):
    # (x_t - 2 x_{t-1} + x_{t-2}) with x_0 = x_{-1} = 0: a change of the deviation's rate
    return np.eye(F) - 2 * np.eye(F, k=-1) + np.eye(F, k=-2)


def _lat_jerk_M(F, dt):
    M = _zeros(F)
    M[:, F:] = _second_difference(F)
    return M


def _snap_M(F, dt):
    M = _zeros(F)
    M[:, :F] = _second_difference(F)
    return M


def _lateral_M(F, dt):
    M = _zeros(F)
    M[:, F:] = rollout_matrices(F, dt)[1]
    return M


@dataclass(frozen=True)
class QuadraticFeature:
    """φ_t = r_t², r = M(F, dt) x + c(problem)."""

    name: str
    matrix: object  # (F, dt) -> (F, 2F)
    offset: object  # PlanProblem -> (F,)
    doc: str


QUADRATIC = (
    QuadraticFeature("speed_gap", _speed_gap_M, lambda p: p.v_nom - p.v_des, "(v_t - v_des)^2"),
    QuadraticFeature("accel_change", _accel_M, lambda p: np.zeros(p.n), "δa_t^2"),
    QuadraticFeature("jerk", _jerk_M, lambda p: np.zeros(p.n), "(δa_t - δa_{t-1})^2"),
    QuadraticFeature("snap", _snap_M, lambda p: np.zeros(p.n), "(δa_t - 2 δa_{t-1} + δa_{t-2})^2"),
    QuadraticFeature("lateral_rate_change", _lat_rate_M, lambda p: np.zeros(p.n), "δw_t^2"),
    QuadraticFeature("lateral_accel", _lat_accel_M, lambda p: np.zeros(p.n), "(δw_t - δw_{t-1})^2"),
    QuadraticFeature("lateral_jerk", _lat_jerk_M, lambda p: np.zeros(p.n), "(δw_t - 2 δw_{t-1} + δw_{t-2})^2"),
    QuadraticFeature("lateral", _lateral_M, lambda p: p.d_nom, "d_t^2"),
)
NONLINEAR = ("interaction", "collision")  # from the numba kernel, in this order
REGISTRY = {**{k: None for k in NONLINEAR}, **{f.name: f for f in QUADRATIC}}
ALL_FEATURES = tuple(REGISTRY)


@lru_cache(maxsize=256)
def stacked_matrices(names, F, dt):
    """The quadratic features among ``names``, their M stacked: (K_q, F, 2F), read-only."""
    quad = [REGISTRY[k].matrix(F, dt) for k in names if k not in NONLINEAR]
    M = np.stack(quad) if quad else np.zeros((0, F, 2 * F))
    M.flags.writeable = False
    return M


def offsets(names, p):
    """c of the quadratic features among ``names`` for problem ``p``: (K_q, F)."""
    key = ("offsets", names)
    if key not in p.cache:
        p.cache[key] = np.array([REGISTRY[k].offset(p) for k in names if k not in NONLINEAR]).reshape(-1, p.n)
    return p.cache[key]


def check_names(names):
    """Refuse unknown or repeated feature names (a cost file naming a feature this version lacks)."""
    bad = [k for k in names if k not in REGISTRY]
    if bad or len(set(names)) != len(names) or not names:
        raise ValueError(f"features must be distinct names from {ALL_FEATURES}, got {list(names)}")
    return tuple(names)
