"""Route posterior from a short history: DTW against each candidate path (paper step (i)).

    p(route | history) ∝ prior(route) · exp(-DTW(history, path) / tau)

over the candidate routes, those that contain the whole history (every point within
:data:`~particlepred.geometry.routeset.CONSISTENT_D_M` laterally). DTW is the open-ended,
asymmetric variant of :func:`particlepred.geometry._kernels.subsequence_dtw`: the mean
distance of the history to the path along a monotone alignment. The prior (route frequencies in
training) breaks the ties DTW cannot: routes that only diverge ahead of the vehicle look the
same from its history. ``tau`` is fitted by maximum likelihood on training histories
(:func:`fit_tau`).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar

WINDOW_MARGIN_M = 5.0


def dtw_distances(routeset, hist_xy, candidates=None):
    """DTW distance (m) of one history (T, 2) to every route; inf for non-candidates."""
    from particlepred.geometry import _kernels

    hist = np.ascontiguousarray(hist_xy, dtype=np.float64)
    R = len(routeset)
    cand = np.ones(R, bool) if candidates is None else np.asarray(candidates, bool)
    out = np.full(R, np.inf)
    for r in np.flatnonzero(cand):
        path = routeset.paths[r]
        s, _ = path.to_frenet(hist)
        lo, hi = np.searchsorted(path.s, [s.min() - WINDOW_MARGIN_M, s.max() + WINDOW_MARGIN_M])
        ref = path.xy[max(lo - 1, 0) : min(hi + 1, len(path.s))]
        if len(ref) < 2:
            ref = path.xy[[0, -1]] if s.max() < 0 else path.xy[-2:]
        out[r] = _kernels.subsequence_dtw(hist, np.ascontiguousarray(ref))
    return out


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
    dtw = dtw_distances(routeset, hist, cand if on_route else None)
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
        dtws.append(dtw_distances(routeset, h, cand))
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

    res = minimize_scalar(nll, bounds=np.log(bounds), method="bounded")
    return float(np.exp(res.x)), {"n_informative": len(D), "mean_loglik": float(-res.fun)}
