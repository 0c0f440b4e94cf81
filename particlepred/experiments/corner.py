"""The paper's artificial corner cases (Sec. IV-B-3), built from a real scene.

The pred keeps its real history. The ego keeps its real initial state (its position on its
driven route at the first history step) but is given a constant-speed history at
``speed`` m/s along that route, and the plan to keep that speed over the horizon. A learned
model has rarely or never seen an ego this assertive so close to the ring, which is what
makes these cases corner cases.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from particlepred.geometry.feasibility import check_feasibility
from particlepred.scenes.dataset import SceneSet

SPEEDS = (4.0, 6.0, 7.0, 8.0)  # m/s, the paper's four cases


def constant_speed_ego(scenes, w, speed, routeset):
    """Window ``w`` of ``scenes`` with the ego replaced by a constant-speed ego.

    Parameters
    ----------
    scenes : SceneSet
    w : int
    speed : float
        The ego's speed over its history and its plan, m/s (>= 0).
    routeset : RouteSet

    Returns
    -------
    (SceneSet, ndarray)
        A one-window set whose ego history (and recorded future) is the constant-speed ego,
        and the ego plan (F, 2).

    Examples
    --------
    >>> import numpy as np
    >>> from particlepred.resources import embedded_scenes
    >>> rs, sc = embedded_scenes()
    >>> one, plan = constant_speed_ego(sc, 0, 6.0, rs)
    >>> step = np.hypot(*np.diff(one.arrays["ego_xy"][0], axis=0).T)
    >>> bool(np.allclose(step, 6.0 * 0.2, atol=0.05)), plan.shape
    (True, (5, 2))
    """
    if not (np.isfinite(speed) and speed >= 0):
        raise ValueError(f"speed must be finite and >= 0, got {speed!r}")
    one = scenes.take(np.array([w]))
    a = dict(one.arrays)  # take() already copied the window: edit it in place
    H = one.n_hist
    T = a["ego_xy"].shape[1]
    F = T - H
    dt = scenes.meta.get("criteria", {}).get("dt", 0.2)
    path = routeset.paths[int(a["ego_route"][0])]
    s_init, d_init = path.to_frenet(a["ego_xy"][0, :1])
    s = s_init[0] + speed * dt * np.arange(H + F)
    xy, psi = path.to_cartesian(s, np.full(H + F, d_init[0]))
    a["ego_xy"], a["ego_psi"] = xy[None], psi[None]
    a["ego_v"] = (speed * np.stack([np.cos(psi), np.sin(psi)], -1))[None]
    if "ego_sd" in a:
        a["ego_sd"] = np.full(a["ego_xy"].shape, np.nan)
    a["t_ego"] = np.array([np.nan])
    return SceneSet(a, one.meta), xy[H:H + F]


@dataclass
class CornerScene:
    """The scene chosen for the corner cases, and why."""

    window: int
    t_pred: float  # recorded arrival time of the pred at the cross point after t0, s
    t_ego_at_mid: float  # arrival time of the constant-speed ego at the middle speed, s


def corner_candidates(scenes, routeset, speeds=SPEEDS, horizon_s=1.0):
    """Windows fit for the corner-case construction, hardest first, by a fixed rule.

    Candidates: the pred reaches the cross point within ``horizon_s`` + 0.5 s after t0
    (later, a 1 s prediction cannot collide: the two footprints reach about 0.5 s around the
    point); the ego at the highest speed is still short of the cross point by more than its
    own length at t0; and the constant-deceleration check finds the collision avoidable at
    every speed by the pred braking while the ego keeps its plan. (The paper's check accepts
    either vehicle braking; with the ego's plan fixed, only the pred's avoidance is something
    a prediction of the pred can show.) So a collision predicted there is the model's failure,
    not the scene's. They are ordered by how close in time the ego at the mean of ``speeds``
    would reach the cross point to the pred. The rule uses geometry only, never a model's
    output.

    Returns
    -------
    list of CornerScene
    """
    a, H = scenes.arrays, scenes.n_hist
    dt = scenes.meta.get("criteria", {}).get("dt", 0.2)
    mid, top = float(np.mean(speeds)), float(max(speeds))
    found = []
    for w in range(scenes.n_windows):
        tp = float(a["t_pred"][w])
        if not 0.0 < tp <= horizon_s + 0.5:
            continue
        path = routeset.paths[int(a["ego_route"][w])]
        s_init = float(path.to_frenet(a["ego_xy"][w, :1])[0][0])
        to_go = float(a["s0_ego"][w]) - s_init  # arc length to the cross point from the initial state
        if to_go - top * dt * (H - 1) <= float(a["ego_dims"][w, 0]):
            continue
        if not all(feasibility(constant_speed_ego(scenes, w, v, routeset)[0], v, routeset).b_brakes_ok for v in speeds):
            continue
        found.append(CornerScene(w, tp, to_go / mid - dt * (H - 1)))
    return sorted(found, key=lambda c: (abs(c.t_ego_at_mid - c.t_pred), c.window))


def select_corner_scene(scenes, routeset, speeds=SPEEDS, horizon_s=1.0, rank=0):
    """The ``rank``-th (0: hardest) of :func:`corner_candidates`; other ranks check that a
    result is not one scene's."""
    found = corner_candidates(scenes, routeset, speeds, horizon_s)
    if rank >= len(found):
        raise ValueError(f"only {len(found)} windows qualify for the corner cases, rank {rank} asked")
    return found[rank]


def feasibility(one, plan_speed, routeset, horizon_s=6.0):
    """Constant-deceleration check of a one-window set (:func:`constant_speed_ego`'s output):
    can either vehicle, braking at 4 m/s² while the other keeps its speed, avoid a collision?"""
    a, H = one.arrays, one.n_hist
    pe, pp = routeset.paths[int(a["ego_route"][0])], routeset.paths[int(a["pred_route"][0])]
    se = float(pe.to_frenet(a["ego_xy"][0, H - 1 : H])[0][0])
    sp = float(pp.to_frenet(a["pred_xy"][0, H - 1 : H])[0][0])
    vp = float(np.hypot(*a["pred_v"][0, H - 1]))
    return check_feasibility(pe, se, float(plan_speed), a["ego_dims"][0], pp, sp, vp, a["pred_dims"][0],
                             decel=4.0, horizon=horizon_s)
