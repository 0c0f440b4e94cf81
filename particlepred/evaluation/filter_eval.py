"""The prediction filter on held-out recordings, streamed pair by pair as it runs online.

Each (ego, pred) pair's windows are stepped in time order, the ego's recorded future being its
plan, by three filters with the same per-pair seed:

- ``filter``: the regime posterior over ρ with the IRL/MPC rational density;
- ``filter_learned_only``: r = 0, the CVAE conditioned on the plan (the filter's learned part);
- ``filter_null_rational``: the same ρ machinery with the rational density replaced by a KF-CA
  Gaussian of calibrated spread (:class:`~particlepred.smc.densities.NullDensity`): whether
  the IRL/MPC adds information, or whether any second, broad density would do as well.

Scored on the pred against its recorded future: RMSE of the resampled set's mean, the set's
expected ADE, minADE / minFDE over 6 particles drawn from it, the collision rate against the
plan, ``log_evidence_per_step`` (the mean log predictive density of each new observation under
the method's own predictive distribution: the regime mixture, or the learned density alone),
and over the whole horizon the energy score of the set, the coverage of its 90 % region per
step (the sample-covariance ellipse of the set's positions at that step) and the negative log
predictive density of the recorded future per step (``horizon_nll``, under a kernel density of
the set, :func:`horizon_nll`). Every metric is also
given on the ``interacting`` windows: a recorded footprint gap under 3 m within the horizon,
or a learned sample colliding with the plan.
"""

from __future__ import annotations

import numpy as np

from particlepred.evaluation.metrics import coverage90, energy_score, min_ade_fde, rmse_table
from particlepred.evaluation.shards import concat_rows
from particlepred.scenes.summary import recorded_gap
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.ratio import FixedRatio
from particlepred.stats import kde_logpdf

METHODS = ("filter", "filter_learned_only", "filter_null_rational")


def pair_seed(seed, key):
    """A seed per pair (recording, ego, pred), so a stride or a shard gives the same numbers."""
    return int(np.random.SeedSequence([int(seed)] + [int(k) for k in key]).generate_state(1)[0])


def horizon_nll(samples, truth, floor_m=0.01):
    """Negative log predictive density of the truth (F, 2) per step (F,), under a Gaussian
    kernel density of the set's positions (N, F, 2) at that step.

    The kernel's covariance follows Scott's rule in two dimensions, the set's covariance times
    n^(-1/3), with n the number of distinct particles (resampling copies them), plus
    ``floor_m`` squared so that a set collapsed on one point still has a density.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> x = rng.standard_normal((2000, 1, 2))
    >>> bool(abs(horizon_nll(x, np.zeros((1, 2)))[0] - np.log(2 * np.pi)) < 0.2)  # N(0, I) at 0, widened by the kernel
    True
    """
    out = np.zeros(truth.shape[0])
    for t in range(truth.shape[0]):
        pts = samples[:, t]
        n = len(np.unique(pts, axis=0))
        S = np.cov(pts.T) * n ** (-1.0 / 3.0) + floor_m**2 * np.eye(2)
        out[t] = -kde_logpdf(truth[t][None], pts, np.full(len(pts), 1.0 / len(pts)), S)[0]
    return out


def _summary(rows, idx):
    if not len(idx):
        return {"n_windows": 0}
    pick = lambda k: [rows[k][i] for i in idx]  # noqa: E731
    rmse, rmse_std = rmse_table(np.array(pick("mean")), np.array(pick("gt")))
    made, mfde = min_ade_fde(np.array(pick("six")), np.array(pick("gt")), k=6)
    ev = [v for v in pick("evidence") if np.isfinite(v)]
    return {"n_windows": int(len(idx)), "rmse": {"pred": rmse}, "rmse_std": {"pred": rmse_std},
            "expected_ade": float(np.mean(pick("eade"))), "min_ade": {"pred": made}, "min_fde": {"pred": mfde},
            "collision_rate": float(np.mean(pick("coll"))),
            "log_evidence_per_step": float(np.mean(ev)) if ev else None, "n_evidence_steps": len(ev),
            "energy_score": float(np.mean(pick("es"))), "coverage90": np.mean(pick("cov"), axis=0).tolist(),
            "horizon_nll": np.mean(pick("nll"), axis=0).tolist(), "horizon_nll_mean": float(np.mean(pick("nll"))),
            "rho_mean": float(np.mean(pick("rho"))), "rational_share": float(np.mean(pick("share")))}


