"""The ratio sweep (paper Fig. 6) and the corner cases (Sec. IV-B-3) over scene windows.

Both run the full :class:`~particlepred.smc.filter.PredictionFilter` at a fixed r, one step
per scene, with the same seed at every r, so every r sees the same CVAE samples and the same
MPC optimum and differs only in N_opt and the weights (common random numbers: the curve's
steps are the effect of r, not of sampling noise).
"""

from __future__ import annotations

import numpy as np

from particlepred.experiments.corner import SPEEDS, constant_speed_ego, corner_candidates, feasibility
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.ratio import FixedRatio

R_GRID = tuple(np.round(np.arange(0.0, 2.0001, 0.1), 10))


def _steps(filt, scenes, w, plan, r_grid, seed):
    """One step of the same filter at each fixed r, from the same seed (common random numbers):
    r changes on the filter's ratio, the model is built once."""
    out = []
    for r in r_grid:
        filt.reset()
        filt.ratio = FixedRatio(r)
        filt.reseed(seed)
        out.append(filt.step(scenes, w, plan))
    return out


def ratio_sweep(scenes, routeset, predictor, cost_model, r_grid=R_GRID, ego="constant-speed", speeds=SPEEDS,
                n_particles=1000, seed=0, max_windows=None, stride=None, **filter_kw):
    """Collision rate of the resampled set against fixed r, averaged over scenes.

    Parameters
    ----------
    ego : {"constant-speed", "recorded"}
        ``"constant-speed"``: every window of :func:`~particlepred.experiments.corner.
        corner_candidates` at every speed of ``speeds`` (the corner-case construction, which
        makes the pair interact within the horizon); ``"recorded"``: the same windows with
        the ego's recorded history and future as the plan.
    max_windows : int, optional
        Use only the first (hardest) windows.
    stride : int, optional
        With ``ego="recorded"``: every ``stride``-th window of ``scenes`` instead of the
        corner-case candidates (the real traffic as recorded).

    Returns
    -------
    dict
        ``r``, ``collision_rate`` (mean over scenes, per r), ``n_scenes``, and
        ``collision_rate_learned``: the kept CVAE samples' own rate (the pure-learning rate,
        one number: it does not depend on r), and ``hardest_scene``: the curve of the scene where
        the CVAE collides most (the paper's Fig. 6 is one such scene). With ``ego="recorded"`` also, per r, against
        the pred's recorded future: ``ade_mean_prediction_m`` (ADE of the resampled set's
        mean) and ``expected_ade_m`` (the set's mean ADE), the accuracy that rationality costs.
    """
    if ego not in ("constant-speed", "recorded"):
        raise ValueError(f"ego must be 'constant-speed' or 'recorded', got {ego!r}")
    if stride is not None and ego != "recorded":
        raise ValueError("stride selects recorded windows: use it with ego='recorded'")
    if stride is not None:
        windows = list(range(0, scenes.n_windows, int(stride)))[:max_windows]
    else:
        windows = [c.window for c in corner_candidates(scenes, routeset, speeds, predictor.n_future * 0.2)[:max_windows]]
    rates, learned, where, ade, eade = [], [], [], [], []
    filt = PredictionFilter(predictor, cost_model, routeset, n_particles=n_particles, seed=seed, **filter_kw)
    for w in windows:
        for v in speeds if ego == "constant-speed" else (None,):
            if v is None:
                one, plan = scenes.take(np.array([w])), scenes.arrays["ego_xy"][w, scenes.n_hist:]
            else:
                one, plan = constant_speed_ego(scenes, w, v, routeset)
            steps = _steps(filt, one, 0, plan, r_grid, seed)
            rates.append([s.collision_rate for s in steps])
            learned.append(steps[0].collision_rate_learned)
            where.append((int(w), v))
            if v is None:  # the recorded pred future answers the recorded ego: score against it
                gt = scenes.arrays["pred_xy"][w, scenes.n_hist:]
                ade.append([float(np.hypot(*(s.pred_xy.mean(0) - gt).T).mean()) for s in steps])
                eade.append([float(np.hypot(*(s.pred_xy - gt).transpose(2, 0, 1)).mean()) for s in steps])
    rates = np.array(rates).reshape(len(where), len(r_grid))
    extra = {}
    if ade:
        extra = {"ade_mean_prediction_m": [float(x) for x in np.mean(ade, 0)],
                 "expected_ade_m": [float(x) for x in np.mean(eade, 0)]}
    hardest = None
    if len(where):
        k = int(np.argmax(learned))
        hardest = {"window": where[k][0], "ego_speed": where[k][1], "file": scenes.meta["files"][int(scenes.arrays["file"][where[k][0]])],
                   "ego_id": int(scenes.arrays["ego_id"][where[k][0]]), "pred_id": int(scenes.arrays["pred_id"][where[k][0]]),
                   "collision_rate_learned": float(learned[k]), "collision_rate": [float(x) for x in rates[k]]}
    return {**extra,
        "hardest_scene": hardest,
        "r": [float(r) for r in r_grid],
        "collision_rate": [float(x) for x in rates.mean(0)] if len(where) else [],
        "n_scenes": len(where),
        "collision_rate_learned": float(np.mean(learned)) if learned else None,
        "ego": ego,
        "n_windows": len(windows),
        "n_scenes_colliding_at_r0": int((rates[:, 0] > 0).sum()) if len(where) else 0,
    }


