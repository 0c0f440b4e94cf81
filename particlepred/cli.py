"""The ``particlepred`` console command.

Every user error (a bad file, a missing map, a malformed ``--files``) ends as one line on
stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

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


def _criteria(args):
    from particlepred.scenes.selection import Criteria

    return Criteria(n_future=int(round(args.future_s / 0.2)))


def cmd_scenes(args):
    from particlepred.io import scenario_paths, select_files
    from particlepred.scenes.build import build_scenes
    from particlepred.scenes.summary import summarize

    rs = _load_routes(args)
    _, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    scenes = build_scenes(files, rs, _criteria(args))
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
    from particlepred.scenes.build import build_scenes
    from particlepred.scenes.summary import summarize
    from particlepred.viz import plot_roundabout_scene, save_figure

    args.data_dir = args.data_dir or str(data_dir())
    rs = _load_routes(args)
    map_path, track_dir = scenario_paths(args.data_dir, args.scenario)
    files = select_files(track_dir, args.files)
    scenes = build_scenes(files, rs, _criteria(args))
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


def _data_args(p, required=True):
    p.add_argument("--data-dir", required=required, help="dataset root with maps/ and recorded_trackfiles/")
    p.add_argument("--scenario", default="DR_USA_Roundabout_FT", help="for example DR_USA_Roundabout_FT")
    p.add_argument("--files", default=None, help="recordings, e.g. 000-029 or 036,040 (default: all)")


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

    p = sub.add_parser("demo", help="run on the embedded recordings and write figures")
    _data_args(p, required=False)
    p.add_argument("--routes", help="route set (default: models/refpaths/<scenario>.npz)")
    p.add_argument("--future-s", type=float, default=1.0, choices=[1.0, 3.0])
    p.add_argument("--out-dir", default="particlepred-demo", help="where figures and JSON go")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ParticlepredError, OSError) as exc:
        print(f"particlepred {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
