"""The numbers that say whether a scene set (and the route set behind it) is sound."""

from __future__ import annotations

import numpy as np

from particlepred.geometry.footprint import min_gap
from particlepred.geometry.heading import path_heading
from particlepred.geometry.route_posterior import route_posterior


def recorded_gap(scenes, w, n_future):
    """The smallest footprint gap (m) between the pair's recorded futures over the next
    ``n_future`` steps of window ``w``, each heading along its own path from the current one."""
    a, H, F = scenes.arrays, scenes.n_hist, n_future
    heading = {r: path_heading(a[f"{r}_xy"][w, H - 1 : H + F], a[f"{r}_psi"][w, H - 1]) for r in ("pred", "ego")}
    return float(min_gap(a["pred_xy"][w, H : H + F], heading["pred"], *a["pred_dims"][w],
                         a["ego_xy"][w, H : H + F], heading["ego"], *a["ego_dims"][w]))


def _unique_points(scenes, role):
    """Each recorded (file, track, frame) point of ``role`` once: indices into (W, H+F)."""
    a = scenes.arrays
    W, T = a[f"{role}_xy"].shape[:2]
    frames = a["t0"][:, None] + 2 * (np.arange(T) - (scenes.n_hist - 1))[None]
    key = np.stack([np.broadcast_to(a["file"][:, None], (W, T)), np.broadcast_to(a[f"{role}_id"][:, None], (W, T)), frames], -1)
    _, first = np.unique(key.reshape(-1, 3), axis=0, return_index=True)
    return first


def frenet_roundtrip_max(scenes, routeset, max_d=10.0):
    """Largest Cartesian -> Frenet -> Cartesian error (m) over points within ``max_d`` of their path."""
    worst = 0.0
    for role in ("ego", "pred"):
        xy = scenes.arrays[f"{role}_xy"]
        route = scenes.arrays[f"{role}_route"]
        for r in np.unique(route):
            pts = xy[route == r].reshape(-1, 2)
            path = routeset.paths[r]
            s, d = path.to_frenet(pts)
            back, _ = path.to_cartesian(s, d)
            near = np.abs(d) <= max_d
            if near.any():
                worst = max(worst, float(np.hypot(*(back[near] - pts[near]).T).max()))
    return worst


def refpath_offset(scenes):
    """p50 and p95 of ``|d|`` of the scene vehicles on their own route, each point counted once."""
    d = np.concatenate([np.abs(scenes.arrays[f"{r}_sd"][..., 1].ravel()[_unique_points(scenes, r)]) for r in ("ego", "pred")])
    if len(d) == 0:
        return {"p50": None, "p95": None}
    return {"p50": float(np.percentile(d, 50)), "p95": float(np.percentile(d, 95))}


def _ahead(path, s):
    """The lanelets a path still runs through from arc length s on."""
    i = int(np.searchsorted(path.lanelet_s, s, side="right")) - 1
    return tuple(path.lanelets[max(i, 0) :])


AGREE_M = 0.5


def _agree_ahead(routeset, top, truth, s_from, s_to):
    """Does route ``top`` stay within AGREE_M of a route in ``truth`` between two arc lengths?"""
    if truth[top]:
        return True
    s = np.arange(s_from, max(s_to, s_from) + 0.25, 0.25)
    pts, _ = routeset.paths[top].to_cartesian(s)
    for r in np.flatnonzero(truth):
        _, d = routeset.paths[r].to_frenet(pts)
        if np.abs(d).max() <= AGREE_M:
            return True
    return False