def _cases(scenes, routeset, filt, w, speeds, r_values, seed):
    cases = []
    for v in speeds:
        one, plan = constant_speed_ego(scenes, w, v, routeset)
        fe = feasibility(one, v, routeset)
        steps = _steps(filt, one, 0, plan, r_values, seed)
        cases.append({
            "ego_speed": float(v), "feasible": bool(fe.feasible), "avoidable_by_pred": bool(fe.b_brakes_ok),
            "collision_rate_cvae": float(steps[0].collision_rate_learned),
            "collision_rate_filter": float(steps[0].collision_rate),
            "collision_rate_filter_by_r": {f"{r:g}": float(s.collision_rate) for r, s in zip(r_values, steps)},
            "n_s": int(steps[0].n_s), "widened": bool(steps[0].widened),
        })
    return cases


def corner_cases(scenes, routeset, predictor, cost_model, speeds=SPEEDS, r_values=(1.0, 2.0), rank=0,
                 n_particles=1000, seed=0, all_candidates=True, **filter_kw):
    """The four corner cases on the ``rank``-th candidate scene (and, by default, a summary of
    the same four cases on every candidate scene, so that a result is not one scene's).

    Returns
    -------
    dict
        ``scene`` (file, ids, window, arrival times) and ``cases``: per speed, ``feasible``
        (the paper's check: either vehicle can avoid the collision by braking at 4 m/s²),
        ``avoidable_by_pred``, ``collision_rate_cvae`` (the kept CVAE samples against the
        plan: the pure-learning prediction), ``collision_rate_filter`` (the filter at the
        first of ``r_values``), ``collision_rate_filter_by_r``, ``n_s`` and ``widened``;
        with ``all_candidates``, ``all_candidates``: over every candidate scene and speed, the
        number of cases, of cases where the CVAE collides, of cases where the filter's rate
        exceeds the CVAE's, and the largest filter rate at each r over the feasible cases.
    """
    cands = corner_candidates(scenes, routeset, speeds, predictor.n_future * 0.2)
    if rank >= len(cands):
        raise ValueError(f"only {len(cands)} windows qualify for the corner cases, rank {rank} asked")
    c = cands[rank]
    a = scenes.arrays

    filt = PredictionFilter(predictor, cost_model, routeset, n_particles=n_particles, seed=seed, **filter_kw)

    def run(k):
        return _cases(scenes, routeset, filt, k.window, speeds, r_values, seed)

    per_scene = [run(k) for k in cands] if all_candidates else None
    cases = per_scene[rank] if all_candidates else run(c)
    scene = {"file": scenes.meta["files"][int(a["file"][c.window])], "ego_id": int(a["ego_id"][c.window]),
             "pred_id": int(a["pred_id"][c.window]), "t0": int(a["t0"][c.window]), "window": int(c.window),
             "rank": int(rank), "n_candidates": len(cands), "t_pred_s": c.t_pred, "t_ego_at_mean_speed_s": c.t_ego_at_mid}
    out = {"scene": scene, "r": [float(r) for r in r_values], "cases": cases}
    if all_candidates:
        every = [x for cs in per_scene for x in cs]
        feas = [x for x in every if x["feasible"]]
        out["all_candidates"] = {
            "n_scenes": len(cands), "n_cases": len(every),
            "n_cases_cvae_collides": sum(x["collision_rate_cvae"] > 0 for x in every),
            "n_cases_filter_above_cvae": sum(x["collision_rate_filter"] > x["collision_rate_cvae"] for x in every),
            # the paper's claim is about the cases the CVAE fails: there the filter must not be worse
            "n_cases_filter_above_cvae_where_cvae_fails": sum(
                x["collision_rate_filter"] > x["collision_rate_cvae"] for x in every if x["collision_rate_cvae"] > 0),
            "max_filter_rate_where_filter_above_cvae": max(
                [x["collision_rate_filter"] for x in every if x["collision_rate_filter"] > x["collision_rate_cvae"]], default=None),
            "max_filter_rate_feasible_by_r": {f"{r:g}": max([x["collision_rate_filter_by_r"][f"{r:g}"] for x in feas], default=None)
                                              for r in r_values},
            "mean_cvae_rate": float(np.mean([x["collision_rate_cvae"] for x in every])),
            "mean_filter_rate": float(np.mean([x["collision_rate_filter"] for x in every])),
        }
    return out


