"""The planning model on held-out windows: MPC as a point predictor, its Laplace density's
calibration, and the cost check (Sec. IV-C-2).

For every window the MPC optimum of the pred is computed given the ego's recorded future (the
ego's "plan"). The rational density N(u*, H⁻¹) (:mod:`~particlepred.planning.density`) is scored
by the coverage of its 50 % and 90 % regions per step: the share of recorded futures, moved to
the path frame, inside the Gaussian's ellipses in (s, d). The cost check compares C(optimum),
C(ground truth) and C of irrational trajectories: a family of constant-acceleration futures
(-4 ... +4 m/s², lateral speed -1/0/1 m/s), of which those whose three-circle footprints
overlap the ego's are the colliding ones.
"""

from __future__ import annotations

import numpy as np

from particlepred.evaluation.metrics import rmse_table, step_errors
from particlepred.evaluation.shards import concat_rows
from particlepred.geometry.footprint import overlaps
from particlepred.geometry.heading import path_heading
from particlepred.planning.density import RationalDensity
from particlepred.planning.features import rollout
from particlepred.planning.mpc import MPC, path_xy

CHI2_2 = {0.5: 1.3862943611198906, 0.9: 4.605170185988091}  # chi-square quantiles, 2 degrees of freedom

# Irrational candidates: constant acceleration from hard braking to hard acceleration (beyond
# the MPC's limit: irrational drivers need not respect it), with the lateral speed at -1, 0, 1.
FAMILY = np.array([(acc, lat) for acc in np.arange(-4.0, 4.01, 0.5) for lat in (-1.0, 0.0, 1.0)])


def _collides(xy, now, psi0, dims, ego_xy, ego_now, ego_psi0, ego_dims):
    full = np.concatenate([now[None], xy], 0)
    efull = np.concatenate([ego_now[None], ego_xy], 0)
    h = path_heading(full, psi0)
    he = path_heading(efull, ego_psi0)
    return bool(overlaps(xy, h, dims[0], dims[1], ego_xy, he, ego_dims[0], ego_dims[1]))


def evaluate_mpc(cost_model, scenes, routeset, routes=None, examples=0, scale=None):
    """MPC point prediction and cost check on every window of ``scenes``.

    Parameters
    ----------
    routes : array of int, optional
        The pred route per window (default: the driven one; pass the posterior's choice).
    examples : int
        Keep this many windows' trajectories for a figure.
    scale : array (F, 2), optional
        The rational density's calibration (``models/regime-ft/``): its coverage is reported
        too, as ``coverage50_calibrated`` / ``coverage90_calibrated``.

    Returns
    -------
    dict
        ``method`` (``rmse``/``rmse_std`` for the pred, ``collision_rate``), ``cost_check`` and
        ``examples``. The same as :func:`mpc_summary` of one :func:`mpc_rows` on all windows
        (the density's samples from one generator seeded 0; ``particlepred evaluate`` seeds
        them per recording instead).
    """
    return mpc_summary([mpc_rows(cost_model, scenes, routeset, routes, examples, scale, np.random.default_rng(0))])


