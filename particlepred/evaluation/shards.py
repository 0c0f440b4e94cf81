"""The shard plan of the dataset commands: one shard per recording, run by :mod:`particlepred.evaluation.engine`.

``scenes``, ``evaluate``, ``predict`` and ``fit-irl`` extract each recording's windows as a
shard (:func:`scene_task`, through the scene cache where one is given), merge them into the
set a serial :func:`~particlepred.scenes.build.build_scenes` gives (:func:`merge_scenes`), do
what needs every window at once in the parent (an entrance filter, tracker noise, a pair
stride), and score each recording's windows as a shard again (:func:`evaluate_shard`,
:func:`predict_shard`). Every random draw of a shard comes from its recording
(:func:`shard_seed`) or its pair (:func:`~particlepred.evaluation.filter_eval.pair_seed`), and
every metric is computed once, on the shards' pieces concatenated in recording order: the
serial run does exactly the same, so the results agree bit for bit.

A worker loads the model, the cost and the route set itself, from their paths
(:class:`Artifacts`, kept per process); the serial run uses the parent's own
(:func:`primed`).

Examples
--------
>>> from particlepred.resources import embedded_scenes
>>> rs, sc = embedded_scenes()
>>> [s.n_windows for s in by_recording(sc)], recording_of(sc)
([249], 'vehicle_tracks_033')
>>> concat_rows([{"a": [1], "b": {"c": np.zeros(2)}}, {"a": [2, 3], "b": {"c": np.ones(1)}}])
{'a': [1, 2, 3], 'b': {'c': array([0., 0., 1.])}}
"""

from __future__ import annotations

import os
import warnings
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

# the independent random streams of one recording's shard
CVAE_STREAM, SCORE_STREAM, MPC_STREAM, PREDICT_STREAM = range(4)

#: The JSON keys a run's wall clock sets (the MPC's solve times): all a sharded run may change.
TIMING_KEYS = frozenset({"median_solve_ms", "p90_solve_ms"})


def without_timings(obj, also=()):
    """A JSON value with the :data:`TIMING_KEYS` (and the keys ``also``) dropped at every depth:
    what a sharded run must give exactly as the serial one does.

    Examples
    --------
    >>> without_timings({"rmse": 1.0, "mpc": [{"median_solve_ms": 3.1, "n": 2}]})
    {'rmse': 1.0, 'mpc': [{'n': 2}]}
    """
    drop = TIMING_KEYS | set(also)
    if isinstance(obj, dict):
        return {k: without_timings(v, also) for k, v in obj.items() if k not in drop}
    if isinstance(obj, list):
        return [without_timings(v, also) for v in obj]
    return obj


def shard_seed(seed, recording):
    """The seeds of one recording's shard: a :class:`numpy.random.SeedSequence` per stream
    (``CVAE_STREAM``, ``SCORE_STREAM``, ``MPC_STREAM``, ``PREDICT_STREAM``), from ``seed`` and the
    recording's name, so a recording draws the same whichever others run beside it.

    Examples
    --------
    >>> a = shard_seed(0, "vehicle_tracks_033")[CVAE_STREAM].generate_state(1)
    >>> bool((a == shard_seed(0, "vehicle_tracks_033")[CVAE_STREAM].generate_state(1)).all())
    True
    """
    return np.random.SeedSequence([int(seed), zlib.crc32(str(recording).encode())]).spawn(4)


def recording_of(scenes):
    """The name of the one recording ``scenes`` holds windows of."""
    idx = np.unique(scenes.arrays["file"])
    if len(idx) != 1:
        raise ValueError(f"a shard holds the windows of one recording, not {len(idx)}")
    return scenes.meta["files"][int(idx[0])]


def by_recording(scenes):
    """The windows of each recording that has any, in the order of ``meta["files"]``; each
    keeps the whole set's ``meta`` and file index (so pair keys and seeds stay the same)."""
    f = scenes.arrays["file"]
    return [scenes.take(np.flatnonzero(f == i)) for i in range(len(scenes.meta["files"])) if (f == i).any()]


