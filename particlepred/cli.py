"""The ``particlepred`` console command.

Every user error (a bad file, a missing map, a malformed ``--files``) ends as one line on
stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from particlepred._atomic import atomic_path
from particlepred.errors import ParticlepredError


def write_json(obj, path):
    """Write JSON atomically (temp file, then rename)."""
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            json.dump(obj, fh, indent=2)
            fh.write("\n")


def _load_routes(args):
    from particlepred.geometry.routeset import RouteSet
    from particlepred.resources import routeset_path

    path = args.routes or routeset_path(args.scenario)
    if not os.path.exists(path):
        raise ParticlepredError(
            f"{path}: no route set for scenario {args.scenario!r}; build one with "
            f"`particlepred refpaths --scenario {args.scenario} ...` or pass --routes"
        )
    rs = RouteSet.load(path)
    if rs.scenario != args.scenario:
        raise ParticlepredError(f"{path}: route set is for {rs.scenario!r}, not {args.scenario!r}")
    return rs


def cmd_refpaths(args):
    from particlepred.geometry.fit import fit_routeset
    from particlepred.io import scenario_paths, select_files

    map_path, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    rs = fit_routeset(map_path, files, args.scenario)
    rs.save(args.out)
    report = {"scenario": rs.scenario, "n_routes": len(rs), "tau": rs.tau, "meta": rs.meta}
    if args.json:
        write_json(report, args.json)
    print(f"{rs.scenario}: {len(rs)} routes refined on {len(files)} recordings, tau = {rs.tau:.3f} m -> {args.out}")


def _scenes_for(files, routes, n_future):
    from particlepred.scenes.build import build_scenes
    from particlepred.scenes.selection import Criteria

    return build_scenes(files, routes, Criteria(n_future=n_future))


def cmd_scenes(args):
    from particlepred.io import scenario_paths, select_files
    from particlepred.scenes.summary import summarize

    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    scenes = _scenes_for(files, rs, int(round(args.future_s / 0.2)))
    scenes.save(args.out)
    summary = summarize(scenes, rs)
    if args.json:
        write_json(summary, args.json)
    acc = summary["route_top1_accuracy"]
    print(
        f"{args.scenario}: {summary['n_pairs']} pairs, {summary['n_windows']} windows in {len(files)} recordings; "
        f"route top-1 ego {acc['ego']:.3f} pred {acc['pred']:.3f}; -> {args.out}"
    )


def cmd_demo(args):
    from particlepred.io import load_map, scenario_paths, select_files
    from particlepred.resources import data_dir
    from particlepred.scenes.summary import summarize
    from particlepred.viz import plot_roundabout_scene, save_figure

    args.data_dir = args.data_dir or str(data_dir())
    rs = _load_routes(args)
    map_path, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    scenes = _scenes_for(files, rs, int(round(args.future_s / 0.2)))
    s = summarize(scenes, rs)
    print(f"particlepred demo: {args.scenario}, {len(files)} embedded recording(s), {len(rs)} reference paths")
    for name, n in s["per_file"].items():
        print(f"  {name}: {n} interacting pairs, {s['per_file_windows'][name]} windows")
    print(f"  total: {s['n_pairs']} pairs, {s['n_windows']} windows (1 s history, {args.future_s:g} s future)")
    print(f"  Frenet round trip max error: {s['frenet_roundtrip_max_m']:.2e} m")
    print(f"  |d| on own reference path: p50 {s['refpath_offset_m']['p50']:.3f} m, p95 {s['refpath_offset_m']['p95']:.3f} m")
    acc, ahead = s["route_top1_accuracy"], s["route_top1_accuracy_ahead"]
    print(f"  route top-1 (full route): ego {acc['ego']:.3f}, pred {acc['pred']:.3f}; "
          f"(route ahead): ego {ahead['ego']:.3f}, pred {ahead['pred']:.3f}")
    os.makedirs(args.out_dir, exist_ok=True)
    if scenes.n_windows:
        # The window where ego and pred are closest in arrival time: the most interactive one.
        w = int(abs(scenes.t_ego - scenes.t_pred).argmin())
        fig = plot_roundabout_scene(load_map(map_path), rs, scenes, w,
                                    title=f"{scenes.meta['files'][scenes.file[w]]}: ego {scenes.ego_id[w]}, pred {scenes.pred_id[w]}")
        out = os.path.join(args.out_dir, "scene.png")
        save_figure(fig, out)
        print(f"  figure: {out}")
    write_json(s, os.path.join(args.out_dir, "summary.json"))
    print(f"  summary: {os.path.join(args.out_dir, 'summary.json')}")
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.resources import models_dir
    from particlepred.viz import plot_rho_history

    from pathlib import Path

    model = Path(args.model) if args.model else models_dir() / "cvae-ft-1s"
    cost = Path(args.irl) if args.irl else models_dir() / "irl-ft" / "cost.json"
    for given, path in ((args.model, model), (args.irl, cost)):
        if given and not path.exists():
            raise ParticlepredError(f"{path}: no such model")
    if args.scenario == "DR_USA_Roundabout_FT" and scenes.n_windows and model.exists() and cost.exists():
        first = scenes.subset_files(scenes.meta["files"][:1])
        print(f"prediction filter (N = 1000) along the longest pair of {first.meta['files'][0]}, ego plan = its recorded future:")
        out, posts = _stream_pair(first, rs, CVAEPredictor.load(model), cost)
        write_json(out, os.path.join(args.out_dir, "stream.json"))
        if args.json:
            write_json(out, args.json)
        fig = plot_rho_history(out["steps"], posteriors=posts, title=f"{out['file']}: ego {out['ego_id']}, pred {out['pred_id']}")
        save_figure(fig, os.path.join(args.out_dir, "rho.png"))
        print(f"  rho posterior figure: {os.path.join(args.out_dir, 'rho.png')}")


def cmd_train(args):
    from particlepred.evaluation.evaluate import entrance_mask
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.card import write_card
    from particlepred.learning.train import TrainConfig, train_cvae

    rs = _load_routes(args)
    _check_entrance(rs, args.exclude_entrance)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    if args.val_files:
        val = select_files(track_dir, args.val_files)
        files = [f for f in files if f not in val]
    else:  # the last recordings of the selection, never windows of the same recordings
        n_val = max(1, round(0.125 * len(files)))
        files, val = files[:-n_val], files[-n_val:]
    if not files:
        raise ParticlepredError("no training recordings left after the validation split")
    n_future = int(round(args.horizon / 0.2))
    tr, va = _scenes_for(files, rs, n_future), _scenes_for(val, rs, n_future)
    if args.exclude_entrance is not None:
        tr = tr.take(~entrance_mask(tr, rs, args.exclude_entrance))
        va = va.take(~entrance_mask(va, rs, args.exclude_entrance))
    if tr.n_windows == 0 or va.n_windows == 0:
        raise ParticlepredError("no training or validation windows in the selected recordings")
    if not (np.isfinite(args.tracker_noise) and args.tracker_noise >= 0):
        raise ParticlepredError(f"--tracker-noise must be >= 0 metres, got {args.tracker_noise}")
    if args.tracker_noise:
        from particlepred.learning.augment import tracked_histories
        from particlepred.scenes.dataset import SceneSet

        # the clean windows plus one copy as a noisy tracker would deliver them, in both splits
        rng = np.random.default_rng(args.seed)
        tr = SceneSet.concat([tr, tracked_histories(tr, args.tracker_noise, rng)])
        va = SceneSet.concat([va, tracked_histories(va, args.tracker_noise, rng)])
    cfg = TrainConfig(seed=args.seed, epochs=args.epochs, use_surr=not args.no_surr, beta=args.beta)
    pred, hist = train_cvae(tr, va, rs, cfg, progress=not args.quiet)
    pred.meta.update(
        scenario=args.scenario, horizon_s=args.horizon, routeset=os.path.basename(str(args.routes or "")) or
        f"{args.scenario}.npz", train_files=[os.path.basename(f)[:-4] for f in files],
        val_files=[os.path.basename(f)[:-4] for f in val], n_train_windows=tr.n_windows,
        n_val_windows=va.n_windows, exclude_entrance=args.exclude_entrance, tracker_noise_m=args.tracker_noise,
        command="particlepred " + " ".join(args.argv),
    )
    pred.save(args.out)
    write_card(args.out, pred)
    print(f"trained {hist['epochs_run']} epochs in {hist['seconds']:.0f} s (best {hist['best_epoch']}), "
          f"{tr.n_windows} train / {va.n_windows} val windows -> {args.out}")


def cmd_evaluate(args):
    from particlepred.evaluation.evaluate import entrance_mask, evaluate
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.viz import plot_samples, save_figure

    pred = CVAEPredictor.load(args.model)
    horizon = args.horizon
    if int(round(horizon / 0.2)) != pred.n_future:
        raise ParticlepredError(
            f"{args.model}: the model predicts {pred.n_future * 0.2:g} s, not {horizon:g} s "
            f"(pass --horizon {pred.n_future * 0.2:g})"
        )
    if args.irl and pred.n_future != 5:
        raise ParticlepredError("the MPC runs on the 1 s horizon its cost was fitted for (--horizon 1)")
    if args.filter and not args.irl:
        raise ParticlepredError("--filter needs the IRL cost: add --irl")
    if args.card and args.tracker_noise:
        raise ParticlepredError("--card records the model's clean-track metrics: drop --tracker-noise")
    rs = _load_routes(args)
    _check_entrance(rs, args.entrance)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    scenes = _scenes_for(files, rs, pred.n_future)
    if args.entrance is not None:
        scenes = scenes.take(entrance_mask(scenes, rs, args.entrance))
    if args.tracker_noise:
        from particlepred.learning.augment import tracked_histories

        if not (np.isfinite(args.tracker_noise) and args.tracker_noise > 0):
            raise ParticlepredError(f"--tracker-noise must be > 0 metres, got {args.tracker_noise}")
        # histories as a KF tracker on noisy positions delivers them; the futures stay recorded
        scenes = tracked_histories(scenes, args.tracker_noise, np.random.default_rng(args.seed), exact=True)
    result, samples = evaluate(pred, scenes, rs, n_samples=args.n_samples, seed=args.seed)
    result.update(scenario=args.scenario, files=scenes.meta["files"], model=str(args.model), entrance=args.entrance,
                  tracker_noise_m=args.tracker_noise)
    if args.irl:
        from particlepred.evaluation.planning_eval import evaluate_mpc
        from particlepred.planning.irl import CostModel
        from particlepred.viz import plot_cost_check

        # the pred's path is the route posterior's choice, as for the CVAE
        planning = evaluate_mpc(CostModel.load(args.irl), scenes, rs, routes=samples["routes"][:, 0], examples=3)
        result["methods"]["mpc"] = planning["method"]
        result["cost_check"] = planning["cost_check"]
        if args.cost_figure and planning["examples"]:
            save_figure(plot_cost_check(scenes, planning["examples"]), args.cost_figure)
    if args.filter:
        from particlepred.evaluation.filter_eval import evaluate_filter
        from particlepred.planning.irl import CostModel

        fe = evaluate_filter(pred, CostModel.load(args.irl), scenes, rs, n_particles=args.filter_particles, seed=args.seed,
                             pair_stride=args.pair_stride, obs_sigma_m=args.obs_sigma)
        result["methods"]["filter"], result["methods"]["filter_learned_only"] = fe["filter"], fe["learned"]
        result["filter_streams"] = {"n_pairs": fe["n_pairs"], "n_windows": fe["n_windows"], "obs_sigma_m": args.obs_sigma,
                                    "log_evidence_per_step": fe["log_evidence_per_step"]}
    if args.json:
        write_json(result, args.json)
    if args.card:
        from particlepred.learning.card import write_card

        write_card(args.model, pred, result, "particlepred " + " ".join(args.argv))
    if args.figure:
        rng = np.random.default_rng(args.seed)
        windows = sorted(rng.choice(scenes.n_windows, size=min(6, scenes.n_windows), replace=False).tolist())
        save_figure(plot_samples(rs, scenes, samples, windows), args.figure)
    m = result["methods"]
    for name in ("cvae", "kf_ca", "cv"):
        print(f"{name:>6}: RMSE at {horizon:g} s ego {m[name]['rmse']['ego'][-1]:.3f} m, pred {m[name]['rmse']['pred'][-1]:.3f} m; "
              f"collision rate {m[name]['collision_rate']:.3f}")
    if "mpc" in m:
        cc = result["cost_check"]
        print(f"   mpc: RMSE at {horizon:g} s pred {m['mpc']['rmse']['pred'][-1]:.3f} m; collision-free {cc['optimum_collision_free']:.4f}, "
              f"C(opt) <= C(gt) {cc['optimum_cost_le_truth']:.4f}, C(gt) < C(colliding) {cc['truth_lt_colliding']}, "
              f"median solve {cc['median_solve_ms']:.1f} ms")
    for name in ("filter", "filter_learned_only"):
        if name in m:
            f = m[name]
            print(f"{name}: RMSE at {horizon:g} s pred {f['rmse']['pred'][-1]:.3f} m, expected ADE {f['expected_ade']:.3f} m, "
                  f"minADE6 {f['min_ade']['pred']:.3f} m, collision rate {f['collision_rate']:.4f}, mean rho {f['rho_mean']:.3f}")
    print(f"{result['n_windows']} windows")


def cmd_fit_irl(args):
    from particlepred.io import scenario_paths, select_files
    from particlepred.planning.fit import fit_irl

    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    n_held = max(1, round(0.125 * len(files)))
    train_f, held_f = files[:-n_held], files[-n_held:]
    if not train_f:
        raise ParticlepredError("fit-irl needs at least two recordings (training and held-out)")
    tr, he = _scenes_for(train_f, rs, 5), _scenes_for(held_f, rs, 5)
    model = fit_irl(tr, he, rs, stride=args.stride)
    model.meta.update(scenario=args.scenario, train_files=[os.path.basename(f)[:-4] for f in train_f],
                      heldout_files=[os.path.basename(f)[:-4] for f in held_f], command="particlepred " + " ".join(args.argv))
    model.save(args.out)
    out = {"theta": dict(zip(__import__("particlepred.planning.features", fromlist=["FEATURES"]).FEATURES,
                             map(float, model.theta))), "scales": model.scales.tolist(), "v_limit": model.v_limit, **model.meta}
    if args.json:
        write_json(out, args.json)
    print(f"theta {out['theta']}; held-out log-lik {model.meta['heldout_loglik']:.3f} "
          f"(hand-set {model.meta['heldout_loglik_handset']:.3f}, shuffled {model.meta['heldout_loglik_shuffled']:.3f}) -> {args.out}")


def _int_at_least(low):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


def _check_entrance(rs, entrance):
    entries = sorted({int(p.lanelets[0]) for p in rs.paths})
    if entrance is not None and int(entrance) not in entries:
        raise ParticlepredError(f"{entrance} is not an entrance of {rs.scenario}; entrances: {entries}")


def _stream_pair(scenes, rs, pred, cost_path, pair=None, n_particles=1000, seed=0, quiet=False):
    """Run the filter along one pair of ``scenes`` (default: the longest stream)."""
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
    ws = np.flatnonzero((keys == chosen).all(1))
    ws = ws[np.argsort(scenes.t0[ws])]
    f = PredictionFilter(pred, CostModel.load(cost_path), rs, n_particles=n_particles, seed=seed)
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
    out, posts = _stream_pair(scenes, rs, pred, args.irl, pair, args.n_particles, args.seed)
    out["scenario"] = args.scenario
    if args.json:
        write_json(out, args.json)
    if args.figure:
        save_figure(plot_rho_history(out["steps"], posteriors=posts,
                                     title=f"{out['file']}: ego {out['ego_id']}, pred {out['pred_id']}"), args.figure)


def _data_args(p, required=True, files_required=False):
    p.add_argument("--data-dir", required=required, help="dataset root with maps/ and recorded_trackfiles/")
    p.add_argument("--scenario", default="DR_USA_Roundabout_FT", help="for example DR_USA_Roundabout_FT")
    p.add_argument("--files", default=None, required=files_required,
                   help="recordings, e.g. 000-029 or 036,040" + ("" if files_required else " (default: all)"))


def build_parser():
    parser = argparse.ArgumentParser(prog="particlepred", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("refpaths", help="build and refine the reference paths of a roundabout")
    _data_args(p)
    p.add_argument("--out", required=True, help="route set file (.npz)")
    p.add_argument("--json", help="write a JSON report here")
    p.set_defaults(func=cmd_refpaths)

    p = sub.add_parser("scenes", help="extract interactive (ego, pred) windows")
    _data_args(p)
    p.add_argument("--out", required=True, help="scene file (.npz)")
    p.add_argument("--json", help="write the JSON summary here")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--future-s", type=float, default=1.0, choices=[1.0, 3.0], help="future horizon, s")
    p.set_defaults(func=cmd_scenes)

    p = sub.add_parser("train", help="train the CVAE")
    _data_args(p, files_required=True)
    p.add_argument("--out", required=True, help="model folder, e.g. models/cvae-ft-1s")
    p.add_argument("--val-files", help="validation recordings (default: the last 1/8 of --files)")
    p.add_argument("--horizon", type=float, default=1.0, choices=[1.0, 3.0], help="future, s")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--exclude-entrance", type=int, help="leave out windows whose ego enters from this lanelet")
    p.add_argument("--seed", type=_int_at_least(0), default=0)
    p.add_argument("--epochs", type=_int_at_least(1), default=400)
    p.add_argument("--beta", type=float, default=0.1, help="KL weight")
    p.add_argument("--no-surr", action="store_true", help="ignore the surrounding vehicles")
    p.add_argument("--tracker-noise", type=float, default=0.0,
                   help="also train on the windows as a KF tracker on positions with up to this noise (m) delivers them")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("fit-irl", help="fit the IRL cost (Laplace max-ent IRL) on the pred vehicles")
    _data_args(p, files_required=True)
    p.add_argument("--out", required=True, help="cost file (.json), e.g. models/irl-ft/cost.json")
    p.add_argument("--json", help="write the fit report here")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--stride", type=_int_at_least(1), default=3, help="use every n-th window (they overlap)")
    p.set_defaults(func=cmd_fit_irl)

    p = sub.add_parser("evaluate", help="score the CVAE and the baselines on the same windows")
    _data_args(p)
    p.add_argument("--model", required=True, help="model folder")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--horizon", type=float, default=1.0, choices=[1.0, 3.0], help="future, s (default 1)")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--entrance", type=int, help="only windows whose ego enters from this lanelet")
    p.add_argument("--n-samples", type=_int_at_least(6), default=100, help="CVAE samples (>= 6: minADE uses 6)")
    p.add_argument("--seed", type=_int_at_least(0), default=0)
    p.add_argument("--figure", help="PNG of a few windows with their samples")
    p.add_argument("--card", action="store_true", help="write these results into the model card")
    p.add_argument("--irl", help="IRL cost file: adds the MPC as a method and the cost check")
    p.add_argument("--cost-figure", help="PNG comparing optimal, recorded and colliding futures with their costs")
    p.add_argument("--filter", action="store_true", help="also stream the prediction filter along every pair (needs --irl)")
    p.add_argument("--tracker-noise", type=float, default=0.0,
                   help="score on histories as a KF tracker on positions with this noise (m) delivers them")
    p.add_argument("--filter-particles", type=_int_at_least(10), default=1000)
    p.add_argument("--pair-stride", type=_int_at_least(1), default=1, help="with --filter: every n-th pair")
    p.add_argument("--obs-sigma", type=float, default=0.02,
                   help="with --filter: the rho likelihood kernel width, m (the JSON reports its log evidence)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("stream", help="run the prediction filter along one pair of a recording")
    _data_args(p, files_required=True)
    p.add_argument("--model", required=True, help="1 s CVAE model folder")
    p.add_argument("--irl", required=True, help="IRL cost file")
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--pair", help="EGO,PRED track ids (default: the longest stream of the first recording)")
    p.add_argument("--n-particles", type=_int_at_least(10), default=1000)
    p.add_argument("--seed", type=_int_at_least(0), default=0)
    p.add_argument("--json", help="per-step history")
    p.add_argument("--figure", help="PNG of the rho posterior along the stream")
    p.set_defaults(func=cmd_stream)

    from particlepred.experiments.commands import add_parsers

    add_parsers(sub, _data_args, _int_at_least)

    p = sub.add_parser("demo", help="run on the embedded recordings and write figures")
    _data_args(p, required=False)
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--future-s", type=float, default=1.0, choices=[1.0, 3.0])
    p.add_argument("--out-dir", default="particlepred-demo", help="where figures and JSON go")
    p.add_argument("--model", help="1 s CVAE model folder (default: models/cvae-ft-1s)")
    p.add_argument("--irl", help="IRL cost file (default: models/irl-ft/cost.json)")
    p.add_argument("--json", help="also write the filter's per-step history here")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    try:
        args.func(args)
    except (ParticlepredError, OSError) as exc:
        print(f"particlepred {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
