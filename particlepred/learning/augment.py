"""Training windows as a tracker would deliver them: noisy positions through a Kalman filter.

INTERACTION's tracks are smoothed. A tracker on a real vehicle delivers positions with
decimetres of noise, filtered, and a CVAE trained on smooth histories extrapolates that jitter
(``tutorials/03_streaming_from_a_tracker.py`` measures it). :func:`tracked_histories` replaces
every history of a scene set (ego, pred, surrounding vehicles) by the output of a filterpy
constant-acceleration ``KalmanFilter`` run on the recorded positions plus Gaussian noise of a
level drawn per window, velocities included; the futures, the training targets, stay as
recorded. Each window records the tracker's reported position std (``ego_pos_std``,
``pred_pos_std``), as an :class:`~particlepred.smc.observation.Observation`'s covariance would carry it.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from particlepred.geometry.heading import velocity_heading  # the heading a tracker reports
from particlepred.scenes.dataset import SceneSet

DT = 0.2
ACCEL_VAR = 2.0  # (m/s²)² white-noise acceleration of the tracker's motion model


def _steady_state(sigma, n_settle=200):
    """Transition matrix (3, 3), steady-state gain (3,) and covariance (3, 3) of one axis of
    the tracker at noise level ``sigma``: a tracker that has run for a while, as it has by the
    time a window starts."""
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.F = np.array([[1.0, DT, 0.5 * DT * DT], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.R = np.array([[sigma**2]])
    kf.Q = Q_discrete_white_noise(3, dt=DT, var=ACCEL_VAR)
    kf.P = np.diag([sigma**2, 1.0, 4.0])
    for _ in range(n_settle):
        kf.predict()
        kf.update(np.zeros(1))
    return kf.F.copy(), kf.K[:, 0].copy(), kf.P.copy()


def tracker_pos_std(sigma):
    """The steady-state tracker's own position std per axis (what it reports as its covariance)
    at measurement noise levels ``sigma`` (array), m; 0 at level 0."""
    sigma = np.asarray(sigma, dtype=np.float64)
    out = np.zeros(sigma.shape)
    for level in np.unique(sigma[sigma > 0]):
        out[sigma == level] = math.sqrt(_steady_state(float(level))[2][0, 0])
    return out


def _track(xy, v, sigma, rng):
    """Tracker outputs for positions (W, T, 2) at noise level sigma (W,).

    Each row's tracker starts, at its first finite point, from the truth plus an error drawn
    from the steady-state covariance (its velocity too), then filters noisy measurements with
    the steady-state gain; ``v`` (W, T, 2) gives the true starting velocity. Where a position
    is NaN (the vehicle is absent) the output is NaN. Level 0 returns ``xy`` and ``v``.
    """
    W, T, _ = xy.shape
    out_xy, out_v = np.full(xy.shape, np.nan), np.full(xy.shape, np.nan)
    for level in np.unique(sigma):
        rows = np.flatnonzero(sigma == level)
        if level <= 0:
            out_xy[rows], out_v[rows] = xy[rows], v[rows]
            continue
        Fm, K, P = _steady_state(float(level))
        L = np.linalg.cholesky(P + 1e-12 * np.eye(3))
        z = xy[rows] + rng.normal(0.0, level, xy[rows].shape)
        x = np.full((len(rows), 3, 2), np.nan)  # p, v, a per axis
        for k in range(T):
            x = np.einsum("ij,wjc->wic", Fm, x)
            seen = np.isfinite(z[:, k]).all(-1)
            start = seen & ~np.isfinite(x[:, 0]).all(-1)
            if start.any():
                truth = np.stack([xy[rows][start, k], np.nan_to_num(v[rows][start, k]), np.zeros((start.sum(), 2))], 1)
                x[start] = truth + np.einsum("ij,wjc->wic", L, rng.standard_normal((start.sum(), 3, 2)))
            upd = seen & ~start
            x[upd] = x[upd] + K[None, :, None] * (z[upd, k] - x[upd, 0])[:, None, :]
            x[~seen] = np.nan  # absent: the tracker has lost it
            out_xy[rows, k], out_v[rows, k] = x[:, 0], x[:, 1]
    return out_xy, out_v


def tracked_histories(scenes, max_sigma_m, rng, levels=6, exact=False):
    """A copy of ``scenes`` whose histories are noisy tracker outputs.

    Parameters
    ----------
    scenes : SceneSet
    max_sigma_m : float
        Each window's noise level is drawn uniformly from ``levels`` values in [0, max]
        (training), or is exactly this with ``exact`` (evaluation at one noise level).
    rng : numpy.random.Generator

    Returns
    -------
    SceneSet

    Examples
    --------
    >>> import numpy as np
    >>> from particlepred.resources import embedded_scenes
    >>> rs, sc = embedded_scenes()
    >>> noisy = tracked_histories(sc, 0.1, np.random.default_rng(0))
    >>> H = sc.n_hist
    >>> bool(np.array_equal(noisy.pred_xy[:, H:], sc.pred_xy[:, H:])), bool((noisy.pred_xy[:, :H] != sc.pred_xy[:, :H]).any())
    (True, True)
    """
    if not (np.isfinite(max_sigma_m) and max_sigma_m >= 0):
        raise ValueError(f"max_sigma_m must be finite and >= 0, got {max_sigma_m!r}")
    a = {k: np.array(v) for k, v in scenes.arrays.items()}
    H, W = scenes.n_hist, scenes.n_windows
    grid = np.array([max_sigma_m]) if exact else np.linspace(0.0, max_sigma_m, levels)
    for role in ("ego", "pred"):
        sigma = rng.choice(grid, W)
        xy, v = _track(a[f"{role}_xy"][:, :H], a[f"{role}_v"][:, :H], sigma, rng)
        a[f"{role}_xy"][:, :H], a[f"{role}_v"][:, :H] = xy, v
        a[f"{role}_psi"][:, :H] = np.where(sigma[:, None] > 0, velocity_heading(v, a[f"{role}_psi"][:, :H]), a[f"{role}_psi"][:, :H])
        a[f"{role}_pos_std"] = tracker_pos_std(sigma)  # what the tracker would report
    S = a["surr_xy"]
    if S.size:
        K = S.shape[1]
        flat = S[:, :, :H].reshape(W * K, H, 2)
        # the surrounding vehicles' velocities from their points (no recorded v is kept)
        v = np.nan_to_num(np.gradient(flat, DT, axis=1))
        sig = rng.choice(grid, W * K)
        sxy, sv = _track(flat, v, sig, rng)
        a["surr_xy"][:, :, :H] = sxy.reshape(W, K, H, 2)
        psi = a["surr_psi"][:, :, :H].reshape(W * K, H)
        a["surr_psi"][:, :, :H] = np.where(sig[:, None] > 0, velocity_heading(sv, psi), psi).reshape(W, K, H)
    return SceneSet(a, scenes.meta)


def jittered_velocities(scenes, sigma_mps, rng):
    """A copy of ``scenes`` whose ego and pred history velocities carry N(0, ``sigma_mps``²) noise
    per axis and point; positions, futures and everything else stay as recorded.

    The recordings' reported velocities and positions were smoothed together, and a model that
    reads both at every history point can lean on that relation, which another source's velocities
    (a finite difference, another smoother) do not share: on validation 028–031 the stop-23 1 s
    default's ego error at 1 s goes from 0.108 to 0.234 m when the velocities are
    ``numpy.gradient`` of the positions. Training on jittered velocities takes that reliance away.

    Parameters
    ----------
    scenes : SceneSet
    sigma_mps : float
        The noise's standard deviation, m/s (>= 0).
    rng : numpy.random.Generator

    Returns
    -------
    SceneSet

    Examples
    --------
    >>> import numpy as np
    >>> from particlepred.resources import embedded_scenes
    >>> rs, sc = embedded_scenes()
    >>> j = jittered_velocities(sc, 0.1, np.random.default_rng(0))
    >>> H = sc.n_hist
    >>> bool(np.array_equal(j.pred_xy, sc.pred_xy)), round(float(np.std(j.pred_v[:, :H] - sc.pred_v[:, :H])), 1)
    (True, 0.1)
    """
    if not (np.isfinite(sigma_mps) and sigma_mps >= 0):
        raise ValueError(f"sigma_mps must be finite and >= 0, got {sigma_mps!r}")
    a = {k: np.array(v) for k, v in scenes.arrays.items()}
    H = scenes.n_hist
    for role in ("ego", "pred"):
        v = a[f"{role}_v"]
        v[:, :H] = v[:, :H] + rng.normal(0.0, sigma_mps, v[:, :H].shape)
    return SceneSet(a, scenes.meta)
