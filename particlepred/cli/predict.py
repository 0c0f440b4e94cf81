"""``predict``: every case of some recordings in the INTERPRET submission format, and its score."""

from __future__ import annotations

import os
from dataclasses import replace

from particlepred.cli.common import PREDICT_MODULES, _engine_args, _float_in, check_horizons, routes_path, runner, scene_parts, write_json
from particlepred.errors import ParticlepredError


def add_parser(sub, data_args, int_at_least, max_particles, max_seed):
    p = sub.add_parser("predict", help="predict every case in the INTERPRET challenge's format and score it")
    data_args(p, files_required=True)
    p.add_argument("--horizon", type=float, default=3.0, choices=[1.0, 3.0], help="future, s (the challenge: 3)")
    p.add_argument("--conditional", action="store_true", help="the ego's recorded future is its plan")
    p.add_argument("--format", choices=["interpret"], default="interpret", help="submission format")
    p.add_argument("--out", required=True, help="submission file (.csv)")
    p.add_argument("--json", help="the score (minADE, minFDE, MR per method) as JSON")
    p.add_argument("--model", help="CVAE model folder (default: models/cvae-ft-<horizon>s)")
    p.add_argument("--irl", help="IRL cost file (default: the shipped one of the horizon)")
    p.add_argument("--routes", help="route set (default: the shipped one, or one built from --files)")
    p.add_argument("--n-particles", type=int_at_least(10, max_particles), default=1000)
    p.add_argument("--pair-stride", type=int_at_least(1), default=1)
    p.add_argument("--seed", type=int_at_least(0, max_seed), default=0)
    p.add_argument("--modes", choices=["coverage", "kmeans"], default="coverage",
                   help="how the six modalities are taken from a set (default: greedy coverage of the miss box)")
    p.add_argument("--ratio", type=_ratio, default="default",
                   help="the filter's r = P_opt / P_s: a number in [0, 100] fixes it (the paper's filter), 'adaptive' "
                        "runs the regime posterior; 'default' (the default) is the horizon's choice on validation "
                        "(3 s: 1, 1 s: adaptive)")
    _engine_args(p)
    p.set_defaults(func=cmd_predict)


def _ratio(text):
    """``--ratio``: 'adaptive' (None), 'default' (the horizon's) or a fixed r in [0, 100]."""
    if text in ("adaptive", "default"):
        return None if text == "adaptive" else text
    return _float_in(0.0, 100.0)(text)


def _routes(args, map_path, files):
    """The given or shipped route set, or, for a roundabout with none, one fitted on ``files``."""
    from particlepred.geometry.routeset import RouteSet
    from particlepred.resources import routeset_path

    path = args.routes or routeset_path(args.scenario)
    if os.path.exists(path):
        rs = RouteSet.load(path)
        if rs.scenario != args.scenario:
            raise ParticlepredError(f"{path}: route set is for {rs.scenario!r}, not {args.scenario!r}")
        return rs
    if args.routes:
        raise ParticlepredError(f"{path}: no such route set")
    from particlepred.geometry.fit import fit_routeset

    print(f"particlepred predict: no route set shipped for {args.scenario}; fitting one on the {len(files)} recording(s)")
    return fit_routeset(map_path, files, args.scenario)


def cmd_predict(args):
    if not args.out.endswith(".csv"):
        raise ParticlepredError(f"--out {args.out}: the submission must be a .csv file")
    from particlepred.evaluation.shards import Artifacts
    from particlepred.resources import models_dir

    args.model = args.model or os.fspath(models_dir() / f"cvae-ft-{args.horizon:g}s")
    args.irl = args.irl or os.fspath(models_dir() / ("irl-ft" if args.horizon == 1.0 else "irl-ft-3s") / "cost.json")
    shipped = os.path.exists(routes_path(args))  # else a route set is fitted below, and travels as it is
    art = Artifacts(model=args.model, irl=args.irl, routes=routes_path(args) if shipped else None)
    with runner(args, art, PREDICT_MODULES) as run:  # its workers warm up while this process loads
        _predict(args, run, art)


def _predict(args, run, art):
    from particlepred.evaluation.filter_eval import stride_pairs
    from particlepred.evaluation.interpret import recording_name, score_csv, write_csv
    from particlepred.evaluation.predict import predict_summary, resolve_ratio
    from particlepred.evaluation.shards import PredictShard, by_recording, merge_scenes, predict_shard, primed, split_pairs
    from particlepred.io import read_tracks, scenario_paths, select_files
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.planning.costmodel import CostModel
    from particlepred.scenes.selection import Criteria

    pred, cost = CVAEPredictor.load(args.model), CostModel.load(args.irl)
    if pred.n_future != int(round(args.horizon / 0.2)):
        raise ParticlepredError(f"{args.model}: the model predicts {pred.n_future * 0.2:g} s, not {args.horizon:g} s")
    check_horizons(cost, pred, args)
    map_path, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    rs = _routes(args, map_path, files)
    if art.routes is None:  # fitted in this run: the workers get the set itself
        art = replace(art, routes=rs)
    with primed(art, predictor=pred, cost_model=cost, routeset=rs):
        crit = Criteria(n_future=pred.n_future)
        scenes = merge_scenes(scene_parts(run, args, files, art.routes, pred.n_future), rs, crit)
        if scenes.n_windows == 0:
            raise ParticlepredError("no cases: the selected recordings have no interacting pairs")
        recordings = {recording_name(f): read_tracks(f) for f in files}
        subs = by_recording(scenes)
        paths = [files[int(sub.arrays["file"][0])] for sub in subs]
        options = dict(conditional=args.conditional, n_particles=args.n_particles, seed=args.seed, selection=args.modes,
                       fixed_ratio=args.ratio)
        tasks = [PredictShard(art, sub, path, pairs, options)
                 for sub, path, pairs in zip(subs, paths, split_pairs(stride_pairs(scenes, args.pair_stride), scenes))]
        with primed(art, recordings={p: recordings[recording_name(p)] for p in paths}):
            parts = run.map(predict_shard, tasks, label="particlepred predict", count=lambda p: p["n_windows"])
    rows, result = predict_summary(parts, scenes, pred.n_future, args.conditional, args.modes)
    ratio = resolve_ratio(args.ratio, pred.n_future)
    result.update(scenario=args.scenario, files=[recording_name(f) for f in files], model=args.model, irl=args.irl,
                  n_particles=args.n_particles, seed=args.seed, ratio="adaptive" if ratio is None else ratio,
                  command="particlepred " + " ".join(args.argv))
    write_csv(rows, args.out)
    # particlepred's own score is recomputed from the file as written, as any scorer would
    result["methods"]["particlepred"] = result["by_scenario"][scenes.meta.get("scenario", "unknown")]["particlepred"] = \
        score_csv(args.out, recordings)
    if args.json:
        write_json(result, args.json)
    m = result["methods"]
    print(f"{result['n_cases']} cases -> {args.out}; " + "; ".join(
        f"{k} minADE {v['minADE']:.3f} minFDE {v['minFDE']:.3f} MR {v['MR']:.3f}" for k, v in m.items() if v["n_cases"]))
