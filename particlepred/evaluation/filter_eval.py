"""The prediction filter on held-out recordings, streamed pair by pair as it runs online.

Each (ego, pred) pair's windows are stepped in time order by one filter with the ρ posterior
(``"filter"``) and, with the same seed, by the same filter at r = 0 (``"learned"``: the CVAE
conditioned on the plan, the filter's pure-learning part), the ego's recorded future being its
plan. Both are scored on the pred against its recorded future: RMSE of the resampled set's
mean, the set's expected ADE, minADE / minFDE over 6 particles drawn from it, and the
collision rate of the set against the plan. This measures what the rational particles cost
in accuracy on real traffic, where no recorded future collides.
"""

from __future__ import annotations

import numpy as np

from particlepred.evaluation.metrics import min_ade_fde, rmse_table
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.ratio import FixedRatio


def evaluate_filter(predictor, cost_model, scenes, routeset, n_particles=1000, seed=0, pair_stride=1, **filter_kw):
    """Stream every ``pair_stride``-th pair of ``scenes``; returns ``{"filter": ..., "learned": ...,
    "n_pairs", "n_windows", "log_evidence_per_step"}``, each method with ``rmse``/``rmse_std``
    (pred), ``expected_ade``, ``min_ade``/``min_fde`` (K = 6), ``collision_rate``, ``rho_mean``
    and ``rho_final_median``. A gap in a pair's windows restarts its stream.
    ``log_evidence_per_step`` is the filter's mean log density of each new observation under
    its ρ mixture: how well the ρ likelihood kernel explains the streams (the criterion
    ``obs_sigma_m`` was chosen by)."""
    a, H = scenes.arrays, scenes.n_hist
    pairs = np.unique(scenes.pair_keys(), axis=0)[::pair_stride]
    rng = np.random.default_rng(seed)
    out, evidence = {}, []
    for name in ("filter", "learned"):
        mean_xy, gt_xy, six, eade, coll, rho, rho_last = [], [], [], [], [], [], []
        for pk in pairs:
            ws = scenes.pair_windows(pk)
            ratio = FixedRatio(0.0) if name == "learned" else None
            f = PredictionFilter(predictor, cost_model, routeset, n_particles=n_particles, ratio=ratio, seed=seed, **filter_kw)
            for k, w in enumerate(ws):
                if k and a["t0"][w] - a["t0"][ws[k - 1]] != 2:  # not the next 0.2 s (t0 in 10 Hz frames)
                    f.reset()
                r = f.step(scenes, w, ego_plan=a["ego_xy"][w, H:])
                if name == "filter" and r.ratio_updated:
                    evidence.append(r.log_evidence)
                gt = a["pred_xy"][w, H:]
                mean_xy.append(r.pred_xy.mean(0))
                gt_xy.append(gt)
                six.append(r.pred_xy[rng.choice(len(r.pred_xy), 6, replace=False)])
                eade.append(float(np.hypot(*(r.pred_xy - gt).transpose(2, 0, 1)).mean()))
                coll.append(r.collision_rate)
                rho.append(r.rho_mean)
            rho_last.append(r.rho_mean)
        rmse, rmse_std = rmse_table(np.array(mean_xy), np.array(gt_xy))
        made, mfde = min_ade_fde(np.array(six), np.array(gt_xy), k=6)
        out[name] = {"rmse": {"pred": rmse}, "rmse_std": {"pred": rmse_std}, "expected_ade": float(np.mean(eade)),
                     "min_ade": {"pred": made}, "min_fde": {"pred": mfde}, "collision_rate": float(np.mean(coll)),
                     "rho_mean": float(np.mean(rho)), "rho_final_median": float(np.median(rho_last))}
    out.update(n_pairs=int(len(pairs)), n_windows=int(len(gt_xy)),
               log_evidence_per_step=float(np.mean(evidence)) if evidence else None)
    return out
