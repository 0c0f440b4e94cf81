"""``stream``: the prediction filter along one pair of a recording, as recorded or closed-loop."""

from __future__ import annotations

import numpy as np

from particlepred.cli.common import _load_routes, _scenes_for, check_horizons, parse_pair, write_json
from particlepred.errors import ParticlepredError


def _stream_pair(scenes, rs, pred, cost, pair=None, n_particles=1000, seed=0, quiet=False, forgetting=0.0,
                 rho0=None, switch_rate=None, follows="recorded", switch_every=10, concentration=None, separation=0,
                 **filter_kw):
    """Run the filter along one pair of ``scenes`` (default: the longest stream); ``filter_kw``
    go to :class:`~particlepred.smc.filter.PredictionFilter`. With ``follows`` other than
    ``"recorded"`` the pred's observed positions after the first window are drawn from the named
    hypothesis of the filter's own last prediction (the ego stays as recorded). ``cost`` is the
    :class:`~particlepred.planning.costmodel.CostModel`. With ``separation`` > 0 each step also
    reports how well its next observation can tell the hypotheses apart
    (:func:`~particlepred.experiments.streams.separation` on that many draws each, from a
    generator of its own, so the stream is the same with or without it)."""
    from particlepred.experiments.streams import separation as separation_of, stream_pair
    from particlepred.smc.filter import PredictionFilter
    from particlepred.smc.regime import RegimePosterior, pretrained_settings

    keys = scenes.pair_keys()
    pairs, counts = np.unique(keys, axis=0, return_counts=True)
    if pair is not None:
        sel = np.flatnonzero((pairs[:, 1] == pair[0]) & (pairs[:, 2] == pair[1]))
        if not len(sel):
            raise ParticlepredError(f"no pair with ego {pair[0]} and pred {pair[1]}")
        chosen = pairs[sel[0]]
    else:
        chosen = pairs[np.argmax(counts)]
    ws = scenes.pair_windows(chosen)
    d = pretrained_settings(pred.n_future, filter_kw.get("rational", "irl"))
    ratio = RegimePosterior.from_settings(d, rho0, switch_rate, concentration, forgetting=forgetting)
    f = PredictionFilter(pred, cost, rs, n_particles=n_particles, seed=seed, ratio=ratio, **filter_kw)
    seps = {}
    if separation:
        sep_rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E9]))

        def after_step(filt, k):
            seps[k] = separation_of(filt._previous, separation, sep_rng, floor_m=filt.model.obs_floor_m)
    results, who = stream_pair(f, scenes, ws, follows, switch_every, np.random.default_rng(seed + 1),
                               after_step=after_step if separation else None)
    steps = []
    for k, (w, r, h) in enumerate(zip(ws, results, who)):
        step = {"t": round(float(scenes.t0[w] - scenes.t0[ws[0]]) * 0.1, 6), "rho_mean": r.rho_mean,
                "rho_ci90": list(r.rho_ci90), "p_rational_now": r.p_rational_now, "r": r.r, "n_s": r.n_s,
                "n_opt": r.n_opt, "rational_share": r.rational_share, "ess": r.ess,
                "collision_rate": r.collision_rate, "widened": r.widened, "mpc_fallback": r.mpc_fallback,
                "log_l": [None if not np.isfinite(v) else float(v) for v in r.log_l]}
        if follows != "recorded":
            step["follows"] = h
        if k - 1 in seps:  # the separation of the prediction this step's observation was scored under
            step["separation"] = seps[k - 1]
        steps.append(step)
        if not quiet:
            print(f"  t={step['t']:4.1f} s  rho {r.rho_mean:.3f} [{r.rho_ci90[0]:.3f}, {r.rho_ci90[1]:.3f}]  "
                  f"P(R now) {r.p_rational_now:.3f}  N_s {r.n_s:4d}  N_R {r.n_opt:4d}  ESS {r.ess:7.1f}  "
                  f"collision {r.collision_rate:.3f}" + (f"  follows {h}" if h else "")
                  + ("  separation R {rational[median]:+.2f} ({rational[mean]:+.2f}), L {learned[median]:+.2f} "
                     "({learned[mean]:+.2f})".format(**step["separation"]) if "separation" in step else ""))
    posts = [r.rho_posterior for r in results]
    out = {"file": scenes.meta["files"][int(chosen[0])], "ego_id": int(chosen[1]), "pred_id": int(chosen[2]),
           "rho0": ratio.rho0, "switch_rate": ratio.switch_rate, "concentration": ratio.concentration,
           "pred_follows": follows, "steps": steps}
    return out, posts


