"""Planning problems and demonstrations from scene windows.

A demonstration is a pred vehicle's recorded future given the ego's recorded future (the IRL
demonstrations of the paper). The pred's state at t0 is the constant-acceleration Kalman
filter's over its 1 s history (the CVAE prior's, :mod:`particlepred.kinematics`), moved to its
path's frame. Three nominal (state-keeping) futures are offered (the shipped 1 s cost uses
``"ctra"``, the 3 s one ``"frenet"``):

- ``"kf"``: the KF's own constant-acceleration extrapolation in x, y, projected on the path.
  It is exactly the KF-CA baseline, so a zero deviation loses nothing to the frame.
- ``"ctra"``: the same KF state extrapolated at constant turn rate and acceleration
  (:func:`~particlepred.kinematics.ctra`), projected on the path. The KF-CA extrapolation
  holds the centripetal acceleration fixed in x, y while the vehicle turns away from it; its
  1 s error on the ring grows with v²κ (a regression of the recorded future's deviation from it
  on v²κ at t0 explains 19 % of its longitudinal and 12 % of its lateral variance on
  validation). CTRA from the same state misses by 0.223 m at 1 s against KF-CA's 0.247.
- ``"frenet"``: constant acceleration along the path and constant lateral speed from the KF
  state. Moving the KF's acceleration to the path frame keeps its tangential part only: the
  normal part is mostly the centripetal v²κ of following the ring (about 3.8 m/s² at 8 m/s on
  FT's ring), which the path's own curvature already produces.

On the validation recordings (028–031) the KF-CA extrapolation misses the pred by 0.247 m at
1 s and 4.53 m at 3 s, the Frenet one by 0.368 m and 2.61 m: the first persists the vehicle's
own curvature, which is right for 1 s and wrong for 3 s, the second follows the road. CTRA
persists it too: 0.223 m at 1 s, and 4.43 m at 3 s on the 3 s windows with the 3 s cost's KF
(KF-CA 4.53 m, Frenet 2.61 m there).

The driver's desired speed ``v_des`` is estimated from its history (``"hist_max"``: the
fastest of its speeds along the path over the 1 s history; ``"current"``: the KF's speed).
"""

from __future__ import annotations

import numpy as np

from particlepred.geometry.footprint import circle_centres, circle_radius
from particlepred.kinematics import KFConfig, ctra, kf_ca, kf_state
from particlepred.planning.features import PlanProblem, controls_from_states

NOMINALS = ("kf", "ctra", "frenet")
OFFSETS = np.array([-1.0, 0.0, 1.0])  # circle centres along the heading, in units of L/3 (geometry.footprint)
V_DES_RULES = ("hist_max", "hist_mean", "current")


def speed_limit(scenes, quantile=0.85):
    """The ring's speed limit estimated from data: the 85th percentile of pred speeds."""
    v = np.hypot(*scenes.arrays["pred_v"][:, scenes.n_hist - 1].T)
    return float(np.quantile(v, quantile))


def ego_circles(plan, now, psi_now, length):
    """The ego's three circle centres per planned step (F, 3, 2): headings from the plan's own
    displacements; a step of less than 5 cm keeps the last heading (the current one at first),
    so a plan that comes to a stop keeps the direction it stopped in."""
    full = np.concatenate([np.asarray(now, dtype=np.float64)[None], plan], 0)
    step = np.diff(full, axis=0)
    head = np.empty(len(plan))
    last = float(psi_now)
    for t, (dx, dy) in enumerate(step):
        if np.hypot(dx, dy) >= 0.05:
            last = float(np.arctan2(dy, dx))
        head[t] = last
    return circle_centres(plan, head, np.full(len(plan), float(length)))


def _desired_speed(rule, s_hist, v_kf, dt):
    v_hist = np.diff(s_hist) / dt
    if rule == "hist_max":
        return float(max(v_hist.max(), v_kf))
    if rule == "hist_mean":
        return float(v_hist.mean())
    return float(v_kf)


