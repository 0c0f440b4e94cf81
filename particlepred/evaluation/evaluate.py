"""``particlepred evaluate``: every method scored on the same windows, in one run.

The work is split by recording: :func:`cvae_rows` computes one recording's per-window pieces
(the CVAE's samples, each method's collisions, the energy scores), with seeds of that
recording (:func:`~particlepred.evaluation.shards.shard_seed`), and :func:`cvae_summary`
computes every metric once, on their concatenation in recording order. The serial run and a
sharded one (:mod:`particlepred.evaluation.engine`) do exactly this, so they agree bit for bit.
"""

from __future__ import annotations

import numpy as np
import torch

from particlepred.errors import DataError
from particlepred.evaluation.baselines import constant_velocity
from particlepred.evaluation.metrics import collision_hits, coverage90, energy_score_steps, min_ade_fde, rmse_table
from particlepred.evaluation.shards import CVAE_STREAM, SCORE_STREAM, by_recording, concat_rows, recording_of, shard_seed
from particlepred.learning.features import ROLES, kf_prior


def _entry(routeset, r):
    return int(routeset.paths[r].lanelets[0])


def entrance_mask(scenes, routeset, entrance):
    """Windows whose ego enters from the lanelet ``entrance`` (the first lanelet of its route)."""
    return np.array([_entry(routeset, r) == int(entrance) for r in scenes.ego_route], dtype=bool)


WORSE_THAN_PRIOR_M = {5: 0.5, 15: 2.0}  # per horizon (steps): how much worse than KF-CA counts as a tail
ES_SAMPLES = 100  # trajectories per window in the energy score


def _energy_rows(samples, gt, rng):
    """The energy score per window and step (W, F) of sample sets (W, N, F, 2)."""
    return np.array([energy_score_steps(s, g, rng, ES_SAMPLES) for s, g in zip(samples, gt)]).reshape(len(gt), -1)


def situations(batch):
    """Each window's situation in the pair frame, by the vehicles' arc length s relative to
    the cross point: the ego on its entry (s < -5 m), at the cross point (``|s| <= 5 m``) or past
    it; the pred before the cross point or past it (the frame does not say whether a pred
    past it stays on the ring or leaves)."""
    s_now = batch["s_now"] if isinstance(batch, dict) else batch.s_now  # a batch, or cvae_rows' pieces
    s_pred, s_ego = s_now[:, 0], s_now[:, 1]
    return {"ego_entry": s_ego < -5.0, "ego_cross_point": np.abs(s_ego) <= 5.0, "ego_past": s_ego > 5.0,
            "pred_before_cross_point": s_pred < 0.0, "pred_past_cross_point": s_pred >= 0.0}


def _futures(scenes, F):
    a, H = scenes.arrays, scenes.n_hist
    return ({r: a[f"{r}_xy"][:, H : H + F] for r in ROLES}, {r: a[f"{r}_xy"][:, H - 1] for r in ROLES},
            {r: a[f"{r}_psi"][:, H - 1] for r in ROLES}, {r: a[f"{r}_dims"] for r in ROLES})


def _hits(pred, ego, now, psi0, dims):
    """Whether each joint sample (W, N) of pred/ego futures (W, N, F, 2) collides."""
    full = {r: np.concatenate([np.broadcast_to(now[r][:, None, None], s.shape[:2] + (1, 2)), s], 2)
            for r, s in (("pred", pred), ("ego", ego))}
    return collision_hits(full["pred"], psi0["pred"], dims["pred"], full["ego"], psi0["ego"], dims["ego"])


def check_scenes(predictor, scenes):
    """One line where ``scenes`` cannot be scored by ``predictor``: no windows, or fewer future
    steps than it predicts."""
    if scenes.n_windows == 0:
        raise DataError("no windows to evaluate (no interacting pairs in the selected recordings)")
    have = scenes.arrays["ego_xy"].shape[1] - scenes.n_hist
    if have < predictor.n_future:
        raise DataError(f"the scenes hold {have} future steps; the model predicts {predictor.n_future}")


