"""Route posterior from a short history: DTW against each candidate path (paper step (i)).

    p(route | history) ∝ prior(route) · exp(-DTW(query, path) / tau)

over the candidate routes, those that contain the whole history (every point within
:data:`~particlepred.geometry.routeset.CONSISTENT_D_M` laterally). DTW is the open-ended,
asymmetric variant of :func:`particlepred.geometry._kernels.subsequence_dtw`: the mean
distance of the history to the path along a monotone alignment. The prior (route frequencies in
training) breaks the ties DTW cannot: routes that only diverge ahead of the vehicle look the
same from its history. ``tau`` is fitted by maximum likelihood on training histories
(:func:`fit_tau`).

The query is the history followed by ``routeset.extrapolate_steps`` points of a constant
speed, constant turn-rate extrapolation of it (:func:`query`). Where routes split (a ring exit)
the history alone barely differs between them, but the way the vehicle is turning does: a car
that keeps the ring's turn rate stays on the ring path, one straightening towards an exit
leaves it. The extrapolation uses nothing but the history; its length was chosen on the
validation recordings (FT 028-031).
"""

from __future__ import annotations

import numpy as np

WINDOW_MARGIN_M = 5.0
MOVING_M = 0.2
"""Per-step displacement (m) below which the heading of a history is noise: no turn rate."""


def query(hist_xy, n_ext):
    """The history (T, 2) followed by ``n_ext`` constant-speed, constant-turn-rate points.

    Speed and heading come from the last displacement, the turn rate from the mean heading
    change over the last two displacements (zero when the vehicle barely moves).

    Examples
    --------
    >>> q = query(np.column_stack([np.arange(6.0), np.zeros(6)]), 3)
    >>> q[-3:].tolist()
    [[6.0, 0.0], [7.0, 0.0], [8.0, 0.0]]
    """
    h = np.asarray(hist_xy, dtype=np.float64)
    if n_ext <= 0 or len(h) < 3:
        return h
    step = np.diff(h, axis=0)
    dist = np.hypot(*step.T)
    heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    moving = dist[-1] > MOVING_M and dist[-2] > MOVING_M
    rate = np.mean(np.diff(heading[-3:])) if moving else 0.0
    angles = heading[-1] + rate * np.arange(1, n_ext + 1)
    ext = h[-1] + dist[-1] * np.cumsum(np.column_stack([np.cos(angles), np.sin(angles)]), axis=0)
    return np.vstack([h, ext])


def dtw_distances(routeset, hist_xy, candidates=None):
    """DTW distance (m) of one history (T, 2) to every route; inf for non-candidates."""
    from particlepred.geometry import _kernels

    hist = np.ascontiguousarray(hist_xy, dtype=np.float64)
    if not np.isfinite(hist).all():
        raise ValueError("route posterior: the history has NaN or inf positions")
    R = len(routeset)
    cand = np.ones(R, bool) if candidates is None else np.asarray(candidates, bool)
    # each candidate: DTW against its vertices within WINDOW_MARGIN_M of the history's span
    return _kernels.windowed_dtw_all(*routeset.packed, hist, cand, WINDOW_MARGIN_M)


def _log_posterior(dtw, prior, tau):
    with np.errstate(divide="ignore"):
        logit = np.where(np.isfinite(dtw), np.log(prior) - dtw / tau, -np.inf)
    m = logit.max(axis=-1, keepdims=True)
    return logit - m - np.log(np.exp(logit - m).sum(axis=-1, keepdims=True))


def route_posterior(routeset, hist_xy):
    """Posterior over the routes of ``routeset`` given one history.

    Parameters
    ----------
    routeset : RouteSet
    hist_xy : ndarray, shape (T, 2)
        The vehicle's recent positions, oldest first (1 s at 5 Hz: T = 6).

    Returns
    -------
    probs : ndarray, shape (R,)
        Zero outside the candidates.
    on_route : bool
        False when no route contains the history; the posterior then falls back to DTW over
        all routes, so the caller still gets a usable answer and a flag.

    Examples
    --------
    >>> from particlepred.geometry.refpath import ReferencePath
    >>> from particlepred.geometry.routeset import RouteSet
    >>> x = np.linspace(0, 60, 121)
    >>> a = ReferencePath(np.column_stack([x, np.zeros_like(x)]), name="straight")
    >>> b = ReferencePath(np.column_stack([x, 0.02 * x**2]), name="curving")
    >>> rs = RouteSet("toy", (a, b), tau=0.5)
    >>> p, ok = route_posterior(rs, np.column_stack([np.arange(30.0, 42.0, 2), np.zeros(6)]))
    >>> bool(p[0] > 0.99), ok
    (True, True)
    """
    hist = np.asarray(hist_xy, dtype=np.float64)
    cand = routeset.consistent(hist[None])[0]
    on_route = bool(cand.any())
    dtw = dtw_distances(routeset, query(hist, routeset.extrapolate_steps), cand if on_route else None)
    return np.exp(_log_posterior(dtw, routeset.prior, routeset.tau)), on_route


def fit_tau(routeset, histories, truth, bounds=(0.01, 20.0)):
    """Maximum-likelihood DTW temperature.

    Parameters
    ----------
    histories : list of ndarray (T, 2)
        Training histories.
    truth : ndarray of bool, shape (len(histories), R)
        The routes each vehicle actually drove (its full-track route set).

    Returns
    -------
    tau : float
    info : dict
        Number of informative histories (at least two candidates) and the mean log-likelihood.
    """
    dtws = []
    keep = []
    for h, t in zip(histories, truth):
        cand = routeset.consistent(np.asarray(h)[None])[0]
        if cand.sum() < 2 or not (cand & t).any() or (cand & ~t).sum() == 0:
            continue  # one candidate, or all candidates correct: no information about tau
        dtws.append(dtw_distances(routeset, query(h, routeset.extrapolate_steps), cand))
        keep.append(t)
    if not dtws:
        return float(routeset.tau), {"n_informative": 0}
    D = np.array(dtws)
    T = np.array(keep)

    def nll(log_tau):
        lp = _log_posterior(D, routeset.prior, np.exp(log_tau))
        lp = np.where(T, lp, -np.inf)
        m = lp.max(axis=1, keepdims=True)
        return -np.mean(m[:, 0] + np.log(np.exp(lp - m).sum(axis=1)))

    from scipy.optimize import minimize_scalar  # only the fit needs it: a cold start skips its import

    res = minimize_scalar(nll, bounds=np.log(bounds), method="bounded")
    return float(np.exp(res.x)), {"n_informative": len(D), "mean_loglik": float(-res.fun)}
