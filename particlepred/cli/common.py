"""Helpers shared by the subcommands: arguments, route sets, scene windows, atomic JSON."""

from __future__ import annotations

import argparse
import json
import math
import os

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


def check_horizons(cost, pred, args):
    """One line when the cost file (``args.irl``) and the model (``args.model``) differ in horizon,
    time step or scenario; and the regime settings of the model's horizon, read and checked
    now, before any work (the filter reads them once the scenes are built)."""
    if cost.n_steps != pred.n_future:
        raise ParticlepredError(f"{args.irl}: the cost plans {cost.n_steps * cost.dt:g} s, {args.model} predicts "
                                f"{pred.n_future * 0.2:g} s; pass the cost of the model's horizon")
    steps = {round(float(k.dt), 9) for k in pred.kf}
    if steps != {round(cost.dt, 9)}:
        raise ParticlepredError(f"{args.irl}: the cost steps {cost.dt:g} s, {args.model} steps "
                                f"{', '.join(f'{v:g}' for v in sorted(steps))} s")
    a, b = cost.meta.get("scenario"), pred.meta.get("scenario")
    if a and b and a != b:
        raise ParticlepredError(f"{args.irl}: the cost is for {a!r}, {args.model} for {b!r}")
    from particlepred.smc.regime import pretrained_settings

    pretrained_settings(pred.n_future)


def check_artifacts(args):
    """The SHA-256 of every file of the artifacts named on the command line (``--model``,
    ``--irl``, ``--routes``) against its folder's manifest, before any heavy import: a
    modified copy of a shipped artifact is refused in milliseconds (:mod:`particlepred._manifest`).
    The loaders check again, and the shipped defaults are checked there."""
    from particlepred import _manifest

    given = {flag: getattr(args, flag, None) for flag in ("model", "irl", "routes")}
    given = {k: v for k, v in given.items() if v and isinstance(v, str)}
    if not _manifest.allowed():  # else the loaders warn, once per file
        for flag, path in given.items():
            if os.path.isdir(path):
                files = [os.path.join(path, f) for f in ("config.json", "weights.pt", "calibration.json")]
            else:
                files = [path] + ([os.path.splitext(path)[0] + ".json"] if path.endswith(".npz") else [])
            for f in files:
                if os.path.isfile(f):
                    _manifest.check(f)
    _check_torch_free(args, given)