def cvae_rows(predictor, scenes, routeset, n_samples=100, seed=0):
    """The per-window pieces of every score on the windows of one recording.

    Its own seeds (:func:`~particlepred.evaluation.shards.shard_seed` of ``seed`` and the
    recording's name): the CVAE's latents, then the energy scores' subsets and the KF-CA
    Gaussian's draws, so the pieces do not depend on which other recordings run, or where.

    Returns
    -------
    dict
        ``xy`` (W, N, 2, F, 2), ``routes`` and ``s0`` (W, 2) of the CVAE's samples (roles pred,
        ego), ``s_now`` (W, 2), ``kf`` and ``cv`` (W, 2, F, 2), ``hits`` per method (W, N) and ``es`` per role
        (W, F); with a calibrated model ``gauss_es`` and ``gauss_in`` per role (W, F).
    """
    F = predictor.n_future
    a, H = scenes.arrays, scenes.n_hist
    ss = shard_seed(seed, recording_of(scenes))
    batch = predictor.batch(scenes, routeset, "posterior")
    gen = torch.Generator().manual_seed(int(ss[CVAE_STREAM].generate_state(1)[0]))
    out = predictor.sample(batch, routeset, n_samples, gen)
    gt, now, psi0, dims = _futures(scenes, F)
    # the KF-CA baseline: the model's own KF (with a noise prior, that of each window's level),
    # its filtered state extrapolated as it is (the model's prior may bound its turn: predictor.prior)
    kf = {r: kf_prior(scenes, j, F, predictor.kf, predictor.noise_prior)[0] for j, r in enumerate(ROLES)}
    cv = {r: constant_velocity(now[r], a[f"{r}_v"][:, H - 1], F) for r in ROLES}
    xy = out["xy"]
    rows = {"xy": xy, "routes": out["routes"], "s0": out["s0"], "s_now": batch.s_now,
            "kf": np.stack([kf[r] for r in ROLES], 1), "cv": np.stack([cv[r] for r in ROLES], 1),
            "hits": {"cvae": _hits(xy[:, :, 0], xy[:, :, 1], now, psi0, dims),
                     "cv": _hits(cv["pred"][:, None], cv["ego"][:, None], now, psi0, dims),
                     "kf_ca": _hits(kf["pred"][:, None], kf["ego"][:, None], now, psi0, dims)},
            "es": {}}
    rng = np.random.default_rng(ss[SCORE_STREAM])
    cal = predictor.calibration
    if cal is not None:
        rows["gauss_es"], rows["gauss_in"] = {}, {}
    for j, role in enumerate(ROLES):
        rows["es"][role] = _energy_rows(xy[:, :, j], gt[role], rng)
        if cal is not None:
            draws = kf[role][:, None] + rng.standard_normal((len(xy), ES_SAMPLES, F, 2)) * cal.kf_sigma[j][None, None, :, None]
            rows["gauss_in"][role] = coverage90(draws, gt[role])
            rows["gauss_es"][role] = _energy_rows(draws, gt[role], rng)
    return rows


def _method(pred, ego, gt, hits, samples=False):
    """Metrics of one method. pred/ego: (W, N, F, 2) samples (N = 1 for point methods)."""
    out = {"rmse": {}, "rmse_std": {}, "min_ade": {}, "min_fde": {}}
    for role, s in (("pred", pred), ("ego", ego)):
        out["rmse"][role], out["rmse_std"][role] = rmse_table(s.mean(1), gt[role])
        out["min_ade"][role], out["min_fde"][role] = min_ade_fde(s, gt[role], k=6 if samples else 1)
    out["collision_rate"] = float(hits.mean())
    return out


