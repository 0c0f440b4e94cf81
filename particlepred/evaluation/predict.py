"""``particlepred predict --format interpret``: every case of the given recordings predicted by the
filter, written in the INTERPRET submission format, and scored beside the CVAE alone, KF-CA and
constant velocity (:mod:`~particlepred.evaluation.interpret` has the format and the metrics).

The filter streams each (ego, pred) pair's windows in time order, as it would run online, with
a seed per pair (:func:`~particlepred.evaluation.filter_eval.pair_seed`), so a stride gives the
same numbers for the same pair. ``conditional``: the ego's recorded future is its plan; without
it the ego's own predicted marginal stands in. The CVAE alone is unconditioned, its N samples
reduced to six modalities the same way; KF-CA (the model's own prior) and constant velocity
(the recorded velocity at t0) are one modality each.
"""

from __future__ import annotations

import numpy as np
import torch

from particlepred.evaluation.filter_eval import pair_seed, stride_pairs
from particlepred.evaluation.interpret import case_frames, case_metrics, cover_modes, select_modes, summarise, to_10hz
from particlepred.evaluation.shards import PREDICT_STREAM, recording_of, shard_seed
from particlepred.learning.features import kf_prior
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.ratio import FixedRatio

METHODS = ("particlepred", "cvae", "kf_ca", "cv")
#: The filter's ratio r = P_opt / P_s for the submission, per horizon in model steps: None runs
#: the adaptive regime posterior (the stream's default), a number the paper's fixed r. Chosen on
#: validation (028-031, conditional) by minFDE and MR of the six modalities: at 3 s fixed r = 1
#: gave 0.829 / 0.090 against 0.971 / 0.150 adaptive (r = 0.5: 0.862 / 0.102; r = 2: 0.834 / 0.092);
#: at 1 s adaptive 0.095 / 0.000 against r = 1's 0.133 / 0.000 (docs/benchmark.md).
RATIO = {5: None, 15: 1.0}
SELECTIONS = ("coverage", "kmeans")


def _modes(selection, trajs, rng):
    if selection == "coverage":
        return cover_modes(trajs, np.ones(len(trajs)))[0]
    return select_modes(trajs, np.ones(len(trajs)), rng)[0]
CHUNK = 64  # windows per CVAE pass: N samples of each in memory at once


def _cases(scenes, recordings, n_frames):
    """Per window: (recording name, 10 Hz target rows) or None where the recording does not hold
    the target at t0 and at every frame of the case."""
    a, out = scenes.arrays, []
    for w in range(scenes.n_windows):
        name = scenes.meta["files"][a["file"][w]]
        tr = recordings[name].tracks.get(int(a["pred_id"][w]))
        rows = None if tr is None else case_frames(tr, int(a["t0"][w]), n_frames)
        out.append(None if rows is None else (name, tr, rows))
    return out


def predict_cases(predictor, cost_model, scenes, routeset, recordings, conditional=True, n_particles=1000, seed=0,
                  pair_stride=1, selection="coverage", fixed_ratio="default", **filter_kw):
    """Predict and score every case.

    Parameters
    ----------
    predictor, cost_model, routeset
        The CVAE, the IRL cost of its horizon and the route set.
    scenes : SceneSet
        Windows with their recorded futures (:func:`~particlepred.scenes.build.build_scenes`),
        in recording order.
    recordings : dict
        ``{name: Recording}`` at 10 Hz (:func:`~particlepred.io.read_tracks`), the ground truth.
    conditional : bool
        The ego's recorded future as its plan.
    selection : {"coverage", "kmeans"}
        How six modalities are taken from a set: :func:`~particlepred.evaluation.interpret.cover_modes`
        or :func:`~particlepred.evaluation.interpret.select_modes`.
    fixed_ratio : float, None or "default"
        The filter's r: a number fixes it (the paper's filter), None runs the adaptive regime
        posterior, ``"default"`` takes the horizon's :data:`RATIO`.

    Returns
    -------
    rows : list of dict
        The submission's rows (:data:`~particlepred.evaluation.interpret.COLUMNS`).
    result : dict
        ``n_cases``, ``n_windows_skipped`` (the recording lacks the target somewhere in the case),
        ``methods`` (minADE, minFDE, MR per method) and ``by_scenario``. Recording by recording
        (:func:`predict_rows`), then scored once (:func:`predict_summary`): what
        ``particlepred predict`` computes, with or without ``--workers``.
    """
    from particlepred.evaluation.shards import by_recording, split_pairs

    check_selection(selection)
    pairs = stride_pairs(scenes, pair_stride)
    subs = by_recording(scenes)
    parts = [predict_rows(predictor, cost_model, sub, routeset, recordings[recording_of(sub)], ps, conditional=conditional,
                          n_particles=n_particles, seed=seed, selection=selection, fixed_ratio=fixed_ratio, **filter_kw)
             for sub, ps in zip(subs, split_pairs(pairs, scenes))]
    return predict_summary(parts, scenes, predictor.n_future, conditional, selection)


def resolve_ratio(fixed_ratio, n_future):
    """The r a submission runs at: ``"default"`` is the horizon's :data:`RATIO` (None: adaptive).

    Examples
    --------
    >>> resolve_ratio("default", 15), resolve_ratio("default", 5), resolve_ratio(2.0, 15)
    (1.0, None, 2.0)
    """
    if isinstance(fixed_ratio, str):
        if fixed_ratio != "default":
            raise ValueError(f"fixed_ratio must be a number, None or 'default', got {fixed_ratio!r}")
        return RATIO.get(int(n_future))
    return None if fixed_ratio is None else float(fixed_ratio)