def _check_torch_free(args, given):
    """Every check of the named artifacts that needs no torch, before torch is imported: the
    model's config and calibration, the cost, the route set, the regime settings of the model's
    horizon and the cost against the model. What is left for the loaders is the weights."""
    from types import SimpleNamespace

    _check_arguments(args)
    pred = None
    if "model" in given:
        from particlepred._integrity import verify_sha256
        from particlepred.errors import DataError
        from particlepred.learning.calibration import Calibration
        from particlepred.learning.config import check_weights, n_members, read_config

        if not os.path.isdir(given["model"]):
            raise ParticlepredError(f"{given['model']}: no such model")
        cpath, wpath = os.path.join(given["model"], "config.json"), os.path.join(given["model"], "weights.pt")
        for p in (cpath, wpath):
            if not os.path.exists(p):
                raise DataError(f"{p}: model file not found")
        cfg, cvae, kf, n_levels, digest = read_config(cpath)
        if digest is not None:
            verify_sha256(wpath, digest, cpath)
        check_weights(wpath, cpath, cvae, n_levels, n_members(cfg))
        Calibration.load(given["model"], cvae["n_future"])
        pred = SimpleNamespace(n_future=cvae["n_future"], kf=kf, meta=cfg)
        horizon = getattr(args, "horizon", None)
        if horizon is not None and int(round(horizon / 0.2)) != pred.n_future:
            raise ParticlepredError(f"{given['model']}: the model predicts {pred.n_future * 0.2:g} s, not {horizon:g} s "
                                    f"(pass --horizon {pred.n_future * 0.2:g})")
    elif hasattr(args, "model") and "irl" in given:
        # the command's default model (the shipped one of its horizon), against the named cost
        from particlepred.learning.config import read_config
        from particlepred.resources import models_dir

        default = models_dir() / f"cvae-ft-{getattr(args, 'horizon', None) or 1.0:g}s" / "config.json"
        if default.exists():
            cfg, cvae, kf, _, _ = read_config(default)
            pred = SimpleNamespace(n_future=cvae["n_future"], kf=kf, meta=cfg)
    for flag in ("irl", "interaction_from"):
        path = given.get(flag) or (getattr(args, flag, None) if flag == "interaction_from" else None)
        if not path and flag == "irl" and args.command in ("demo", "stream") and pred is not None:
            from particlepred.resources import models_dir

            path = str(models_dir() / "irl-ft" / "cost.json")  # their default cost
        if path:
            from particlepred.planning.costmodel import CostModel

            cost = CostModel.load(path)
            if pred is not None and flag == "irl":
                check_horizons(cost, pred, args)
    rs = None
    if "routes" in given and getattr(args, "scenario", None):
        rs = _load_routes(args)  # the commands' own loader: its messages, its scenario check
    if getattr(args, "entrance", None) is not None:
        _check_entrance(rs or _load_routes(args), args.entrance)
    if getattr(args, "data_dir", None) and isinstance(getattr(args, "files", None), str):
        from particlepred.io import scenario_paths, select_files

        track_dir = scenario_paths(args.data_dir, args.scenario)[1]
        files = select_files(track_dir, args.files)  # a bad span or a missing file
        if isinstance(getattr(args, "val_files", None), str):
            select_files(track_dir, args.val_files)
        if args.command == "fit-irl" and len(files) < 2:
            raise ParticlepredError("fit-irl needs at least two recordings (training and held-out)")
        if args.command == "stream" and getattr(args, "pair", None):  # the stream's recording must hold both
            from particlepred.io import read_tracks

            ego, pred_id = parse_pair(args.pair)
            tracks = read_tracks(files[0]).tracks
            if ego not in tracks or pred_id not in tracks:
                raise ParticlepredError(f"no pair with ego {ego} and pred {pred_id}")
    if pred is not None:
        from particlepred.smc.regime import pretrained_settings

        pretrained_settings(pred.n_future)


def parse_pair(text):
    """``--pair EGO,PRED`` -> (ego, pred) ints; one line otherwise."""
    try:
        pair = tuple(int(v) for v in text.split(","))
        if len(pair) != 2:
            raise ValueError
    except ValueError:
        raise ParticlepredError(f"--pair {text!r}: expected EGO,PRED track ids") from None
    return pair


def _check_arguments(args):
    """Argument combinations each command refuses, checked before any import or load."""
    _check_engine(args)
    if getattr(args, "pair", None):
        parse_pair(args.pair)
    if getattr(args, "stride", None) and getattr(args, "ego", "recorded") != "recorded":
        raise ParticlepredError("--stride selects recorded windows: add --ego recorded")
    if getattr(args, "filter", False) and not getattr(args, "irl", None):
        raise ParticlepredError("--filter needs the IRL cost: add --irl")
    if getattr(args, "card", False) and getattr(args, "tracker_noise", None):
        raise ParticlepredError("--card records the model's clean-track metrics: drop --tracker-noise")
    if getattr(args, "features", None):
        from particlepred.planning.features import ALL_FEATURES

        bad = [k.strip() for k in args.features.split(",") if k.strip() not in ALL_FEATURES]
        if bad or not args.features.strip():
            raise ParticlepredError(f"--features: unknown {bad}; choose from {', '.join(ALL_FEATURES)}")


