"""The ``ratio-sweep``, ``corner-cases`` and ``rho-study`` subcommands: the paper's experiments
(:mod:`particlepred.experiments`) from the command line; and ``ego-signal`` and ``surroundings-signal``, how much the ego's future
and the surrounding vehicles explain of the pair's (:mod:`particlepred.experiments.ego_signal`,
:mod:`particlepred.experiments.surroundings_signal`)."""

from __future__ import annotations

import os

import numpy as np

from particlepred.cli.common import MAX_PARTICLES, MAX_SEED, _load_routes, _png, _scenes_for, check_horizons, write_json
from particlepred.errors import ParticlepredError
from particlepred.resources import data_dir, models_dir


def _inputs(args):
    """Route set, scene windows, predictor and cost from the common arguments."""
    from particlepred.io import scenario_paths, select_files
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.planning.irl import CostModel

    pred, cost = CVAEPredictor.load(args.model), CostModel.load(args.irl)
    check_horizons(cost, pred, args)
    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir or str(data_dir()), args.scenario)
    scenes = _scenes_for(select_files(track_dir, args.files), rs, pred.n_future)
    return rs, scenes, pred, cost


def _outputs(out, args, plot=None):
    """The result as ``--json`` and, with a plotting function, as ``--figure``."""
    if args.json:
        write_json(out, args.json)
    if args.figure and plot is not None:
        from particlepred.viz import save_figure

        save_figure(plot(out), args.figure)


def cmd_ratio_sweep(args):
    from particlepred.experiments.run import ratio_sweep
    from particlepred.viz import plot_ratio_sweep

    if args.stride and args.ego != "recorded":
        raise ParticlepredError("--stride selects recorded windows: add --ego recorded")
    rs, scenes, pred, cost = _inputs(args)
    out = ratio_sweep(scenes, rs, pred, cost, ego=args.ego, n_particles=args.n_particles, seed=args.seed,
                      max_windows=args.max_windows, stride=args.stride, weighting=args.weighting)
    if out["n_scenes"] == 0:
        raise ParticlepredError("no window qualifies for the sweep in these recordings (see corner_candidates)")
    out.update(scenario=args.scenario, files=sorted(scenes.meta["files"]), weighting=args.weighting)
    print(f"ratio sweep over {out['n_scenes']} scenes ({out['n_windows']} windows, ego {args.ego}); "
          f"pure learning {out['collision_rate_learned']:.3f}")
    for k, (r, c) in enumerate(zip(out["r"], out["collision_rate"])):
        acc = (f"  ADE of the mean {out['ade_mean_prediction_m'][k]:.3f} m, expected ADE {out['expected_ade_m'][k]:.3f} m"
               if "expected_ade_m" in out else "")
        print(f"  r = {r:3.1f}  collision rate {c:.4f}{acc}")
    h = out.get("hardest_scene")
    if h:
        print(f"  the scene where the CVAE collides most ({h['file']} ego {h['ego_id']} pred {h['pred_id']}, "
              f"ego speed {h['ego_speed']}): learned {h['collision_rate_learned']:.3f}; filter "
              + " ".join(f"{c:.3f}" for c in h["collision_rate"]))
    _outputs(out, args, plot_ratio_sweep)


def cmd_corner_cases(args):
    from particlepred.experiments.run import corner_cases
    from particlepred.viz import plot_corner_cases

    rs, scenes, pred, cost = _inputs(args)
    if args.cases == "real":
        from particlepred.experiments.run import real_cases

        out = real_cases(scenes, rs, pred, cost, n_particles=args.n_particles, seed=args.seed, weighting=args.weighting)
        out.update(scenario=args.scenario, weighting=args.weighting, files=sorted(scenes.meta["files"]))
        print(f"real corner cases ({out['rule']}): {out['n_cases']} windows, the CVAE collides in "
              f"{out['n_cases_cvae_collides']}; filter above the CVAE there, by r: {out['n_cases_filter_above_cvae']}; "
              f"mean rates there {out['mean_rate_on_failed_cases']}")
        _outputs(out, args)
        return
    try:
        out = corner_cases(scenes, rs, pred, cost, rank=args.rank, n_particles=args.n_particles, seed=args.seed,
                           all_candidates=not args.one_scene, weighting=args.weighting)
    except ValueError as exc:
        raise ParticlepredError(str(exc)) from None
    out.update(scenario=args.scenario, weighting=args.weighting)
    sc = out["scene"]
    print(f"corner cases on {sc['file']} ego {sc['ego_id']} pred {sc['pred_id']} (t0 frame {sc['t0']}, "
          f"candidate {sc['rank']} of {sc['n_candidates']}), filter at r = {out['r'][0]:g}:")
    for c in out["cases"]:
        print(f"  ego {c['ego_speed']:g} m/s  feasible {c['feasible']!s:5}  N_s {c['n_s']:4d}  "
              f"CVAE {c['collision_rate_cvae']:.3f}  filter {c['collision_rate_filter']:.3f}")
    if "all_candidates" in out:
        s = out["all_candidates"]
        print(f"  over all {s['n_scenes']} candidate scenes ({s['n_cases']} cases): CVAE collides in "
              f"{s['n_cases_cvae_collides']}, filter above CVAE in {s['n_cases_filter_above_cvae']}, "
              f"largest feasible-case filter rate by r {s['max_filter_rate_feasible_by_r']}")
    _outputs(out, args, plot_corner_cases)


