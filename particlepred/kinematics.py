"""The constant-acceleration Kalman filter shared by the learned model, the planning model and
the baselines: filterpy's :class:`~filterpy.kalman.KalmanFilter` with a constant-acceleration
model per axis.

All windows share the matrices, the initial covariance and the measurement times, so they share
the gain sequence too: filterpy runs once to produce it, and the same predict/update equations
are then applied to every window at once (``tests/test_baselines.py`` checks the result against
a plain per-window filterpy loop). :func:`kf_state` gives the filtered state at the last history
point, from which both the CVAE's prior (:func:`kf_ca`) and the rational driver's nominal
trajectory (:mod:`particlepred.planning.demos`) start.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KFConfig:
    """Noise of the constant-acceleration KF: white-noise jerk ``q`` (m^2/s^5), position noise ``r`` (m)."""

    q: float = 1.0
    r: float = 0.05
    p_vel: float = 1.0
    p_acc: float = 4.0
    dt: float = 0.2


def _kalman(cfg):
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=6, dim_z=2)
    f1 = np.array([[1.0, cfg.dt, 0.5 * cfg.dt**2], [0.0, 1.0, cfg.dt], [0.0, 0.0, 1.0]])
    kf.F = np.kron(np.eye(2), f1)  # state (x, vx, ax, y, vy, ay)
    kf.H = np.zeros((2, 6))
    kf.H[0, 0] = kf.H[1, 3] = 1.0
    kf.Q = Q_discrete_white_noise(dim=3, dt=cfg.dt, var=cfg.q, block_size=2)
    kf.R = np.eye(2) * cfg.r**2
    kf.P = np.diag([cfg.r**2, cfg.p_vel, cfg.p_acc] * 2)
    return kf


def kf_gains(cfg, n_obs):
    """Gain after each of ``n_obs`` updates (the first observation initialises the state)."""
    kf = _kalman(cfg)
    gains = []
    for k in range(1, n_obs):
        kf.predict()
        kf.update(np.zeros(2))
        gains.append(kf.K.copy())
    return kf, gains


_GAINS = {}


def _cached_gains(cfg, n_obs):
    # the gains depend on (cfg, n_obs) only: the filter asks for the same ones every step
    key = (cfg, n_obs)
    if key not in _GAINS:
        kf, gains = kf_gains(cfg, n_obs)
        _GAINS[key] = (kf.F.copy(), kf.H.copy(), [g.copy() for g in gains])
    return _GAINS[key]


def kf_ca(hist_xy, v_first, n_future, cfg=KFConfig(), max_curvature=None):
    """Filter each history with the CA Kalman filter and extrapolate it.

    Parameters
    ----------
    hist_xy : ndarray, shape (W, H, 2)
    v_first : ndarray, shape (W, 2)
        Velocity at the first history point (initial state; acceleration starts at 0).
    n_future : int
    max_curvature : float, optional
        Bound the filtered state's turn first (:func:`bound_turn`); None, the KF-CA baseline,
        extrapolates the state as filtered.

    Returns
    -------
    ndarray, shape (W, F, 2)

    Examples
    --------
    >>> t = 0.2 * np.arange(6)
    >>> hist = np.stack([np.column_stack([3 * t, 0 * t])])
    >>> out = kf_ca(hist, np.array([[3.0, 0.0]]), 5)  # 3 m/s for 1 s, then 1 s more
    >>> np.round(out[0, -1], 2).tolist()
    [6.0, 0.0]
    """
    F, Hm, _ = _cached_gains(cfg, hist_xy.shape[1])
    x = kf_state(hist_xy, v_first, cfg)
    if max_curvature is not None:
        x = bound_turn(x, max_curvature)
    out = np.empty((len(x), n_future, 2))
    for k in range(n_future):
        x = x @ F.T
        out[:, k] = x @ Hm.T
    return out


def kf_state(hist_xy, v_first, cfg=KFConfig()):
    """Filtered state at the last history point, (W, 6) as (x, vx, ax, y, vy, ay).

    Parameters
    ----------
    hist_xy : ndarray, shape (W, H, 2)
    v_first : ndarray, shape (W, 2)
        Velocity at the first history point (acceleration starts at 0).
    cfg : KFConfig

    Examples
    --------
    >>> t = 0.2 * np.arange(6)
    >>> x = kf_state(np.stack([np.column_stack([3 * t, 0 * t])]), np.array([[3.0, 0.0]]))
    >>> (np.round(x[0, :3], 3) + 0.0).tolist()  # at x = 3 m, 3 m/s, no acceleration
    [3.0, 3.0, 0.0]
    """
    W, H, _ = hist_xy.shape
    F, Hm, gains = _cached_gains(cfg, H)
    x = np.zeros((W, 6))
    x[:, 0], x[:, 3] = hist_xy[:, 0, 0], hist_xy[:, 0, 1]
    x[:, 1], x[:, 4] = v_first[:, 0], v_first[:, 1]
    for k in range(1, H):
        x = x @ F.T
        x = x + (hist_xy[:, k] - x @ Hm.T) @ gains[k - 1].T
    return x


TURN_MIN_SPEED = 0.5
"""m/s: below it :func:`bound_turn` leaves a state as it is (the direction of travel, and so
what is "across" it, is not yet settled)."""


def bound_turn(state, max_curvature, min_speed=TURN_MIN_SPEED):
    """KF states (W, 6) whose acceleration across the velocity is at most ``max_curvature``·v².

    A car's path curves no tighter than its turning radius allows, so the lateral acceleration of a
    moving car is v²κ with |κ| ≤ κ_max. The KF's acceleration comes from second differences of
    six positions; on a vehicle pulling away from a standstill it can point far across the
    motion (on the test recording vehicle_tracks_032, track 102 at 2.4 m/s: 5.1 m/s² across, a
    1 m turning radius), and a constant-acceleration extrapolation of it then swerves metres off
    within a second. The component across the velocity is clipped to ±κ_max v² where the speed
    is at least ``min_speed``; the component along it, and every state already within the
    bound, are left bit for bit as they were.

    Examples
    --------
    >>> x = np.array([[0.0, 2.0, 0.0, 0.0, 0.0, 5.0]])  # 2 m/s along x, 5 m/s² across
    >>> bound_turn(x, 0.2)[0, [2, 5]].tolist()  # 0.2 · 2² = 0.8 m/s² across
    [0.0, 0.8]
    """
    if not (np.isfinite(max_curvature) and 0.0 < max_curvature <= 10.0):
        raise ValueError(f"max_curvature must be a curvature in (0, 10] 1/m, got {max_curvature!r}")
    x = np.asarray(state, dtype=np.float64)
    v, acc = x[:, [1, 4]], x[:, [2, 5]]
    speed = np.hypot(v[:, 0], v[:, 1])
    t = v / np.maximum(speed, 1e-12)[:, None]
    n = np.stack([-t[:, 1], t[:, 0]], -1)
    along, across = (acc * t).sum(-1), (acc * n).sum(-1)
    lim = max_curvature * speed**2
    fix = (speed >= min_speed) & (np.abs(across) > lim)
    if not fix.any():
        return x
    out = x.copy()
    bounded = along[fix, None] * t[fix] + (np.sign(across[fix]) * lim[fix])[:, None] * n[fix]
    out[fix, 2], out[fix, 5] = bounded[:, 0], bounded[:, 1]
    return out


def tune_kf(hist_xy, v_first, fut_xy, grid_q=(0.3, 1.0, 3.0, 10.0, 30.0, 100.0), grid_r=(0.005, 0.01, 0.02, 0.05, 0.1, 0.2)):
    """Grid search of (q, r) minimising the mean squared error over the future steps.

    Tune on training windows only. Returns the best :class:`KFConfig` and the grid of errors.
    """
    best, table = None, {}
    for q in grid_q:
        for r in grid_r:
            cfg = KFConfig(q=q, r=r)
            err = np.mean(np.sum((kf_ca(hist_xy, v_first, fut_xy.shape[1], cfg) - fut_xy) ** 2, axis=-1))
            table[(q, r)] = float(err)
            if best is None or err < table[(best.q, best.r)]:
                best = cfg
    return best, table


MAX_CURVATURE = 0.2
"""1/m: a car's tightest turning circle is about 5 m in radius (FT's tightest driven curvature,
the 99th percentile of the pred's KF state on the training windows, is 0.094 1/m)."""


