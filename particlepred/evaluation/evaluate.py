"""``particlepred evaluate``: every method scored on the same windows, in one run."""

from __future__ import annotations

import numpy as np
import torch

from particlepred.errors import DataError
from particlepred.evaluation.baselines import constant_velocity
from particlepred.evaluation.metrics import (collision_rate, coverage90, energy_score_steps, min_ade_fde,
                                            rmse_table)
from particlepred.learning.features import ROLES, kf_prior


def _entry(routeset, r):
    return int(routeset.paths[r].lanelets[0])


def entrance_mask(scenes, routeset, entrance):
    """Windows whose ego enters from the lanelet ``entrance`` (the first lanelet of its route)."""
    return np.array([_entry(routeset, r) == int(entrance) for r in scenes.ego_route], dtype=bool)


def _method(pred, ego, gt, now, psi0, dims, samples=False):
    """Metrics of one method. pred/ego: (W, N, F, 2) samples (N = 1 for point methods)."""
    out = {"rmse": {}, "rmse_std": {}, "min_ade": {}, "min_fde": {}}
    for role, s in (("pred", pred), ("ego", ego)):
        point = s.mean(1)
        out["rmse"][role], out["rmse_std"][role] = rmse_table(point, gt[role])
        out["min_ade"][role], out["min_fde"][role] = min_ade_fde(s, gt[role], k=6 if samples else 1)
    full = {r: np.concatenate([np.broadcast_to(now[r][:, None, None], s.shape[:2] + (1, 2)), s], 2)
            for r, s in (("pred", pred), ("ego", ego))}
    out["collision_rate"] = collision_rate(full["pred"], psi0["pred"], dims["pred"], full["ego"], psi0["ego"], dims["ego"])
    return out


WORSE_THAN_PRIOR_M = {5: 0.5, 15: 2.0}  # per horizon (steps): how much worse than KF-CA counts as a tail
ES_SAMPLES = 100  # trajectories per window in the energy score


def _probabilistic(samples, gt, rng):
    """coverage90 and the energy score per step (F,) of sample sets (W, N, F, 2)."""
    cov = coverage90(samples, gt).mean(0)
    es = np.mean([energy_score_steps(s, g, rng, ES_SAMPLES) for s, g in zip(samples, gt)], axis=0)
    return cov.tolist(), es.tolist()


def situations(batch):
    """Each window's situation in the pair frame, by the vehicles' arc length s relative to
    the cross point: the ego on its entry (s < -5 m), at the cross point (``|s| <= 5 m``) or past
    it; the pred before the cross point or past it (the frame does not say whether a pred
    past it stays on the ring or leaves)."""
    s_pred, s_ego = batch.s_now[:, 0], batch.s_now[:, 1]
    return {"ego_entry": s_ego < -5.0, "ego_cross_point": np.abs(s_ego) <= 5.0, "ego_past": s_ego > 5.0,
            "pred_before_cross_point": s_pred < 0.0, "pred_past_cross_point": s_pred >= 0.0}


def evaluate(predictor, scenes, routeset, n_samples=100, seed=0):
    """Score the CVAE (mean of ``n_samples``), constant velocity and KF-CA on ``scenes``.

    Returns
    -------
    result : dict
        ``{"n_windows", "horizon_s", "methods": {"cvae", "cv", "kf_ca"}}``, each method with
        ``rmse`` and ``rmse_std`` per step for ego and pred, ``min_ade``/``min_fde`` (K = 6
        samples for the CVAE, the single prediction otherwise) and ``collision_rate``.
    samples : dict
        The CVAE's output (see :meth:`CVAEPredictor.sample`), for figures.
    """
    if scenes.n_windows == 0:
        raise DataError("no windows to evaluate (no interacting pairs in the selected recordings)")
    a, H = scenes.arrays, scenes.n_hist
    F = predictor.n_future
    if a["ego_xy"].shape[1] - H < F:
        raise DataError(f"the scenes hold {a['ego_xy'].shape[1] - H} future steps; the model predicts {F}")
    batch = predictor.batch(scenes, routeset, "posterior")
    out = predictor.sample(batch, routeset, n_samples, torch.Generator().manual_seed(seed))
    gt = {r: a[f"{r}_xy"][:, H : H + F] for r in ROLES}
    now = {r: a[f"{r}_xy"][:, H - 1] for r in ROLES}
    psi0 = {r: a[f"{r}_psi"][:, H - 1] for r in ROLES}
    dims = {r: a[f"{r}_dims"] for r in ROLES}
    methods = {"cvae": _method(out["xy"][:, :, 0], out["xy"][:, :, 1], gt, now, psi0, dims, samples=True)}
    cv = {r: constant_velocity(now[r], a[f"{r}_v"][:, H - 1], F)[:, None] for r in ROLES}
    methods["cv"] = _method(cv["pred"], cv["ego"], gt, now, psi0, dims)
    # the model's own prior: its KF, or with a noise prior the KF of each window's level
    kf = {r: kf_prior(scenes, j, F, predictor.kf, predictor.noise_prior)[0][:, None] for j, r in enumerate(ROLES)}
    methods["kf_ca"] = _method(kf["pred"], kf["ego"], gt, now, psi0, dims)
    _probabilistic_scores(methods, predictor, batch, out, kf, gt, seed)
    result = {"n_windows": int(scenes.n_windows), "horizon_s": round(F * 0.2, 6), "methods": methods}
    return result, out


def _probabilistic_scores(methods, predictor, batch, out, kf, gt, seed):
    """The CVAE's tails against its prior, its calibration and a proper score, beside a KF-CA
    Gaussian of calibrated spread (``kf_ca_gauss``; only with a calibrated model, whose
    calibration holds the spread)."""
    F = predictor.n_future
    rng = np.random.default_rng(seed)
    cv, sit = methods["cvae"], situations(batch)
    cv["worse_than_prior_rate"], cv["coverage90"], cv["energy_score"], cv["coverage90_by_situation"] = {}, {}, {}, {}
    thr = WORSE_THAN_PRIOR_M.get(F, 0.1 * F)
    cal = predictor.calibration
    gauss = {"coverage90": {}, "energy_score": {}} if cal is not None else None
    for j, role in enumerate(ROLES):
        smp = out["xy"][:, :, j]
        e_c = np.hypot(*(smp.mean(1)[:, -1] - gt[role][:, -1]).T)
        e_k = np.hypot(*(kf[role][:, 0, -1] - gt[role][:, -1]).T)
        cv["worse_than_prior_rate"][role] = float(np.mean(e_c - e_k > thr))
        cv["coverage90"][role], cv["energy_score"][role] = _probabilistic(smp, gt[role], rng)
        inside = coverage90(smp, gt[role])
        cv["coverage90_by_situation"][role] = {k: {"n_windows": int(m.sum()), "coverage90": inside[m].mean(0).tolist()}
                                               for k, m in sit.items() if k.startswith(role) and m.any()}
        if gauss is not None:
            draws = kf[role][:, 0][:, None] + rng.standard_normal((len(smp), ES_SAMPLES, F, 2)) * cal.kf_sigma[j][None, None, :, None]
            gauss["coverage90"][role], gauss["energy_score"][role] = _probabilistic(draws, gt[role], rng)
    cv["worse_than_prior_threshold_m"] = thr
    if gauss is not None:
        methods["kf_ca_gauss"] = gauss
