"""``refpaths``, ``scenes`` and ``demo``: real data in, reference paths and scene windows out."""

from __future__ import annotations

import os

from particlepred.cli.common import (SCENE_MODULES, _load_routes, _scenes_for, check_horizons, primed, routes_path, runner,
                                     sharded_scenes, write_json)
from particlepred.cli.filtering import _stream_pair
from particlepred.errors import ParticlepredError


def cmd_refpaths(args):
    from particlepred.geometry.fit import fit_routeset
    from particlepred.io import scenario_paths, select_files

    map_path, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    rs = fit_routeset(map_path, files, args.scenario)
    report = rs.save(args.out)  # also written beside --out; it records the .npz's SHA-256
    if args.json:
        write_json(report, args.json)
    print(f"{rs.scenario}: {len(rs)} routes refined on {len(files)} recordings, tau = {rs.tau:.3f} m -> {args.out}")


def cmd_scenes(args):
    from particlepred.io import scenario_paths, select_files
    from particlepred.scenes.summary import summarize

    from particlepred.evaluation.shards import Artifacts

    art = Artifacts(routes=routes_path(args))
    with runner(args, art, SCENE_MODULES) as run:
        rs = _load_routes(args)
        _, track_dir = scenario_paths(args.data_dir, args.scenario)
        files = select_files(track_dir, args.files)
        with primed(art, routeset=rs):
            scenes = sharded_scenes(run, args, files, rs, int(round(args.future_s / 0.2)))
    summary = summarize(scenes, rs)  # all the work first, then the outputs: an interrupt leaves none
    scenes.save(args.out)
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

    from pathlib import Path
    from types import SimpleNamespace

    from particlepred.resources import models_dir

    args.data_dir = args.data_dir or str(data_dir())
    model = Path(args.model) if args.model else models_dir() / "cvae-ft-1s"
    cost = Path(args.irl) if args.irl else models_dir() / "irl-ft" / "cost.json"
    for given, path in ((args.model, model), (args.irl, cost)):
        if given and not path.exists():
            raise ParticlepredError(f"{path}: no such model")
    loaded = None
    if model.exists() and cost.exists():  # loaded and checked before any work
        from particlepred.learning.predictor import CVAEPredictor
        from particlepred.planning.irl import CostModel

        loaded = CVAEPredictor.load(model), CostModel.load(cost)
        check_horizons(loaded[1], loaded[0], SimpleNamespace(model=model, irl=cost))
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
    from particlepred._interrupt import staged_dir

    streamed = None
    # every figure and JSON lands at once, when the demo has finished (an interrupt leaves none)
    with staged_dir(args.out_dir) as stage:
        if scenes.n_windows:
            # The window where ego and pred are closest in arrival time: the most interactive one.
            w = int(abs(scenes.t_ego - scenes.t_pred).argmin())
            fig = plot_roundabout_scene(load_map(map_path), rs, scenes, w,
                                        title=f"{scenes.meta['files'][scenes.file[w]]}: ego {scenes.ego_id[w]}, pred {scenes.pred_id[w]}")
            out = os.path.join(args.out_dir, "scene.png")
            save_figure(fig, os.path.join(stage, "scene.png"))
            print(f"  figure: {out}")
        write_json(s, os.path.join(stage, "summary.json"))
        print(f"  summary: {os.path.join(args.out_dir, 'summary.json')}")
        from particlepred.viz import plot_rho_history

        if args.scenario == "DR_USA_Roundabout_FT" and scenes.n_windows and loaded is not None:
            first = scenes.subset_files(scenes.meta["files"][:1])
            print(f"prediction filter (N = 1000) along the longest pair of {first.meta['files'][0]}, ego plan = its recorded future:")
            out, posts = _stream_pair(first, rs, *loaded)
            write_json(out, os.path.join(stage, "stream.json"))
            streamed = out
            fig = plot_rho_history(out["steps"], posteriors=posts, title=f"{out['file']}: ego {out['ego_id']}, pred {out['pred_id']}")
            save_figure(fig, os.path.join(stage, "rho.png"))
            print(f"  rho posterior figure: {os.path.join(args.out_dir, 'rho.png')}")
    if args.json and streamed is not None:
        write_json(streamed, args.json)

