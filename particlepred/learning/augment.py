"""Training windows as a tracker would deliver them: noisy positions through a Kalman filter.

INTERACTION's tracks are smoothed. A tracker on a real vehicle delivers positions with
decimetres of noise, filtered, and a CVAE trained on smooth histories extrapolates that jitter
(``tutorials/03_streaming_from_a_tracker.py`` measures it). :func:`tracked_histories` replaces
every history of a scene set (ego, pred, surrounding vehicles) by the output of a filterpy
constant-acceleration ``KalmanFilter`` run on the recorded positions plus Gaussian noise of a
level drawn per window, velocities included; the futures, the training targets, stay as
recorded.
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from particlepred.scenes.dataset import SceneSet

DT = 0.2
ACCEL_VAR = 2.0  # (m/s²)² white-noise acceleration of the tracker's motion model


def _gains(sigma, n):
    """Transition matrix (3, 3) and the n - 1 Kalman gains (3,) of one axis: they depend on the
    noise level only, so every window with that level shares them."""
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.F = np.array([[1.0, DT, 0.5 * DT * DT], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.R = np.array([[sigma**2]])
    kf.Q = Q_discrete_white_noise(3, dt=DT, var=ACCEL_VAR)
    kf.P = np.diag([sigma**2, 1.0, 4.0])
    gains = []
    for _ in range(n - 1):
        kf.predict()
        kf.update(np.zeros(1))
        gains.append(kf.K[:, 0].copy())
    return kf.F, gains


def _track(xy, v, sigma, rng):
    """Filter noisy copies of positions (W, T, 2) with level sigma (W,), starting from the
    velocities ``v`` (W, T, 2) at the first step; returns positions and velocities (W, T, 2) as
    the tracker reports them (level 0: unchanged). NaN rows (absent vehicles) stay NaN."""
    W, T, _ = xy.shape
    out_xy, out_v = np.full(xy.shape, np.nan), np.full(xy.shape, np.nan)
    for level in np.unique(sigma):
        m = sigma == level
        if level <= 0:
            out_xy[m], out_v[m] = xy[m], v[m]
            continue
        Fm, gains = _gains(float(level), T)
        z = xy[m] + rng.normal(0.0, level, xy[m].shape)
        x = np.stack([z[:, 0], v[m][:, 0], np.zeros_like(z[:, 0])], 1)  # (w, 3, 2): p, v, a per axis
        hist_xy, hist_v = [x[:, 0]], [x[:, 1]]
        for k in range(1, T):
            x = np.einsum("ij,wjc->wic", Fm, x)
            x = x + gains[k - 1][None, :, None] * (z[:, k] - x[:, 0])[:, None, :]
            hist_xy.append(x[:, 0])
            hist_v.append(x[:, 1])
        out_xy[m], out_v[m] = np.stack(hist_xy, 1), np.stack(hist_v, 1)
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
    S = a["surr_xy"]
    if S.size:
        K = S.shape[1]
        flat = S[:, :, :H].reshape(W * K, H, 2)
        # the surrounding vehicles' velocities from their points (no recorded v is kept)
        v = np.nan_to_num(np.gradient(flat, DT, axis=1))
        sxy, _ = _track(flat, v, rng.choice(grid, W * K), rng)
        a["surr_xy"][:, :, :H] = sxy.reshape(W, K, H, 2)
    return SceneSet(a, scenes.meta)