def mpc_rows(cost_model, scenes, routeset, routes=None, examples=0, scale=None, rng=None):
    """The per-window pieces of :func:`evaluate_mpc` (``rng`` draws the density's samples),
    to be merged by :func:`mpc_summary` with other recordings' pieces."""
    a, H = scenes.arrays, scenes.n_hist
    F = cost_model.n_steps
    if a["pred_xy"].shape[1] - H < F:
        raise ValueError(f"the scenes hold {a['pred_xy'].shape[1] - H} future steps; the cost plans {F}")
    rng = np.random.default_rng(0) if rng is None else rng
    mpc = MPC(cost_model)
    P, U = cost_model.problems(scenes, routeset, routes=routes)
    rows = {k: [] for k in ("xy", "seconds", "coll", "le", "clipped", "in50", "in90", "in50_cal", "in90_cal", "examples")}
    rows.update(fallbacks=[], colliding=[], n_bad=[], n_ok=[], win_ok=[], calibrated=scale is not None)
    t = cost_model.dt * np.arange(1, F + 1)
    for w, (p, u_gt) in enumerate(zip(P, U)):
        r = mpc.optimum(p)
        rows["fallbacks"].append(int(r.fallback))
        rows["seconds"].append(r.seconds)
        rows["xy"].append(r.xy)
        args = (a["pred_xy"][w, H - 1], a["pred_psi"][w, H - 1], a["pred_dims"][w],
                a["ego_xy"][w, H : H + F], a["ego_xy"][w, H - 1], a["ego_psi"][w, H - 1], a["ego_dims"][w])
        rows["coll"].append(_collides(r.xy, *args))
        dens = RationalDensity.at_optimum(mpc, p, r)
        rows["clipped"].append(dens.sample(200, rng)[2])
        _, s_gt, d_gt = rollout(u_gt, p)  # the recorded future on the route used
        res = np.stack([s_gt, d_gt], -1) - dens.mean_sd
        m2 = np.einsum("ti,tij,tj->t", res, np.linalg.inv(dens.cov_sd), res)
        cal = dens if scale is None else dens.scaled(scale)
        m2c = np.einsum("ti,tij,tj->t", res, np.linalg.inv(cal.cov_sd), res)
        for q, c in CHI2_2.items():
            rows[f"in{int(q * 100)}"].append(m2 <= c)
            rows[f"in{int(q * 100)}_cal"].append(m2c <= c)
        c_gt = mpc.true_cost(u_gt, p)
        rows["le"].append(r.cost <= c_gt + 1e-9)
        # the family: constant absolute acceleration and lateral speed from the current state
        s_f = p.s0 + p.v0 * t + 0.5 * FAMILY[:, :1] * t**2
        d_f = p.d0 + FAMILY[:, 1:] * t
        v_f = p.v0 + FAMILY[:, :1] * t
        fam_xy = path_xy(p, s_f, d_f)
        bad = [k for k in range(len(FAMILY)) if (v_f[k] >= 0).all() and _collides(fam_xy[k], *args)]
        rows["colliding"].append(bool(bad))
        if bad:
            costs = mpc.state_costs(s_f[bad], d_f[bad], p).tolist()
            rows["n_bad"].append(len(bad))
            rows["n_ok"].append(sum(c_gt < c for c in costs))
            rows["win_ok"].append(bool(c_gt < min(costs)))
            if len(rows["examples"]) < examples:
                rows["examples"].append({"window": w, "optimum": r.xy, "optimum_cost": r.cost, "truth_cost": c_gt,
                                         "colliding": fam_xy[bad[int(np.argmin(costs))]],
                                         "colliding_cost": float(min(costs))})
    rows["gt"] = [a["pred_xy"][w, H : H + F] for w in range(len(P))]
    rows["examples_max"] = int(examples)
    return rows


def mpc_summary(parts):
    """:func:`evaluate_mpc`'s result from the pieces of :func:`mpc_rows`, one part per
    recording, in the order of their windows (the examples' windows count across them)."""
    kept, offset = [], 0
    for p in parts:
        kept += [dict(ex, window=ex["window"] + offset) for ex in p["examples"]]
        offset += len(p["xy"])
    rows = concat_rows(parts)  # (its examples are taken above, their windows counted across the parts)
    examples = parts[0]["examples_max"]
    opt_xy, gt = np.array(rows["xy"]), np.array(rows["gt"])
    rmse, std = rmse_table(opt_xy, gt)
    windows_with_coll, pairs_n, pairs_ok, win_ok = sum(rows["colliding"]), sum(rows["n_bad"]), sum(rows["n_ok"]), sum(rows["win_ok"])
    inside = {q: np.array(rows[f"in{int(q * 100)}"]) for q in CHI2_2}
    inside_cal = {q: np.array(rows[f"in{int(q * 100)}_cal"]) for q in CHI2_2}
    times = rows["seconds"]
    return {
        "method": {"rmse": {"pred": rmse, "ego": None}, "rmse_std": {"pred": std, "ego": None},
                   "ade": {"pred": float(step_errors(opt_xy, gt).mean())}, "collision_rate": float(np.mean(rows["coll"]))},
        "cost_check": {
            "n_windows": int(len(rows["xy"])),
            "optimum_collision_free": float(1 - np.mean(rows["coll"])),
            "optimum_cost_le_truth": float(np.mean(rows["le"])),
            "windows_with_colliding": int(windows_with_coll),
            "truth_lt_colliding": float(pairs_ok / pairs_n) if pairs_n else None,
            "truth_lt_cheapest_colliding_per_window": float(win_ok / windows_with_coll) if windows_with_coll else None,
            "n_colliding_trajectories": int(pairs_n),
            "median_solve_ms": float(1e3 * np.median(times)),
            "p90_solve_ms": float(1e3 * np.percentile(times, 90)),
            "fallbacks": int(sum(rows["fallbacks"])),
        },
        "density": {
            "coverage50": inside[0.5].mean(0).tolist(),
            "coverage90": inside[0.9].mean(0).tolist(),
            **({"coverage50_calibrated": inside_cal[0.5].mean(0).tolist(),
                "coverage90_calibrated": inside_cal[0.9].mean(0).tolist()} if parts[0]["calibrated"] else {}),
            "clipped_share": float(np.mean(rows["clipped"])),
            "region": "ellipses of the Gaussian in (s, d) on the route used, per step",
        },
        "examples": kept[:examples],
    }