def check_selection(selection):
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")


def predict_rows(predictor, cost_model, scenes, routeset, recording, pairs, conditional=True, n_particles=1000, seed=0,
                 selection="coverage", fixed_ratio="default", **filter_kw):
    """The cases of one recording's windows ``scenes`` (its :class:`~particlepred.io.Recording`
    at 10 Hz the ground truth) for its ``pairs`` (P, 3): the submission's rows, each method's
    per-case scores and the count of the pairs' windows. The filter is seeded per pair; the CVAE
    alone by the recording (:func:`~particlepred.evaluation.shards.shard_seed`) and the chunk.
    ``fixed_ratio`` as in :func:`predict_cases`."""
    check_selection(selection)
    r = resolve_ratio(fixed_ratio, predictor.n_future)
    if r is not None:
        filter_kw = dict(filter_kw, ratio=FixedRatio(r))
    a, H, F = scenes.arrays, scenes.n_hist, predictor.n_future
    n10 = 2 * F
    cases = _cases(scenes, {recording_of(scenes): recording}, n10)
    last = a["pred_xy"][:, H - 1]
    per = {m: {} for m in METHODS}  # window -> modes (K, 2F, 2)
    chosen = []
    for pk in pairs:
        ws = scenes.pair_windows(pk)
        ps = pair_seed(seed, pk)
        rng = np.random.default_rng(ps)
        f = PredictionFilter(predictor, cost_model, routeset, n_particles=n_particles, seed=ps, **filter_kw)
        for k, w in enumerate(ws):
            if k and a["t0"][w] - a["t0"][ws[k - 1]] != 2:  # not the next 0.2 s: the stream restarts
                f.reset()
            r = f.step(scenes, w, ego_plan=a["ego_xy"][w, H : H + F] if conditional else None)
            if cases[w] is not None:
                per["particlepred"][w] = _modes(selection, to_10hz(r.pred_xy, last[w]), rng)
                chosen.append(w)
    chosen = np.array(sorted(chosen), dtype=int)
    # the CVAE alone, unconditioned: its samples reduced to six modalities the same way
    chunk_seeds = shard_seed(seed, recording_of(scenes))[PREDICT_STREAM].generate_state(max(1, -(-len(chosen) // CHUNK)))
    for lo in range(0, len(chosen), CHUNK):
        ws = chosen[lo : lo + CHUNK]
        sub = scenes.take(ws)
        batch = predictor.batch(sub, routeset, "posterior", targets=False)
        out = predictor.sample(batch, routeset, n_particles, torch.Generator().manual_seed(int(chunk_seeds[lo // CHUNK])))
        for j, w in enumerate(ws):
            rng = np.random.default_rng(pair_seed(seed, scenes.pair_keys()[w]) + int(a["t0"][w]))
            per["cvae"][w] = _modes(selection, to_10hz(out["xy"][j, :, 0], last[w]), rng)
    if len(chosen):
        kf = kf_prior(scenes.take(chosen), 0, F, predictor.kf, predictor.noise_prior)[0]
        dt10 = 0.1 * np.arange(1, n10 + 1)
        for j, w in enumerate(chosen):
            per["kf_ca"][w] = to_10hz(kf[j], last[w])[None]
            _, tr, rows = cases[w]
            i0 = rows[0] - 1  # the target's row at t0
            per["cv"][w] = (tr.xy[i0] + tr.vxy[i0] * dt10[:, None])[None]
    rows, scores = [], {m: [] for m in METHODS}
    case_id = {}
    for w in chosen:
        name, tr, idx = cases[w]
        gt, psi, v = tr.xy[idx], float(tr.psi[idx[-1]]), float(np.hypot(*tr.vxy[idx[-1]]))
        for m in METHODS:
            scores[m].append(case_metrics(per[m][w], gt, psi, v))
        cid = case_id.setdefault(name, 0)
        case_id[name] = cid + 1
        modes = per["particlepred"][w]
        for t, i in enumerate(idx):
            row = {"recording": name, "case_id": cid, "track_id": int(tr.track_id), "frame_id": int(tr.frame[i]),
                   "timestamp_ms": int(round(tr.t[i] * 1000)), "ego_id": int(a["ego_id"][w])}
            for k in range(modes.shape[0]):
                row[f"x{k + 1}"], row[f"y{k + 1}"] = float(modes[k, t, 0]), float(modes[k, t, 1])
            rows.append(row)
    n_windows = int(sum(len(scenes.pair_windows(pk)) for pk in pairs))
    return {"rows": rows, "scores": scores, "n_cases": int(len(chosen)), "n_windows": n_windows}


def predict_summary(parts, scenes, n_future, conditional, selection):
    """:func:`predict_cases`' ``(rows, result)`` from the pieces of :func:`predict_rows`, one
    part per recording in order."""
    rows = [r for p in parts for r in p["rows"]]
    methods = {m: summarise([s for p in parts for s in p["scores"][m]]) for m in METHODS}
    n_cases, n_windows = sum(p["n_cases"] for p in parts), sum(p["n_windows"] for p in parts)
    scenario = scenes.meta.get("scenario", "unknown")
    return rows, {"n_cases": int(n_cases), "n_windows_skipped": int(n_windows - n_cases),
                  "horizon_s": round(n_future * 0.2, 6), "conditional": bool(conditional), "selection": selection,
                  "methods": methods, "by_scenario": {scenario: methods}}
