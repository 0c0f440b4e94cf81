"""``stream``: the prediction filter along one pair of a recording."""

from __future__ import annotations

import numpy as np

from particlepred.cli.common import _load_routes, _scenes_for, write_json
from particlepred.errors import ParticlepredError


def _stream_pair(scenes, rs, pred, cost_path, pair=None, n_particles=1000, seed=0, quiet=False, forgetting=0.02,
                 **filter_kw):
    """Run the filter along one pair of ``scenes`` (default: the longest stream); ``filter_kw``
    go to :class:`~particlepred.smc.filter.PredictionFilter`."""
    from particlepred.planning.irl import CostModel
    from particlepred.smc.filter import PredictionFilter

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
    from particlepred.smc.ratio import RatioPosterior

    f = PredictionFilter(pred, CostModel.load(cost_path), rs, n_particles=n_particles, seed=seed,
                         ratio=RatioPosterior(forgetting=forgetting), **filter_kw)
    steps, posts = [], []
    for w in ws:
        r = f.step(scenes, w, ego_plan=scenes.ego_xy[w, scenes.n_hist:])
        steps.append({"t": round(float(scenes.t0[w] - scenes.t0[ws[0]]) * 0.1, 6), "rho_mean": r.rho_mean,
                      "rho_ci90": list(r.rho_ci90), "r": r.r, "n_s": r.n_s, "n_opt": r.n_opt, "ess": r.ess,
                      "collision_rate": r.collision_rate, "widened": r.widened, "mpc_fallback": r.mpc_fallback})
        posts.append(f.ratio.p.copy())
        if not quiet:
            print(f"  t={steps[-1]['t']:4.1f} s  rho {r.rho_mean:.3f} [{r.rho_ci90[0]:.3f}, {r.rho_ci90[1]:.3f}]  "
                  f"N_s {r.n_s:4d}  N_opt {r.n_opt:4d}  ESS {r.ess:7.1f}  collision {r.collision_rate:.3f}")
    out = {"file": scenes.meta["files"][int(chosen[0])], "ego_id": int(chosen[1]), "pred_id": int(chosen[2]), "steps": steps}
    return out, posts


def cmd_stream(args):
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.viz import plot_rho_history, save_figure

    pred = CVAEPredictor.load(args.model)
    if pred.n_future != 5:
        raise ParticlepredError("the filter runs on the 1 s horizon its IRL cost was fitted for")
    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)[:1]
    scenes = _scenes_for(files, rs, 5)
    if scenes.n_windows == 0:
        raise ParticlepredError(f"{files[0]}: no interacting pairs to stream")
    pair = None
    if args.pair:
        try:
            pair = tuple(int(v) for v in args.pair.split(","))
            assert len(pair) == 2
        except (ValueError, AssertionError):
            raise ParticlepredError(f"--pair {args.pair!r}: expected EGO,PRED track ids") from None
    if not (0.0 <= args.forgetting < 1.0) or not (args.obs_sigma > 0):
        raise ParticlepredError(f"--forgetting must be in [0, 1) and --obs-sigma > 0, got {args.forgetting}, {args.obs_sigma}")
    out, posts = _stream_pair(scenes, rs, pred, args.irl, pair, args.n_particles, args.seed, forgetting=args.forgetting,
                              obs_sigma_m=args.obs_sigma, weighting=args.weighting)
    out.update(scenario=args.scenario, forgetting=args.forgetting, obs_sigma_m=args.obs_sigma, weighting=args.weighting)
    if args.json:
        write_json(out, args.json)
    if args.figure:
        save_figure(plot_rho_history(out["steps"], posteriors=posts,
                                     title=f"{out['file']}: ego {out['ego_id']}, pred {out['pred_id']}"), args.figure)