def cmd_rho_study(args):
    """The end-of-stream ρ of every pair, as recorded and on streams the learned model generates."""
    from particlepred.experiments.streams import rho_study
    from particlepred.smc.filter import PredictionFilter
    from particlepred.viz import plot_rho_study

    rs, scenes, pred, cost = _inputs(args)
    if scenes.n_windows == 0:
        raise ParticlepredError("no interacting pairs in the selected recordings")
    rows = rho_study(lambda s: PredictionFilter(pred, cost, rs, n_particles=args.n_particles, seed=s,
                                                weighting=args.weighting), scenes, seed=args.seed)
    out = {"scenario": args.scenario, "files": sorted(scenes.meta["files"]), "pairs": rows}
    for mode in ("recorded", "learned"):
        v = [r[mode]["rho_final"] for r in rows]
        out[f"rho_final_{mode}"] = {"median": float(np.median(v)), "p10": float(np.quantile(v, 0.1)),
                                    "p90": float(np.quantile(v, 0.9)), "mean": float(np.mean(v))}
        print(f"  {mode:>8}: final rho median {out[f'rho_final_{mode}']['median']:.3f} "
              f"[p10 {out[f'rho_final_{mode}']['p10']:.3f}, p90 {out[f'rho_final_{mode}']['p90']:.3f}] over {len(v)} pairs")
    _outputs(out, args, plot_rho_study)


def _split(args):
    """The training and held-out recordings of ``--files`` and ``--heldout-files``, refused where they share one."""
    from particlepred.evaluation.interpret import recording_name
    from particlepred.io import scenario_paths, select_files

    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    train_f, held_f = select_files(track_dir, args.files), select_files(track_dir, args.heldout_files)
    shared = sorted(recording_name(f) for f in set(train_f) & set(held_f))
    if shared:
        raise ParticlepredError(f"--files and --heldout-files share {', '.join(shared)}: the split must be by recording")
    return train_f, held_f


def _print_signal(res, name, extra, cols):
    r, g = res["r2"], res[f"gain_{name}"]
    print(f"  {'own':<26} {r['own'][cols[0]]:7.4f} {r['own'][cols[1]]:7.4f}")
    print(f"  {'+ ' + extra:<26} {r['own_' + name][cols[0]]:7.4f} {r['own_' + name][cols[1]]:7.4f}   gain "
          + " / ".join(f"{g[c]['mean']:+.4f} [{g[c]['ci95'][0]:+.4f}, {g[c]['ci95'][1]:+.4f}]" for c in cols))
    sh = r[f"own_shuffled_{name}"]
    print(f"  {'+ shuffled (mean)':<26} {sh[cols[0]]:7.4f} {sh[cols[1]]:7.4f}   sd {sh[cols[0] + '_std']:.4f} / "
          f"{sh[cols[1] + '_std']:.4f}, max {sh[cols[0] + '_max']:.4f} / {sh[cols[1] + '_max']:.4f}")


def _names(files):
    from particlepred.evaluation.interpret import recording_name

    return [recording_name(f) for f in files]


def cmd_ego_signal(args):
    """Held-out R² of the pred's deviation from its nominal: own state, with the ego, with shuffled egos."""
    from particlepred.experiments.ego_signal import ego_signal
    from particlepred.planning.irl import CostModel

    cost = CostModel.load(args.irl)
    rs = _load_routes(args)
    train_f, held_f = _split(args)
    out = ego_signal(cost, _scenes_for(train_f, rs, cost.n_steps), _scenes_for(held_f, rs, cost.n_steps), rs,
                     seed=args.seed, n_shuffles=args.shuffles)
    out.update(scenario=args.scenario, irl=str(args.irl), train_files=_names(train_f), heldout_files=_names(held_f))
    print(f"held-out R² of the pred's deviation from its nominal at {out['horizon_s']:g} s ({out['n_train']} training, "
          f"{out['n_heldout']} held-out windows, {out['n_shuffles']} shuffles), along / across its path:")
    _print_signal(out, "ego", "the ego's future", ("s", "d"))
    if args.json:
        write_json(out, args.json)