def real_cases(scenes, routeset, predictor, cost_model, r_values=(0.0, 1.0, 2.0), gap_m=3.0, n_particles=1000, seed=0,
               **filter_kw):
    """Corner cases from real windows, chosen without the MPC's bounds: every window whose
    recorded futures come within ``gap_m`` (footprint gap) of each other, with the recorded ego
    future as the plan; the CVAE's and the filter's collision rates with that plan per r."""
    from particlepred.scenes.summary import recorded_gap

    a, H, F = scenes.arrays, scenes.n_hist, predictor.n_future
    filt = PredictionFilter(predictor, cost_model, routeset, n_particles=n_particles, seed=seed, **filter_kw)
    cases = []
    for w in range(scenes.n_windows):
        g = recorded_gap(scenes, w, F)
        if g >= gap_m:
            continue
        steps = _steps(filt, scenes, w, a["ego_xy"][w, H : H + F], r_values, seed)
        cases.append({"window": int(w), "file": scenes.meta["files"][int(a["file"][w])], "ego_id": int(a["ego_id"][w]),
                      "pred_id": int(a["pred_id"][w]), "recorded_gap_m": g,
                      "collision_rate_cvae": float(steps[0].collision_rate_learned),
                      "collision_rate_filter_by_r": {f"{r:g}": float(s.collision_rate) for r, s in zip(r_values, steps)}})
    fails = [c for c in cases if c["collision_rate_cvae"] > 0]
    return {"rule": f"recorded footprint gap under {gap_m:g} m within the horizon, the recorded ego future as plan",
            "n_cases": len(cases), "n_cases_cvae_collides": len(fails),
            "n_cases_filter_above_cvae": {f"{r:g}": sum(c["collision_rate_filter_by_r"][f"{r:g}"] > c["collision_rate_cvae"]
                                                       for c in fails) for r in r_values},
            "mean_rate_on_failed_cases": {"cvae": float(np.mean([c["collision_rate_cvae"] for c in fails])) if fails else None,
                                          **{f"filter_r{r:g}": float(np.mean([c["collision_rate_filter_by_r"][f"{r:g}"] for c in fails]))
                                             if fails else None for r in r_values}},
            "cases": cases}