def _bootstrap(per_pair_a, per_pair_b, rng, n_boot=2000):
    """Paired bootstrap over pairs of the difference of mean evidence per step: (mean, lo, hi)."""
    # the methods assimilate the same observations of a pair (same seeds, same windows); a pair
    # whose counts differ is left out rather than paired by position
    keys = [k for k in per_pair_a if k in per_pair_b and len(per_pair_a[k]) and len(per_pair_a[k]) == len(per_pair_b[k])]
    da = np.array([np.sum(np.array(per_pair_a[k]) - np.array(per_pair_b[k])) for k in keys])
    n = np.array([len(per_pair_a[k]) for k in keys])
    if not len(keys):
        return None
    draws = rng.integers(0, len(keys), (n_boot, len(keys)))
    stats = da[draws].sum(1) / n[draws].sum(1)
    return {"mean": float(da.sum() / n.sum()), "ci95": [float(np.quantile(stats, 0.025)), float(np.quantile(stats, 0.975))],
            "n_pairs": len(keys)}


def evaluate_filter(predictor, cost_model, scenes, routeset, n_particles=1000, seed=0, pair_stride=1,
                    methods=METHODS, bandwidths=(), plan="recorded", **filter_kw):
    """Stream every ``pair_stride``-th pair of ``scenes`` through each method.

    ``plan``: ``"recorded"`` (the ego's recorded future, which reacts to the pred and so leaks
    a little of the answer) or ``"constant-speed"`` (the counterfactual ego holding its current
    velocity).

    Returns
    -------
    dict
        One entry per method (metrics of :func:`_summary`, with ``interacting`` inside), and
        ``n_pairs``, ``n_windows``, ``evidence_gain`` (paired bootstrap of the filter's log
        evidence per step over each other method's), ``log_l`` (per method with a regime, per
        pair: the (log p_R, log p_L) pairs of every assimilated observation, for fitting ρ₀ and
        λ) and, with ``bandwidths``, ``log_l_learned_by_bandwidth``. The same as
        :func:`filter_summary` of :func:`filter_rows` on the pairs' recordings one by one
        (what ``particlepred evaluate --filter`` runs, with or without ``--workers``).
    """
    pairs = stride_pairs(scenes, pair_stride)
    part = filter_rows(predictor, cost_model, scenes, routeset, pairs, n_particles, seed, methods, bandwidths, plan,
                       **filter_kw)
    return filter_summary([part], seed)


def stride_pairs(scenes, pair_stride=1):
    """Every ``pair_stride``-th pair (file, ego, pred) of ``scenes``, in key order (P, 3)."""
    return np.unique(scenes.pair_keys(), axis=0)[::pair_stride]