def cmd_stream(args):
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.planning.irl import CostModel
    from particlepred.viz import plot_rho_history, save_figure

    pred, cost = CVAEPredictor.load(args.model), CostModel.load(args.irl)
    check_horizons(cost, pred, args)
    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)[:1]
    scenes = _scenes_for(files, rs, pred.n_future)
    if scenes.n_windows == 0:
        raise ParticlepredError(f"{files[0]}: no interacting pairs to stream")
    pair = parse_pair(args.pair) if args.pair else None
    out, posts = _stream_pair(scenes, rs, pred, cost, pair, args.n_particles, args.seed, forgetting=args.forgetting,
                              rho0=args.rho0, switch_rate=args.switch_rate, concentration=args.concentration,
                              follows=args.pred_follows, separation=args.separation,
                              switch_every=args.switch_every, obs_sigma_m=args.obs_sigma, weighting=args.weighting)
    out.update(scenario=args.scenario, forgetting=args.forgetting, obs_sigma_m=args.obs_sigma, weighting=args.weighting)
    if args.json:
        write_json(out, args.json)
    if args.figure:
        save_figure(plot_rho_history(out["steps"], posteriors=posts,
                                     title=f"{out['file']}: ego {out['ego_id']}, pred {out['pred_id']}"), args.figure)


CONCENTRATIONS = (0.5, 1.0, 2.0, 5.0, 20.0)  # the Beta prior's a + b, fitted with rho0 and the rate


def cmd_fit_regime(args):
    """ρ₀ and λ (for the IRL rational hypothesis and for the null), the learned density's
    bandwidth and the null's spread, all on the given (validation) recordings."""
    import json
    import os

    from particlepred._atomic import atomic_path
    from particlepred.evaluation.filter_eval import evaluate_filter
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.planning.irl import CostModel
    from particlepred.stats import rms_per_axis
    from particlepred.planning.density import fit_scale
    from particlepred.smc.regime import fit_regime

    pred, cost = CVAEPredictor.load(args.model), CostModel.load(args.irl)
    check_horizons(cost, pred, args)
    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    sc = _scenes_for(files, rs, pred.n_future)
    if sc.n_windows == 0:
        raise ParticlepredError("no interacting pairs in the selected recordings")
    a, H, F = sc.arrays, sc.n_hist, pred.n_future
    sigma = rms_per_axis(pred.prior(sc, 0), a["pred_xy"][:, H : H + F])  # the null's spread about its mean
    scale = fit_scale(cost, sc, rs)  # the rational density's spread, calibrated like the null's
    grid = (0.001, 0.002, 0.003, 0.005, 0.01, 0.02, 0.05)
    # INTERACTION's positions are smoothed: 1 mm of observation noise, added to any tracker's own
    kw = dict(n_particles=args.n_particles, seed=args.seed, pair_stride=args.pair_stride, null_sigma_m=sigma,
              obs_sigma_m=0.001, rational_scale=scale, keep_tol_m=args.keep_tol)
    bw = evaluate_filter(pred, cost, sc, rs, methods=("filter",), bandwidths=grid, **kw)["log_l_learned_by_bandwidth"]
    h = float(max(bw, key=bw.get))
    ev = evaluate_filter(pred, cost, sc, rs, methods=("filter", "filter_null_rational"), bandwidth_m=h, **kw)
    out = {"format": "particlepred-regime-1", "horizon_s": round(F * 0.2, 6), "bandwidth_m": h,
           "obs_floor_m": 0.001, "keep_tol_m": args.keep_tol, "null_sigma_m": sigma.tolist(), "rational_scale": scale.tolist(),
           "bandwidth_loglik": bw}
    for name, key in (("irl", "filter"), ("null", "filter_null_rational")):
        streams = [np.array(s).reshape(-1, 2) for s in ev["log_l"][key] if len(s)]
        rho0, lam, conc, table = fit_regime(streams, concentrations=CONCENTRATIONS)
        out[name] = {"rho0": rho0, "switch_rate": lam, "concentration": conc,
                     "log_evidence_total": table[(rho0, lam, conc)], "n_steps": int(sum(len(s) for s in streams))}
    out.update(scenario=args.scenario, files=[os.path.basename(f)[:-4] for f in files], model=str(args.model),
               irl_cost=str(args.irl), command="particlepred " + " ".join(args.argv))
    with atomic_path(args.out) as tmp:
        with open(tmp, "w") as fh:
            json.dump(out, fh, indent=2)
            fh.write("\n")
    from particlepred import _manifest

    _manifest.record(args.out)
    print(f"bandwidth {h} m; irl: rho0 {out['irl']['rho0']:.2f}, switch rate {out['irl']['switch_rate']:g}/s, "
          f"concentration {out['irl']['concentration']:g}; null: rho0 {out['null']['rho0']:.2f}, switch rate "
          f"{out['null']['switch_rate']:g}/s, concentration {out['null']['concentration']:g} -> {args.out}")
