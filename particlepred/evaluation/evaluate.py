"""``particlepred evaluate``: every method scored on the same windows, in one run."""

from __future__ import annotations

import numpy as np
import torch

from particlepred.errors import DataError
from particlepred.evaluation.baselines import constant_velocity, kf_ca
from particlepred.evaluation.metrics import collision_rate, min_ade_fde, rmse_table
from particlepred.learning.features import ROLES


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
    kf = {r: kf_ca(a[f"{r}_xy"][:, :H], a[f"{r}_v"][:, 0], F, predictor.kf[j])[:, None] for j, r in enumerate(ROLES)}
    methods["kf_ca"] = _method(kf["pred"], kf["ego"], gt, now, psi0, dims)
    result = {"n_windows": int(scenes.n_windows), "horizon_s": round(F * 0.2, 6), "methods": methods}
    return result, out