def filter_rows(predictor, cost_model, scenes, routeset, pairs, n_particles=1000, seed=0, methods=METHODS,
                bandwidths=(), plan="recorded", **filter_kw):
    """The per-window pieces of :func:`evaluate_filter` for ``pairs`` (P, 3), each streamed with
    its own seed (:func:`pair_seed`), so pieces of different recordings merge
    (:func:`filter_summary`) into what one run over all of them gives."""
    a, H = scenes.arrays, scenes.n_hist
    F = predictor.n_future
    if plan not in ("recorded", "constant-speed"):
        raise ValueError(f"plan must be 'recorded' or 'constant-speed', got {plan!r}")
    t = 0.2 * np.arange(1, F + 1)
    plans = (a["ego_xy"][:, H : H + F] if plan == "recorded"
             else a["ego_xy"][:, H - 1, None] + a["ego_v"][:, H - 1, None] * t[None, :, None])
    rows, per_pair, log_l, by_bw = {}, {}, {}, {float(h): [] for h in bandwidths}
    inter = []
    for name in methods:
        rows[name] = {k: [] for k in ("mean", "gt", "six", "eade", "coll", "evidence", "es", "cov", "nll", "rho", "share")}
        per_pair[name], log_l[name] = {}, []
        for pk in pairs:
            ws = scenes.pair_windows(pk)
            ps = pair_seed(seed, pk)
            rng = np.random.default_rng(ps)
            kw = dict(filter_kw)
            if name == "filter_learned_only":
                kw["ratio"] = FixedRatio(0.0)
            if name == "filter_null_rational":
                kw["rational"] = "null"
            f = PredictionFilter(predictor, cost_model, routeset, n_particles=n_particles, seed=ps, **kw)
            key = tuple(int(v) for v in pk)
            per_pair[name][key], seq = [], []
            r_ = rows[name]
            for k, w in enumerate(ws):
                if k and a["t0"][w] - a["t0"][ws[k - 1]] != 2:  # not the next 0.2 s (t0 in 10 Hz frames)
                    f.reset()
                if by_bw and name == "filter" and f._previous is not None:
                    obs = a["pred_xy"][w, H - 1]
                    lrn = f._previous[1]
                    floor = f.model.obs_floor_m**2 * np.eye(2)  # scored as the filter scores it
                    for h in by_bw:
                        by_bw[h].append(float(type(lrn)(lrn.xy, lrn.weights, h).logpdf_xy(0, obs[None], floor)[0]))
                r = f.step(scenes, w, ego_plan=plans[w])
                if np.isfinite(r.log_l).all():
                    seq.append(r.log_l)
                    ev = r.log_l[1] if name == "filter_learned_only" else r.log_evidence
                else:
                    ev = float("nan")
                if np.isfinite(ev):
                    per_pair[name][key].append(ev)
                gt = a["pred_xy"][w, H : H + F]
                r_["mean"].append(r.pred_xy.mean(0))
                r_["gt"].append(gt)
                r_["six"].append(r.pred_xy[rng.choice(len(r.pred_xy), 6, replace=False)])
                r_["eade"].append(float(np.hypot(*(r.pred_xy - gt).transpose(2, 0, 1)).mean()))
                r_["coll"].append(r.collision_rate)
                r_["evidence"].append(ev)
                r_["es"].append(energy_score(r.pred_xy, gt, rng))
                r_["cov"].append(coverage90(r.pred_xy, gt))
                r_["nll"].append(horizon_nll(r.pred_xy, gt))
                r_["rho"].append(r.rho_mean)
                r_["share"].append(r.rational_share)
                if name == methods[0]:  # the same windows for every method
                    inter.append(bool(recorded_gap(scenes, w, F) < 3.0 or r.collision_rate_learned > 0))
            log_l[name].append(np.array(seq).reshape(-1, 2).tolist())
    return {"methods": list(methods), "rows": rows, "interacting": inter, "per_pair": per_pair, "log_l": log_l,
            "by_bw": by_bw, "n_pairs": int(len(pairs))}


def filter_summary(parts, seed=0):
    """:func:`evaluate_filter`'s result from the pieces of :func:`filter_rows`, one part per
    recording in key order (the bootstrap of the evidence gain drawn from ``seed``)."""
    methods = parts[0]["methods"]
    out = {}
    interacting = np.array(concat_rows([p["interacting"] for p in parts]), bool)
    for name in methods:
        rows = concat_rows([p["rows"][name] for p in parts])
        out[name] = _summary(rows, np.arange(len(rows["gt"])))
        out[name]["interacting"] = _summary(rows, np.flatnonzero(interacting))
    per_pair = {name: {k: v for p in parts for k, v in p["per_pair"][name].items()} for name in methods}
    rng = np.random.default_rng(seed)
    gains = {other: _bootstrap(per_pair["filter"], per_pair[other], rng) for other in methods
             if other != "filter" and "filter" in methods}
    log_l = concat_rows([p["log_l"] for p in parts])
    out.update(n_pairs=int(sum(p["n_pairs"] for p in parts)), n_windows=int(len(interacting)), evidence_gain=gains,
               log_l=log_l)
    by_bw = concat_rows([p["by_bw"] for p in parts])
    if by_bw:
        out["log_l_learned_by_bandwidth"] = {str(h): float(np.mean(v)) for h, v in by_bw.items()}
    return out