def _output_path(path, flag, folder=False):
    """Refuse, before any work, an output the writer could not create: an empty path, a file
    where a folder goes (``folder``) or a folder where a file goes, or a missing parent folder."""
    if path is None:
        return
    if not str(path).strip():
        raise ParticlepredError(f"{flag}: empty path")
    real = os.path.realpath(path)
    if folder and os.path.exists(real) and not os.path.isdir(real):
        raise ParticlepredError(f"{flag} {path}: exists and is not a folder")
    if not folder and os.path.isdir(real):
        raise ParticlepredError(f"{flag} {path}: is a directory, not a file to write")
    parent = os.path.dirname(real) or "."
    if not os.path.isdir(parent):
        raise ParticlepredError(f"{flag} {path}: folder {parent} does not exist")


FOLDER_OUTPUTS = {("train", "out"), ("demo", "out_dir")}


def check_outputs(args):
    """Every output path of a command (``--json``, ``--out``, ``--figure``, ``--cost-figure``,
    ``--out-dir``), checked before any work: a directory where a file goes, a missing folder,
    an empty path are one line, and nothing is written."""
    for key in ("json", "out", "figure", "cost_figure", "out_dir"):
        if not hasattr(args, key):
            continue
        flag = "--" + key.replace("_", "-")
        _output_path(getattr(args, key), flag, folder=(args.command, key) in FOLDER_OUTPUTS)
    for key in ("model", "irl", "routes", "files", "val_files", "data_dir", "pair", "interaction_from", "features",
                "ray_address", "cache_dir"):
        value = getattr(args, key, None)
        if isinstance(value, str) and not value.strip():
            raise ParticlepredError(f"--{key.replace('_', '-')}: empty value")


def _scenes_for(files, routes, n_future):
    from particlepred.scenes.build import build_scenes
    from particlepred.scenes.selection import Criteria

    return build_scenes(files, routes, Criteria(n_future=n_future))


def _engine_args(p):
    """``--workers``, ``--engine``, ``--ray-address`` and ``--cache-dir`` of the commands that
    shard by recording (:mod:`particlepred.evaluation.shards`)."""
    p.add_argument("--workers", type=_int_at_least(1, 1024), default=None,
                   help="shard by recording over this many local processes, this one included (default 1), "
                        "or with --engine ray the CPUs of the local Ray cluster started for the run")
    p.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="local processes (default) or Ray tasks (pip install -e \".[ray]\")")
    p.add_argument("--ray-address", default=None,
                   help="with --engine ray: an existing cluster (e.g. auto, or ray://host:10001)")
    p.add_argument("--cache-dir", default=os.environ.get("PARTICLEPRED_CACHE_DIR") or None,
                   help="keep each recording's extracted scenes here, so a second run skips extraction "
                        "(default: $PARTICLEPRED_CACHE_DIR, else none)")


def _check_engine(args):
    """The engine's arguments, before any work: an address without Ray, Ray not installed, a
    cache folder that is a file."""
    if not hasattr(args, "engine"):
        return  # a command that does not shard
    from particlepred.evaluation.engine import RAY_MISSING, Engine

    Engine(args.workers, args.engine, args.ray_address)  # its own checks, one line each, before any work
    if args.engine == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ParticlepredError(RAY_MISSING)
    cache = getattr(args, "cache_dir", None)
    if cache is not None and os.path.exists(cache) and not os.path.isdir(cache):
        raise ParticlepredError(f"--cache-dir {cache}: exists and is not a folder")


def engine_of(args):
    """The :class:`~particlepred.evaluation.engine.Engine` of a command's arguments, with the
    torch thread count :func:`particlepred.cli.set_threads` gave this process."""
    from particlepred.evaluation.engine import Engine

    return Engine(workers=getattr(args, "workers", None), kind=getattr(args, "engine", "local"),
                  address=getattr(args, "ray_address", None), threads=int(os.environ.get("OMP_NUM_THREADS") or 1))


def routes_path(args):
    """The route set file a command reads: ``--routes``, else the scenario's shipped one."""
    from particlepred.resources import routeset_path

    return os.fspath(args.routes or routeset_path(args.scenario))