def cmd_surroundings_signal(args):
    """Held-out R² of each pair vehicle's deviation from its prior: the pair, with the surroundings, shuffled."""
    from particlepred.experiments.surroundings_signal import surroundings_signal
    from particlepred.learning.predictor import CVAEPredictor

    pred = CVAEPredictor.load(args.model)
    rs = _load_routes(args)
    train_f, held_f = _split(args)
    out = surroundings_signal(pred, _scenes_for(train_f, rs, pred.n_future), _scenes_for(held_f, rs, pred.n_future),
                              seed=args.seed, n_shuffles=args.shuffles)
    out.update(scenario=args.scenario, model=str(args.model), train_files=_names(train_f), heldout_files=_names(held_f))
    print(f"held-out R² of each vehicle's deviation from its KF-CA prior at {out['horizon_s']:g} s "
          f"({out['n_shuffles']} shuffles), along / across its heading:")
    for role in ("pred", "ego"):
        print(f" {role} ({out[role]['n_train']} training, {out[role]['n_heldout']} held-out windows, "
              f"{out[role]['n_heldout_pairs']} pairs):")
        _print_signal(out[role], "surroundings", "the surroundings", ("along", "across"))
    if args.json:
        write_json(out, args.json)


def add_parsers(sub, data_args, int_at_least):
    """Register the experiment subcommands on the ``particlepred`` parser."""
    for name, func, help_ in (
            ("ego-signal", cmd_ego_signal, "how much the ego's future explains of the pred's, beyond its own state"),
            ("surroundings-signal", cmd_surroundings_signal,
             "how much the surrounding vehicles explain of the pair's future, beyond the pair")):
        p = sub.add_parser(name, help=help_)
        data_args(p, files_required=True)
        p.add_argument("--heldout-files", required=True, help="recordings to score on, none of --files")
        if name == "ego-signal":
            p.add_argument("--irl", default=os.fspath(models_dir() / "irl-ft" / "cost.json"),
                           help="cost file whose nominal and horizon define the deviation (default: models/irl-ft/cost.json)")
        else:
            p.add_argument("--model", default=os.fspath(models_dir() / "cvae-ft-1s"),
                           help="CVAE model whose prior and horizon define the deviation (default: models/cvae-ft-1s)")
        p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
        p.add_argument("--seed", type=int_at_least(0, MAX_SEED), default=0, help="the shuffles and the bootstrap")
        p.add_argument("--shuffles", type=int_at_least(1, 1000), default=20, help="permutations (default 20)")
        p.add_argument("--json", help="write the results here")
        p.set_defaults(func=func)
    for name, func, help_ in (
        ("ratio-sweep", cmd_ratio_sweep, "collision rate of the filter against a fixed r (paper Fig. 6)"),
        ("corner-cases", cmd_corner_cases, "the four constant-speed ego corner cases (paper Sec. IV-B-3)"),
        ("rho-study", cmd_rho_study, "end-of-stream rho of every pair, as recorded and on learned-model streams"),
    ):
        p = sub.add_parser(name, help=help_)
        data_args(p, required=False)
        p.add_argument("--model", default=os.fspath(models_dir() / "cvae-ft-1s"), help="CVAE model folder (1 s or 3 s)")
        p.add_argument("--irl", default=os.fspath(models_dir() / "irl-ft" / "cost.json"),
                       help="IRL cost file of the model's horizon")
        p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
        p.add_argument("--n-particles", type=int_at_least(10, MAX_PARTICLES), default=1000)
        p.add_argument("--seed", type=int_at_least(0, MAX_SEED), default=0)
        p.add_argument("--weighting", choices=["mixture", "paper", "tempered", "copies"], default="mixture",
                       help="particle weights: target over proposal (default), the paper's exp(-C), exp(-rho C_safe) or copies alone")
        p.add_argument("--json", help="write the results here")
        p.add_argument("--figure", type=_png, help="PNG of the results")
        if name == "ratio-sweep":
            p.add_argument("--ego", choices=["constant-speed", "recorded"], default="constant-speed",
                           help="the corner-case ego at 4/6/7/8 m/s (default) or the recorded ego")
            p.add_argument("--max-windows", type=int_at_least(1), help="only the first (hardest) windows")
            p.add_argument("--stride", type=int_at_least(1),
                           help="with --ego recorded: every n-th window instead of the corner-case candidates")
        elif name == "corner-cases":
            p.add_argument("--rank", type=int_at_least(0), default=0, help="which candidate scene (0: hardest)")
            p.add_argument("--one-scene", action="store_true", help="skip the summary over every candidate scene")
            p.add_argument("--cases", choices=["constant-speed", "real"], default="constant-speed",
                           help="the paper's constructed cases (default) or real windows whose recorded futures come "
                                "within 3 m, the recorded ego as plan")
        p.set_defaults(func=func)