def route_accuracy(scenes, routeset):
    """How often the most probable route from the 1 s history is the one the vehicle took.

    Two scores per role, each (vehicle, t0) history counted once:

    - ``full``: the top route is in the vehicle's full-track route set (routes that differ only
      outside the recorded part of the track cannot be told apart even in hindsight, and all
      count). Entry and exit must both be right.
    - ``ahead``: routes are grouped by the lanelets they still run through from the vehicle's
      position (what a predictor needs; the entry a vehicle came from is behind it), group
      probabilities summed; the top group must contain a route of the track's set.
    - ``horizon``: the top route must stay within ``AGREE_M`` of a route of the track's set
      over the stretch the vehicle drives in the window's future: the reference path the
      prediction uses is the right one for that horizon.
    """
    out = {}
    H = scenes.n_hist
    a = scenes.arrays
    for role in ("ego", "pred"):
        keys = np.column_stack([a["file"], a[f"{role}_id"], a["t0"]])
        _, first = np.unique(keys, axis=0, return_index=True)
        full, ahead, horizon = [], [], []
        for w in first:
            hist = a[f"{role}_xy"][w, :H]
            p, _ = route_posterior(routeset, hist)
            truth = a[f"{role}_routes"][w]
            top = int(np.argmax(p))
            full.append(bool(truth[top]))
            s_now, _ = routeset.paths[top].to_frenet(a[f"{role}_xy"][w, H - 1 :])
            horizon.append(_agree_ahead(routeset, top, truth, s_now[0], np.nanmax(s_now)))
            groups = {}
            for r in np.flatnonzero(p > 0):
                s, _ = routeset.paths[r].to_frenet(hist[-1:])
                key = _ahead(routeset.paths[r], s[0])
                g = groups.setdefault(key, [0.0, False])
                g[0] += p[r]
                g[1] |= bool(truth[r])
            ahead.append(max(groups.values(), key=lambda g: g[0])[1] if groups else False)
        out[role] = {"full": float(np.mean(full)) if full else None,
                     "ahead": float(np.mean(ahead)) if ahead else None,
                     "horizon": float(np.mean(horizon)) if horizon else None, "n": len(full)}
    return out


def summarize(scenes, routeset):
    """The JSON summary of ``particlepred scenes``.

    Keys: ``n_pairs``, ``n_windows``, ``per_file`` (pairs per recording), ``per_file_windows``,
    ``frenet_roundtrip_max_m``, ``route_top1_accuracy`` ({"ego", "pred"}, full route) and
    ``route_top1_accuracy_ahead`` (the route ahead) and ``route_top1_accuracy_horizon`` (the
    path over the window's future), see :func:`route_accuracy`;
    ``refpath_offset_m`` ({"p50", "p95"}), ``gt_min_gap_m`` (closest approach of the two
    recorded footprints over all windows), ``criteria`` and the recordings' track counts.
    """
    a = scenes.arrays
    files = scenes.meta["files"]
    keys = np.unique(scenes.pair_keys(), axis=0) if scenes.n_windows else np.zeros((0, 3), int)
    per_file = {f: int((keys[:, 0] == i).sum()) for i, f in enumerate(files)}
    per_file_w = {f: int((a["file"] == i).sum()) for i, f in enumerate(files)}
    acc = route_accuracy(scenes, routeset)
    gap = None
    if scenes.n_windows:
        gap = float(
            min_gap(a["ego_xy"], a["ego_psi"], a["ego_dims"][:, 0], a["ego_dims"][:, 1],
                    a["pred_xy"], a["pred_psi"], a["pred_dims"][:, 0], a["pred_dims"][:, 1]).min()
        )
    return {
        "scenario": scenes.meta["scenario"],
        "n_pairs": int(len(keys)),
        "n_windows": int(scenes.n_windows),
        "per_file": per_file,
        "per_file_windows": per_file_w,
        "frenet_roundtrip_max_m": frenet_roundtrip_max(scenes, routeset),
        "route_top1_accuracy": {r: acc[r]["full"] for r in ("ego", "pred")},
        "route_top1_accuracy_ahead": {r: acc[r]["ahead"] for r in ("ego", "pred")},
        "route_top1_accuracy_horizon": {r: acc[r]["horizon"] for r in ("ego", "pred")},
        "route_histories_scored": {r: acc[r]["n"] for r in ("ego", "pred")},
        "refpath_offset_m": refpath_offset(scenes),
        "gt_min_gap_m": gap,
        "criteria": scenes.meta["criteria"],
        "tracks": {f: st for f, st in scenes.meta["file_stats"].items()},
        "routeset": {"tau": routeset.tau, "training_files": routeset.meta.get("training_files")},
    }
