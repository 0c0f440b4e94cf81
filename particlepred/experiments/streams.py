"""Streams of one pair through the filter, as recorded or closed-loop, and the ρ study.

Closed loop (``follows`` other than ``"recorded"``): after the first window, the pred's next
observed position is drawn from the named hypothesis of the filter's own last prediction (the
rational density, or the learned samples' kernel density); the ego stays as recorded. With
``"switch"`` the hypothesis alternates every ``switch_every`` steps, starting rational. This
checks identifiability: a filter whose ρ cannot tell its own hypotheses apart cannot tell
drivers apart either.
"""

from __future__ import annotations

import numpy as np

FOLLOWS = ("recorded", "rational", "learned", "switch")


def hypothesis_at(follows, k, every):
    """Which hypothesis draws the observation assimilated at step k (k >= 1)."""
    if follows == "switch":
        return "rational" if ((k - 1) // every) % 2 == 0 else "learned"
    return follows


def draw_next(filt, hypothesis, rng):
    """The pred's next position drawn from the last prediction's component ``hypothesis``."""
    rat, lrn = filt._previous
    if hypothesis == "rational":
        draw = rat.sample(1, rng)
        return (draw[0] if isinstance(draw, tuple) else draw)[0, 0]
    k = rng.choice(len(lrn.weights), p=lrn.weights)
    return lrn.xy[k, 0] + lrn.bandwidth_m * rng.standard_normal(2)


def _with_history(one, hist, dt=0.2):
    """``one`` (a 1-window SceneSet copy) with the pred's history replaced by ``hist`` (H, 2)."""
    a = one.arrays
    a["pred_xy"][0, : len(hist)] = hist
    v = np.diff(hist, axis=0) / dt
    a["pred_v"][0, 1 : len(hist)] = v
    a["pred_v"][0, 0] = v[0]
    if np.hypot(*v[-1]) > 0.2:
        a["pred_psi"][0, len(hist) - 1] = np.arctan2(v[-1, 1], v[-1, 0])
    return one


def stream_pair(filt, scenes, windows, follows="recorded", switch_every=10, rng=None):
    """Step ``filt`` along ``windows`` of one pair; returns (StepResults, who generated each
    step's observation (None for recorded ones))."""
    if follows not in FOLLOWS:
        raise ValueError(f"follows must be one of {FOLLOWS}, got {follows!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    H = scenes.n_hist
    hist, results, who = None, [], []
    for k, w in enumerate(windows):
        one = scenes.take(np.array([w]))
        h = None
        if follows != "recorded":
            if k:
                h = hypothesis_at(follows, k, switch_every)
                hist = np.concatenate([hist[1:], draw_next(filt, h, rng)[None]], 0)
                one = _with_history(one, hist)
            else:
                hist = one.arrays["pred_xy"][0, :H].copy()
        results.append(filt.step(one, 0, ego_plan=scenes.ego_xy[w, H : H + filt.predictor.n_future]))
        who.append(h)
    return results, who


def rho_study(make_filter, scenes, follows=("recorded", "learned"), seed=0):
    """The end-of-stream ρ of every pair of ``scenes``, streamed as recorded and closed-loop.

    Parameters
    ----------
    make_filter : callable
        ``seed -> PredictionFilter`` (a fresh filter per pair and mode).
    follows : tuple of str
        The modes to run (``"learned"`` is the null: streams the learned model generates).

    Returns
    -------
    list of dict
        Per pair: file, ego and pred ids, ``n_steps``, ``yielded`` (the pred reaches the cross
        point first in the recording), ``time_gap_s`` (t_ego − t_pred at the cross point, first
        window), and per mode ``rho_final``, ``p_rational_mean``.
    """
    from particlepred.evaluation.filter_eval import pair_seed

    a = scenes.arrays
    out = []
    for pk in np.unique(scenes.pair_keys(), axis=0):
        ws = scenes.pair_windows(pk)
        w0 = ws[0]
        row = {"file": scenes.meta["files"][int(pk[0])], "ego_id": int(pk[1]), "pred_id": int(pk[2]),
               "n_steps": int(len(ws)), "yielded": bool(a["t_pred"][w0] < a["t_ego"][w0]),
               "time_gap_s": float(a["t_ego"][w0] - a["t_pred"][w0])}
        for mode in follows:
            s = pair_seed(seed, pk)
            res, _ = stream_pair(make_filter(s), scenes, ws, mode, rng=np.random.default_rng(s + 1))
            row[mode] = {"rho_final": float(res[-1].rho_mean),
                         "p_rational_mean": float(np.mean([r.p_rational_now for r in res]))}
        out.append(row)
    return out