def concat_rows(parts):
    """Concatenate the shards' pieces: lists are joined, arrays concatenated on their first
    axis, dicts merged key by key (in the first part's key order), and anything else must
    agree."""
    first = parts[0]
    if isinstance(first, dict):
        return {k: concat_rows([p[k] for p in parts]) for k in first}
    if isinstance(first, list):
        return [v for p in parts for v in p]
    if isinstance(first, np.ndarray):
        return np.concatenate(parts)
    if any(p != first for p in parts[1:]):
        raise ValueError(f"shards disagree: {first!r} and {parts[1:]!r}")
    return first


# ----------------------------------------------------------------------------- artifacts
@dataclass(frozen=True)
class Artifacts:
    """What a worker loads itself: paths, or (a route set fitted in this run) the set.

    Examples
    --------
    >>> Artifacts(routes="models/refpaths/DR_USA_Roundabout_FT.npz").model is None
    True
    """

    model: str | None = None
    irl: str | None = None
    routes: object = None


_LOADED: dict = {}


def _load(kind, path):
    """One artifact, loaded once per process. The parent loaded it first (and said any
    warning about it once), so a worker's own load says nothing."""
    key = (kind, os.fspath(path))
    if key not in _LOADED:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if kind == "model":
                from particlepred.learning.predictor import CVAEPredictor

                _LOADED[key] = CVAEPredictor.load(path)
            elif kind == "irl":
                from particlepred.planning.costmodel import CostModel

                _LOADED[key] = CostModel.load(path)
            elif kind == "routes":
                from particlepred.geometry.routeset import RouteSet

                _LOADED[key] = RouteSet.load(path)
            else:  # a recording
                from particlepred.io import read_tracks

                _LOADED[key] = read_tracks(path)
    return _LOADED[key]


def routes_of(spec):
    """The route set named by ``spec`` (a path, or the set itself)."""
    return spec if spec is None or not isinstance(spec, (str, os.PathLike)) else _load("routes", spec)


def artifacts(art):
    """(predictor, cost model, route set) of ``art``; None for what it does not name."""
    return (None if art.model is None else _load("model", art.model), None if art.irl is None else _load("irl", art.irl),
            routes_of(art.routes))


def warm(arg):
    """A worker's warm-up (:class:`~particlepred.evaluation.engine.Runner`'s ``warm``):
    ``arg = (modules, art)``, the modules its shards import and the :class:`Artifacts` they load."""
    import importlib

    modules, art = arg
    for m in modules:
        importlib.import_module(m)
    if art is not None:
        artifacts(art)


@contextmanager
def primed(art, predictor=None, cost_model=None, routeset=None, recordings=None):
    """Let the shards run in this process use the parent's own loaded artifacts (and
    recordings, ``{path: Recording}``) instead of loading them again; forgotten on exit."""
    given = [("model", art.model, predictor), ("irl", art.irl, cost_model), ("routes", art.routes, routeset)]
    given += [("recording", p, rec) for p, rec in (recordings or {}).items()]
    keys = []
    for kind, path, obj in given:
        if obj is not None and isinstance(path, (str, os.PathLike)):  # a set passed as itself needs no entry
            keys.append((kind, os.fspath(path)))
            _LOADED[keys[-1]] = obj
    try:
        yield
    finally:
        for key in keys:
            _LOADED.pop(key, None)


# ----------------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class SceneTask:
    """One recording's extraction."""

    path: str
    routes: object
    criteria: object
    cache: str | None = None


def scene_task(task):
    """The windows of one recording (``file`` index 0), from the cache where it has them."""
    from particlepred.scenes import cache
    from particlepred.scenes.build import build_scenes

    rs = routes_of(task.routes)
    name = cache.key(task.path, rs, task.criteria) if task.cache else None
    if name is not None:
        hit = cache.load(task.cache, name)
        if hit is not None:
            turned = hit.meta["file_stats"][hit.meta["files"][0]].get("turned_yaw")
            if turned:  # as read_tracks would have warned, had it read the recording
                from particlepred.io.tracks import warn_turned_yaw

                warn_turned_yaw(task.path, [str(t) for t in turned], " (scenes from the cache)")
            return hit
    scenes = build_scenes([task.path], rs, task.criteria)
    if name is not None:
        cache.store(task.cache, name, scenes)
    return scenes