SCENE_MODULES = ("particlepred.scenes.build",)  # what a worker imports first, by command
EVAL_MODULES = SCENE_MODULES + ("particlepred.evaluation.evaluate", "particlepred.evaluation.planning_eval",
                                "particlepred.evaluation.filter_eval")
PREDICT_MODULES = SCENE_MODULES + ("particlepred.evaluation.predict",)


def runner(args, art=None, modules=()):
    """A :class:`~particlepred.evaluation.engine.Runner` for the command's engine; its local
    workers start on entry and import ``modules`` and load ``art`` (an
    :class:`~particlepred.evaluation.shards.Artifacts`) while this process loads its own."""
    from particlepred.evaluation.engine import Runner
    from particlepred.evaluation.shards import warm

    return Runner(engine_of(args), warm=(warm, (tuple(modules), art)))


def primed(art, **loaded):
    """The parent's loaded artifacts (``predictor``, ``cost_model``, ``routeset``,
    ``recordings``), used by the shards that run in this process instead of loading them again."""
    from particlepred.evaluation.shards import primed as _primed

    return _primed(art, **loaded)


def scene_parts(run, args, files, routes, n_future):
    """Each recording's windows (a shard each on ``run``), through ``--cache-dir``;
    ``routes`` a route set file or a set."""
    from particlepred.evaluation.shards import extract_scenes
    from particlepred.scenes.selection import Criteria

    return extract_scenes(run, files, routes, Criteria(n_future=n_future), cache=getattr(args, "cache_dir", None),
                          label=f"particlepred {args.command}: scenes")


def sharded_scenes(run, args, files, routeset, n_future, routes=None):
    """:func:`_scenes_for` sharded by recording: the same set, from :func:`scene_parts`."""
    from particlepred.evaluation.shards import merge_scenes
    from particlepred.scenes.selection import Criteria

    parts = scene_parts(run, args, files, routes_path(args) if routes is None else routes, n_future)
    return merge_scenes(parts, routeset, Criteria(n_future=n_future))


MAX_INT = 1_000_000  # a fixed cap on counts (epochs, samples, strides): not one that depends on the machine
MAX_PARTICLES = 100_000
MAX_SEED = 2**32 - 1  # numpy's and torch's seeds both take it


def _int_at_least(low, high=MAX_INT):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not (low <= value <= high):
            raise argparse.ArgumentTypeError(f"must be in [{low}, {high}], got {value}")
        return value

    return parse


def _float_in(low, high, low_open=False, high_open=False):
    """An argparse type: a finite float in [low, high] (open at an end where asked), so a value
    out of range is refused in one line before any work."""
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        ok = math.isfinite(value) and (low < value if low_open else low <= value) and \
            (value < high if high_open else value <= high)
        if not ok:
            span = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
            raise argparse.ArgumentTypeError(f"must be in {span}, got {text}")
        return value

    return parse


def _png(text):
    """A figure path: the writer makes PNGs only, so refuse another extension before any work."""
    if not text.lower().endswith(".png"):
        raise argparse.ArgumentTypeError(f"figures are written as PNG: {text!r} does not end in .png")
    return text


def _check_entrance(rs, entrance):
    entries = sorted({int(p.lanelets[0]) for p in rs.paths})
    if entrance is not None and int(entrance) not in entries:
        raise ParticlepredError(f"{entrance} is not an entrance of {rs.scenario}; entrances: {entries}")


def _data_args(p, required=True, files_required=False):
    p.add_argument("--data-dir", required=required, help="dataset root with maps/ and recorded_trackfiles/")
    p.add_argument("--scenario", default="DR_USA_Roundabout_FT", help="for example DR_USA_Roundabout_FT")
    p.add_argument("--files", default=None, required=files_required,
                   help="recordings, e.g. 000-029 or 036,040" + ("" if files_required else " (default: all)"))