def cvae_summary(predictor, scenes, parts):
    """Every method's metrics from the pieces of :func:`cvae_rows`, one part per recording in
    the order of ``scenes`` (the windows of all of them, in that order).

    Returns
    -------
    result : dict
        ``{"n_windows", "horizon_s", "methods": {"cvae", "cv", "kf_ca"}}``, each method with
        ``rmse`` and ``rmse_std`` per step for ego and pred, ``min_ade``/``min_fde`` (K = 6
        samples for the CVAE, the single prediction otherwise) and ``collision_rate``; the
        CVAE's tails, coverage and energy score; ``kf_ca_gauss`` with a calibrated model.
    samples : dict
        The CVAE's ``xy``, ``routes`` and ``s0`` (see :meth:`CVAEPredictor.sample`), for figures.
    """
    F = predictor.n_future
    rows = concat_rows(parts)
    gt = _futures(scenes, F)[0]
    xy, kf = rows["xy"], {r: rows["kf"][:, j] for j, r in enumerate(ROLES)}
    cv = {r: rows["cv"][:, j][:, None] for j, r in enumerate(ROLES)}
    methods = {"cvae": _method(xy[:, :, 0], xy[:, :, 1], gt, rows["hits"]["cvae"], samples=True),
               "cv": _method(cv["pred"], cv["ego"], gt, rows["hits"]["cv"]),
               "kf_ca": _method(kf["pred"][:, None], kf["ego"][:, None], gt, rows["hits"]["kf_ca"])}
    _probabilistic_scores(methods, predictor, rows, kf, gt)
    result = {"n_windows": int(scenes.n_windows), "horizon_s": round(F * 0.2, 6), "methods": methods}
    return result, {k: rows[k] for k in ("xy", "routes", "s0")}


def _probabilistic_scores(methods, predictor, rows, kf, gt):
    """The CVAE's tails against its prior, its calibration and a proper score, beside a KF-CA
    Gaussian of calibrated spread (``kf_ca_gauss``; only with a calibrated model, whose
    calibration holds the spread)."""
    F = predictor.n_future
    cv, sit = methods["cvae"], situations(rows)
    cv["worse_than_prior_rate"], cv["coverage90"], cv["energy_score"], cv["coverage90_by_situation"] = {}, {}, {}, {}
    thr = WORSE_THAN_PRIOR_M.get(F, 0.1 * F)
    gauss = {"coverage90": {}, "energy_score": {}} if "gauss_es" in rows else None
    for j, role in enumerate(ROLES):
        smp = rows["xy"][:, :, j]
        e_c = np.hypot(*(smp.mean(1)[:, -1] - gt[role][:, -1]).T)
        e_k = np.hypot(*(kf[role][:, -1] - gt[role][:, -1]).T)
        cv["worse_than_prior_rate"][role] = float(np.mean(e_c - e_k > thr))
        inside = coverage90(smp, gt[role])
        cv["coverage90"][role] = inside.mean(0).tolist()
        cv["energy_score"][role] = np.mean(rows["es"][role], axis=0).tolist()
        cv["coverage90_by_situation"][role] = {k: {"n_windows": int(m.sum()), "coverage90": inside[m].mean(0).tolist()}
                                               for k, m in sit.items() if k.startswith(role) and m.any()}
        if gauss is not None:
            gauss["coverage90"][role] = rows["gauss_in"][role].mean(0).tolist()
            gauss["energy_score"][role] = np.mean(rows["gauss_es"][role], axis=0).tolist()
    cv["worse_than_prior_threshold_m"] = thr
    if gauss is not None:
        methods["kf_ca_gauss"] = gauss


def evaluate(predictor, scenes, routeset, n_samples=100, seed=0):
    """Score the CVAE (mean of ``n_samples``), constant velocity and KF-CA on ``scenes``.

    Recording by recording (:func:`cvae_rows`), then once on all of them
    (:func:`cvae_summary`): what ``particlepred evaluate`` computes, with or without
    ``--workers``. The windows are taken in recording order (``scenes.take`` of a stable sort
    by recording; the order they have when built), which the returned samples follow.

    Returns
    -------
    result : dict
        See :func:`cvae_summary`.
    samples : dict
        The CVAE's ``xy``, ``routes`` and ``s0``, for figures.

    Examples
    --------
    >>> from particlepred.learning.predictor import CVAEPredictor
    >>> from particlepred.resources import embedded_scenes, models_dir
    >>> rs, sc = embedded_scenes()
    >>> pred = CVAEPredictor.load(models_dir() / "cvae-ft-1s")
    >>> result, samples = evaluate(pred, sc.take(slice(0, 40)), rs, n_samples=10)
    >>> result["n_windows"], samples["xy"].shape
    (40, (40, 10, 2, 5, 2))
    """
    check_scenes(predictor, scenes)
    order = np.argsort(scenes.arrays["file"], kind="stable")
    if (order != np.arange(len(order))).any():
        scenes = scenes.take(order)
    parts = [cvae_rows(predictor, sub, routeset, n_samples, seed) for sub in by_recording(scenes)]
    return cvae_summary(predictor, scenes, parts)
