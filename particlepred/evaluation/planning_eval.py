"""The planning model on held-out windows: MPC as a point predictor, and the cost check (Sec. IV-C-2).

For every window the MPC optimum of the pred is computed given the ego's recorded future (the
ego's "plan"). The cost check compares C(optimum), C(ground truth) and C of irrational
trajectories: a family of constant-acceleration futures (-4 ... +4 m/s², lateral speed -1/0/1 m/s),
of which those whose three-circle footprints overlap the ego's are the colliding ones.
"""

from __future__ import annotations

import numpy as np
import torch

from particlepred.evaluation.metrics import path_heading, rmse_table, step_errors
from particlepred.geometry.footprint import overlaps
from particlepred.planning.demos import problems
from particlepred.planning.features import _path_point, rollout
from particlepred.planning.mpc import MPC

# Irrational candidates: constant acceleration from hard braking to hard acceleration (beyond
# the MPC's limit: irrational drivers need not respect it), with the lateral speed at -1, 0, 1.
FAMILY = np.array([(acc, lat) for acc in np.arange(-4.0, 4.01, 0.5) for lat in (-1.0, 0.0, 1.0)])


def _collides(xy, now, psi0, dims, ego_xy, ego_now, ego_psi0, ego_dims):
    full = np.concatenate([now[None], xy], 0)
    efull = np.concatenate([ego_now[None], ego_xy], 0)
    h = path_heading(full, psi0)
    he = path_heading(efull, ego_psi0)
    return bool(overlaps(xy, h, dims[0], dims[1], ego_xy, he, ego_dims[0], ego_dims[1]))


def evaluate_mpc(cost_model, scenes, routeset, routes=None, examples=0):
    """MPC point prediction and cost check on every window of ``scenes``.

    Parameters
    ----------
    routes : array of int, optional
        The pred route per window (default: the driven one; pass the posterior's choice).
    examples : int
        Keep this many windows' trajectories for a figure.

    Returns
    -------
    dict
        ``method`` (``rmse``/``rmse_std`` for the pred, ``collision_rate``), ``cost_check`` and
        ``examples``.
    """
    a, H = scenes.arrays, scenes.n_hist
    F = a["pred_xy"].shape[1] - H
    mpc = MPC(cost_model, n_steps=F)
    P, U = problems(scenes, routeset, routes=routes)
    opt_xy, times, coll, le, fallbacks = [], [], [], [], 0
    pairs_ok, pairs_n, windows_with_coll, win_ok = 0, 0, 0, 0
    kept = []
    for w, (p, u_gt) in enumerate(zip(P, U)):
        r = mpc.optimum(p)
        fallbacks += r.fallback
        times.append(r.seconds)
        opt_xy.append(r.xy)
        args = (a["pred_xy"][w, H - 1], a["pred_psi"][w, H - 1], a["pred_dims"][w],
                a["ego_xy"][w, H : H + F], a["ego_xy"][w, H - 1], a["ego_psi"][w, H - 1], a["ego_dims"][w])
        coll.append(_collides(r.xy, *args))
        c_gt = mpc.true_cost(u_gt, p)
        le.append(r.cost <= c_gt + 1e-9)
        fam = np.stack([np.stack([np.full(F, acc), np.full(F, lat)], -1) for acc, lat in FAMILY])
        v, s, d = rollout(torch.as_tensor(fam), p)
        fam_xy = _path_point(p, s, d).numpy()
        bad = [k for k in range(len(FAMILY)) if (v[k] >= 0).all() and _collides(fam_xy[k], *args)]
        if bad:
            windows_with_coll += 1
            costs = [mpc.true_cost(fam[k], p) for k in bad]
            pairs_n += len(bad)
            pairs_ok += sum(c_gt < c for c in costs)
            win_ok += c_gt < min(costs)
            if len(kept) < examples:
                kept.append({"window": w, "optimum": r.xy, "optimum_cost": r.cost, "truth_cost": c_gt,
                             "colliding": fam_xy[bad[int(np.argmin(costs))]], "colliding_cost": float(min(costs))})
    opt_xy = np.array(opt_xy)
    gt = a["pred_xy"][:, H : H + F]
    rmse, std = rmse_table(opt_xy, gt)
    return {
        "method": {"rmse": {"pred": rmse, "ego": None}, "rmse_std": {"pred": std, "ego": None},
                   "ade": {"pred": float(step_errors(opt_xy, gt).mean())}, "collision_rate": float(np.mean(coll))},
        "cost_check": {
            "n_windows": int(len(P)),
            "optimum_collision_free": float(1 - np.mean(coll)),
            "optimum_cost_le_truth": float(np.mean(le)),
            "windows_with_colliding": int(windows_with_coll),
            "truth_lt_colliding": float(pairs_ok / pairs_n) if pairs_n else None,
            "truth_lt_cheapest_colliding_per_window": float(win_ok / windows_with_coll) if windows_with_coll else None,
            "n_colliding_trajectories": int(pairs_n),
            "median_solve_ms": float(1e3 * np.median(times)),
            "p90_solve_ms": float(1e3 * np.percentile(times, 90)),
            "fallbacks": int(fallbacks),
        },
        "examples": kept,
    }
