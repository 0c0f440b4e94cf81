"""Planning problems and demonstrations from scene windows.

A demonstration is a pred vehicle's recorded future, as controls, given the ego's recorded
future (the IRL demonstrations of the paper): the pred's path is its route, its state at t0
comes from the last two history points.
"""

from __future__ import annotations

import numpy as np

from particlepred.geometry.footprint import circle_radius
from particlepred.planning.features import PlanProblem, controls_from_states


def speed_limit(scenes, quantile=0.85):
    """The ring's speed limit estimated from data: the 85th percentile of pred speeds.

    The 85th-percentile speed is the traffic engineer's estimate of the speed most drivers
    treat as the limit.
    """
    v = np.hypot(*scenes.arrays["pred_v"][:, scenes.n_hist - 1].T)
    return float(np.quantile(v, quantile))


def problems(scenes, routeset, ego_xy=None, windows=None, routes=None):
    """One :class:`PlanProblem` per window, and the recorded pred controls (W, F, 2).

    Parameters
    ----------
    ego_xy : ndarray (W, F, 2), optional
        The ego plan; defaults to the ego's recorded future.
    windows : array of int, optional
        Which windows (default all).
    routes : array of int, optional
        The pred's route per selected window (default: the route it drove; pass the route
        posterior's choice at evaluation).
    """
    a, H = scenes.arrays, scenes.n_hist
    idx = np.arange(scenes.n_windows) if windows is None else np.asarray(windows)
    F = a["pred_xy"].shape[1] - H
    probs, demos = [], []
    for k, w in enumerate(idx):
        path = routeset.paths[int(a["pred_route"][w] if routes is None else routes[k])]
        sd = np.stack(path.to_frenet(a["pred_xy"][w]), -1)  # absolute arc length
        s_hist, d_hist = sd[:H, 0], sd[:H, 1]
        dt = scenes.meta.get("criteria", {}).get("dt", 0.2)
        v0 = (s_hist[-1] - s_hist[-2]) / dt
        a0 = (v0 - (s_hist[-2] - s_hist[-3]) / dt) / dt
        r_sum = float(circle_radius(*a["pred_dims"][w]) + circle_radius(*a["ego_dims"][w]))
        plan = a["ego_xy"][w, H:] if ego_xy is None else ego_xy[k]
        p = PlanProblem(path.xy, path.s, path.heading, float(s_hist[-1]), float(v0), float(d_hist[-1]),
                        float(a0), np.asarray(plan, dtype=np.float64), r_sum, dt)
        probs.append(p)
        demos.append(controls_from_states(p.s0, p.v0, p.d0, sd[H:, 0], sd[H:, 1], dt))
    return probs, np.array(demos).reshape(len(idx), F, 2)