def merge_scenes(parts, routeset, criteria):
    """One recording's sets (:func:`scene_task`) merged into the set
    :func:`~particlepred.scenes.build.build_scenes` gives on all of them."""
    from particlepred.scenes.dataset import KEYS, SceneSet

    arrays = {}
    for k in KEYS:
        vals = [p.arrays[k] for p in parts]
        if k == "file":
            vals = [np.full(len(v), i, dtype=np.int64) for i, v in enumerate(vals)]
        arrays[k] = np.concatenate(vals) if vals else np.zeros((0,))
    meta = {"scenario": routeset.scenario, "files": [p.meta["files"][0] for p in parts], "routes": routeset.names,
            "criteria": criteria.as_dict(), "file_stats": {p.meta["files"][0]: p.meta["file_stats"][p.meta["files"][0]]
                                                           for p in parts}}
    return SceneSet(arrays, meta)


def extract_scenes(run, files, routes, criteria, cache=None, label="scenes"):
    """The windows of ``files`` (paths), one shard per recording on ``run`` (a
    :class:`~particlepred.evaluation.engine.Runner`); ``routes`` a path or a route set."""
    tasks = [SceneTask(os.fspath(f), routes, criteria, cache) for f in files]
    parts = run.map(scene_task, tasks, label=label, count=lambda s: s.n_windows)
    return parts


# ----------------------------------------------------------------------------- evaluate
@dataclass(frozen=True)
class EvalShard:
    """One recording's part of ``evaluate``: the CVAE and the baselines, and where asked the
    MPC (``mpc``: ``examples``, ``scale``) and the filter (``filter``: the pairs of this
    recording to stream and :func:`~particlepred.evaluation.filter_eval.filter_rows`' options)."""

    art: Artifacts
    scenes: object
    n_samples: int
    seed: int
    mpc: dict | None = None
    filter: dict | None = None


def evaluate_shard(task):
    """:func:`~particlepred.evaluation.evaluate.cvae_rows` and, where asked, the MPC's and the
    filter's rows of one recording."""
    from particlepred.evaluation.evaluate import cvae_rows

    pred, cost, rs = artifacts(task.art)
    sc = task.scenes
    out = {"n_windows": sc.n_windows, "cvae": cvae_rows(pred, sc, rs, task.n_samples, task.seed)}
    if task.mpc is not None:
        from particlepred.evaluation.planning_eval import mpc_rows

        rng = np.random.default_rng(shard_seed(0, recording_of(sc))[MPC_STREAM])
        out["mpc"] = mpc_rows(cost, sc, rs, routes=out["cvae"]["routes"][:, 0], rng=rng, **task.mpc)
    if task.filter is not None:
        from particlepred.evaluation.filter_eval import filter_rows

        out["filter"] = filter_rows(pred, cost, sc, rs, seed=task.seed, **task.filter)
    return out


def split_pairs(pairs, scenes):
    """``pairs`` (P, 3) (file, ego, pred), one array per recording of :func:`by_recording`."""
    return [pairs[pairs[:, 0] == int(sub.arrays["file"][0])] for sub in by_recording(scenes)]


# ----------------------------------------------------------------------------- predict
@dataclass(frozen=True)
class PredictShard:
    """One recording's part of ``predict``: its pairs' cases (``recording``: its CSV's path)."""

    art: Artifacts
    scenes: object
    recording: str
    pairs: np.ndarray
    options: dict = field(default_factory=dict)


def predict_shard(task):
    """:func:`~particlepred.evaluation.predict.predict_rows` of one recording."""
    from particlepred.evaluation.predict import predict_rows

    pred, cost, rs = artifacts(task.art)
    rec = _load("recording", task.recording)
    return predict_rows(pred, cost, task.scenes, rs, rec, task.pairs, **task.options)