def problems(scenes, routeset, nominal="kf", kf=KFConfig(), v_des="hist_max", ego_xy=None, windows=None,
             routes=None, n_future=None, demos=True):
    """One :class:`PlanProblem` per window, and the recorded pred controls (W, F, 2).

    Parameters
    ----------
    nominal : {"kf", "ctra", "frenet"}
        The state-keeping future the controls deviate from (see the module docstring).
    kf : KFConfig
        The pred's KF (the CVAE's clean-track pred KF, ``predictor.kf[0]``).
    v_des : {"hist_max", "hist_mean", "current"}
    ego_xy : ndarray (W, F, 2), optional
        The ego plan; defaults to the ego's recorded future.
    windows : array of int, optional
        Which windows (default all).
    routes : array of int, optional
        The pred's route per selected window (default: the route it drove; pass the route
        posterior's choice at evaluation).
    n_future : int, optional
        Steps to plan (default: the future the scenes hold, or the plan's length).
    demos : bool
        Whether to compute the recorded controls (False: all NaN, for a caller that plans only,
        as the filter does on every candidate route each step).

    Returns
    -------
    problems : list of PlanProblem
    demos : ndarray (W, F, 2)
        The recorded future's controls (NaN where the scenes hold no future).
    """
    if nominal not in NOMINALS or v_des not in V_DES_RULES:
        raise ValueError(f"nominal must be one of {NOMINALS} and v_des one of {V_DES_RULES}")
    a, H = scenes.arrays, scenes.n_hist
    idx = np.arange(scenes.n_windows) if windows is None else np.asarray(windows)
    F = n_future or (a["pred_xy"].shape[1] - H if ego_xy is None else np.asarray(ego_xy).shape[1])
    dt = scenes.meta.get("criteria", {}).get("dt", 0.2)
    hist = a["pred_xy"][idx, :H]
    x = kf_state(hist, a["pred_v"][idx, 0], kf)
    ext = (kf_ca(hist, a["pred_v"][idx, 0], F, kf) if nominal == "kf" else
           ctra(x, F, kf.dt) if nominal == "ctra" else None)
    t = dt * np.arange(1, F + 1)
    probs, out = [], np.full((len(idx), F, 2), np.nan)
    shared = {}  # the footprints and the ego's circles depend on the window and the plan, not the route
    for k, w in enumerate(idx):
        path = routeset.paths[int(a["pred_route"][w] if routes is None else routes[k])]
        # the state's position, the history and the extrapolation (if any) projected in one call:
        # the kernel projects each point on its own, so these are the numbers of three calls
        pts = [x[k, [0, 3]][None], hist[k]] + ([] if ext is None else [ext[k]])
        s_all, d_all = path.to_frenet(np.concatenate(pts))
        s0, d0 = float(s_all[0]), float(d_all[0])
        th, kap = path.heading_at(s0), path.curvature_at(s0)
        tan, nor = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
        vel, acc = x[k, [1, 4]], x[k, [2, 5]]
        v0 = float(vel @ tan / max(1.0 - kap * d0, 0.2))
        if ext is not None:  # along the path from the state: never read on another part of the route
            s_nom, d_nom = path.to_frenet_along(ext[k], x[k, [0, 3]], sd=(s_all[1 + H :], d_all[1 + H :]),
                                                start_s=s_all[:1])
        else:
            s_nom = s0 + v0 * t + 0.5 * float(acc @ tan) * t**2
            d_nom = d0 + float(vel @ nor) * t
        s_hist = s_all[1 : 1 + H]
        plan = np.asarray(a["ego_xy"][w, H : H + F] if ego_xy is None else ego_xy[k], dtype=np.float64)
        key = (int(w), plan.tobytes())
        if key not in shared:
            shared[key] = (float(circle_radius(*a["pred_dims"][w]) + circle_radius(*a["ego_dims"][w])),
                           ego_circles(plan, a["ego_xy"][w, H - 1], a["ego_psi"][w, H - 1], a["ego_dims"][w, 0]))
            shared[key][1].setflags(write=False)  # one array for every route's problem: never edited
        r_sum, circles = shared[key]
        p = PlanProblem(path.xy, path.s, path.heading, s0, d0, v0, np.asarray(s_nom, dtype=np.float64),
                        np.asarray(d_nom, dtype=np.float64), _desired_speed(v_des, s_hist, v0, dt), plan, r_sum, dt,
                        pred_offsets=a["pred_dims"][w, 0] / 3.0 * OFFSETS, ego_circles=circles)
        probs.append(p)
        if demos and a["pred_xy"].shape[1] >= H + F:
            # along the path from the last history point, whose s is the history's last
            fs, fd = path.to_frenet_along(a["pred_xy"][w, H : H + F], hist[k][-1], start_s=s_all[H : H + 1])
            out[k] = controls_from_states(p, fs, fd)
    return probs, out