def ctra(state, n_future, dt=0.2):
    """Constant turn rate and acceleration from KF states: (W, 6) -> positions (W, F, 2).

    The KF-CA extrapolation holds the acceleration *vector* fixed in x, y. On a curve most of
    that vector is the centripetal v²κ, which turns with the vehicle: held fixed, it bends the
    extrapolation off the curve by an amount that grows with v²κ. Here the same state is read
    as a speed v, heading θ, tangential acceleration a = a·v̂ and turn rate ω = (v × a) / v²,
    and v and θ evolve linearly (the closed form of the CTRA model; where |ω| < 1e-4 rad/s its
    expansion to first order in ω, an error of O(ω²)). A vehicle that would reverse stops
    instead. The path's curvature ω / v is capped at :data:`MAX_CURVATURE`: at a crawl the
    KF's acceleration noise would otherwise read as a turn on the spot. A vehicle at rest takes
    its heading from its acceleration.

    Parameters
    ----------
    state : array (W, 6)
        (x, vx, ax, y, vy, ay) per row, as :func:`kf_state` gives it.
    n_future : int
    dt : float

    Examples
    --------
    >>> s = np.array([[0.0, 5.0, 0.0, 0.0, 0.0, 5.0]])  # 5 m/s east, 5 m/s² to its left
    >>> p = ctra(s, 5)  # a circle of radius v²/a = 5 m about (0, 5)
    >>> bool(np.allclose(np.hypot(p[0, :, 0], p[0, :, 1] - 5.0), 5.0))
    True
    """
    x = np.asarray(state, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 6:
        raise ValueError(f"ctra: states must have shape (W, 6) as (x, vx, ax, y, vy, ay), got {x.shape}")
    vel, acc = x[:, [1, 4]], x[:, [2, 5]]
    v0 = np.hypot(vel[:, 0], vel[:, 1])
    moving = v0 > 1e-6
    vs = np.where(moving, v0, 1.0)
    th0 = np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), np.arctan2(acc[:, 1], acc[:, 0]))
    a = np.where(moving, (acc * vel).sum(1) / vs, np.hypot(acc[:, 0], acc[:, 1]))
    om = np.where(moving, (vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0]) / vs**2, 0.0)
    om = np.clip(om, -MAX_CURVATURE * v0, MAX_CURVATURE * v0)
    T = dt * np.arange(1, n_future + 1)[None]  # (1, F)
    t_stop = np.where(a < 0, -v0 / np.where(a < 0, a, -1.0), np.inf)[:, None]
    T = np.minimum(T, t_stop)
    v0, th0, a, om = (c[:, None] for c in (v0, th0, a, om))
    small = np.abs(om) < 1e-4
    w = np.where(small, 1.0, om)
    th, v = th0 + om * T, v0 + a * T
    # closed form: ∫ v(t) (cos θ(t), sin θ(t)) dt with v, θ linear in t
    cx = (v * w * np.sin(th) + a * np.cos(th) - v0 * w * np.sin(th0) - a * np.cos(th0)) / w**2
    cy = (-v * w * np.cos(th) + a * np.sin(th) + v0 * w * np.cos(th0) - a * np.sin(th0)) / w**2
    # small ω: the along-heading distance and the first-order sideways drift ω ∫ v t dt
    along = v0 * T + 0.5 * a * T**2
    side = om * (0.5 * v0 * T**2 + a * T**3 / 3.0)
    sx = along * np.cos(th0) - side * np.sin(th0)
    sy = along * np.sin(th0) + side * np.cos(th0)
    dx, dy = np.where(small, sx, cx), np.where(small, sy, cy)
    return np.stack([x[:, [0]] + dx, x[:, [3]] + dy], -1)


def kf_ctra(hist_xy, v_first, n_future, cfg=KFConfig()):
    """:func:`ctra` from the KF's filtered state at the last history point (:func:`kf_state`)."""
    return ctra(kf_state(hist_xy, v_first, cfg), n_future, cfg.dt)
