"""``stream``: the prediction filter along one pair of a recording, as recorded or closed-loop."""

from __future__ import annotations

import numpy as np

from particlepred.cli.common import _load_routes, _scenes_for, write_json
from particlepred.errors import ParticlepredError

FOLLOWS = ("recorded", "rational", "learned", "switch")


def _hypothesis(follows, k, every):
    """Which hypothesis draws the observation assimilated at step k (k >= 1)."""
    if follows == "switch":
        return "rational" if ((k - 1) // every) % 2 == 0 else "learned"
    return follows


def _draw_next(f, hypothesis, rng):
    """The pred's next position drawn from the last prediction's component ``hypothesis``."""
    rat, lrn = f._previous
    if hypothesis == "rational":
        if hasattr(rat, "densities"):
            return rat.sample(1, rng)[0][0, 0]
        return rat.sample(1, rng)[0, 0]
    k = rng.choice(len(lrn.weights), p=lrn.weights)
    return lrn.xy[k, 0] + lrn.bandwidth_m * rng.standard_normal(2)


def _closed_loop_window(one, hist, dt=0.2):
    """``one`` (a 1-window SceneSet copy) with the pred's history replaced by ``hist`` (H, 2)."""
    a = one.arrays
    a["pred_xy"][0, : len(hist)] = hist
    v = np.diff(hist, axis=0) / dt
    a["pred_v"][0, 1 : len(hist)] = v
    a["pred_v"][0, 0] = v[0]
    moving = np.hypot(*v[-1]) > 0.2
    if moving:
        a["pred_psi"][0, len(hist) - 1] = np.arctan2(v[-1, 1], v[-1, 0])
    return one


def _stream_pair(scenes, rs, pred, cost_path, pair=None, n_particles=1000, seed=0, quiet=False, forgetting=0.0,
                 rho0=None, switch_rate=None, follows="recorded", switch_every=10, **filter_kw):
    """Run the filter along one pair of ``scenes`` (default: the longest stream); ``filter_kw``
    go to :class:`~particlepred.smc.filter.PredictionFilter`. With ``follows`` other than
    ``"recorded"`` the pred's observed positions after the first window are drawn from the named
    hypothesis of the filter's own last prediction (the ego stays as recorded)."""
    from particlepred.planning.irl import CostModel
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
    ratio = RegimePosterior(d["rho0"] if rho0 is None else rho0, d["switch_rate"] if switch_rate is None else switch_rate,
                            forgetting=forgetting)
    f = PredictionFilter(pred, CostModel.load(cost_path), rs, n_particles=n_particles, seed=seed, ratio=ratio, **filter_kw)
    rng = np.random.default_rng(seed + 1)
    H = scenes.n_hist
    hist = None
    steps, posts = [], []
    for k, w in enumerate(ws):
        one = scenes.take(np.array([w]))
        who = None
        if follows != "recorded" and k:
            who = _hypothesis(follows, k, switch_every)
            hist = np.concatenate([hist[1:], _draw_next(f, who, rng)[None]], 0)
            one = _closed_loop_window(one, hist)
        elif follows != "recorded":
            hist = one.arrays["pred_xy"][0, :H].copy()
        r = f.step(one, 0, ego_plan=scenes.ego_xy[w, H:])
        step = {"t": round(float(scenes.t0[w] - scenes.t0[ws[0]]) * 0.1, 6), "rho_mean": r.rho_mean,
                "rho_ci90": list(r.rho_ci90), "p_rational_now": r.p_rational_now, "r": r.r, "n_s": r.n_s,
                "n_opt": r.n_opt, "rational_share": r.rational_share, "ess": r.ess,
                "collision_rate": r.collision_rate, "widened": r.widened, "mpc_fallback": r.mpc_fallback,
                "log_l": [None if not np.isfinite(v) else float(v) for v in r.log_l]}
        if follows != "recorded":
            step["follows"] = who
        steps.append(step)
        posts.append(f.ratio.marginal.copy() if hasattr(f.ratio, "marginal") else np.array([r.rho_mean]))
        if not quiet:
            print(f"  t={step['t']:4.1f} s  rho {r.rho_mean:.3f} [{r.rho_ci90[0]:.3f}, {r.rho_ci90[1]:.3f}]  "
                  f"P(R now) {r.p_rational_now:.3f}  N_s {r.n_s:4d}  N_R {r.n_opt:4d}  ESS {r.ess:7.1f}  "
                  f"collision {r.collision_rate:.3f}" + (f"  follows {who}" if who else ""))
    out = {"file": scenes.meta["files"][int(chosen[0])], "ego_id": int(chosen[1]), "pred_id": int(chosen[2]),
           "rho0": ratio.rho0, "switch_rate": ratio.switch_rate, "pred_follows": follows, "steps": steps}
    return out, posts


def cmd_stream(args):
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.smc.regime import MIN_SWITCH_RATE
    from particlepred.viz import plot_rho_history, save_figure

    pred = CVAEPredictor.load(args.model)
    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)[:1]
    scenes = _scenes_for(files, rs, pred.n_future)
    if scenes.n_windows == 0:
        raise ParticlepredError(f"{files[0]}: no interacting pairs to stream")
    pair = None
    if args.pair:
        try:
            pair = tuple(int(v) for v in args.pair.split(","))
            assert len(pair) == 2
        except (ValueError, AssertionError):
            raise ParticlepredError(f"--pair {args.pair!r}: expected EGO,PRED track ids") from None
    if not (0.0 <= args.forgetting < 1.0):
        raise ParticlepredError(f"--forgetting must be in [0, 1), got {args.forgetting}")
    if args.obs_sigma is not None and not (np.isfinite(args.obs_sigma) and 0 <= args.obs_sigma <= 10):
        raise ParticlepredError(f"--obs-sigma must be in [0, 10] m, got {args.obs_sigma}")
    if args.rho0 is not None and not (0.0 < args.rho0 < 1.0):
        raise ParticlepredError(f"--rho0 must be in (0, 1), got {args.rho0}")
    if args.switch_rate is not None and not (np.isfinite(args.switch_rate) and MIN_SWITCH_RATE <= args.switch_rate <= 100):
        raise ParticlepredError(f"--switch-rate must be in [{MIN_SWITCH_RATE}, 100] per second, got {args.switch_rate}")
    out, posts = _stream_pair(scenes, rs, pred, args.irl, pair, args.n_particles, args.seed, forgetting=args.forgetting,
                              rho0=args.rho0, switch_rate=args.switch_rate, follows=args.pred_follows,
                              switch_every=args.switch_every, obs_sigma_m=args.obs_sigma, weighting=args.weighting)
    out.update(scenario=args.scenario, forgetting=args.forgetting, obs_sigma_m=args.obs_sigma, weighting=args.weighting)
    if args.json:
        write_json(out, args.json)
    if args.figure:
        save_figure(plot_rho_history(out["steps"], posteriors=posts,
                                     title=f"{out['file']}: ego {out['ego_id']}, pred {out['pred_id']}"), args.figure)
