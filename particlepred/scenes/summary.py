"""The numbers that say whether a scene set (and the route set behind it) is sound."""

from __future__ import annotations

import numpy as np

from particlepred.geometry.footprint import min_gap
from particlepred.geometry.route_posterior import route_posterior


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
    """p50 and p95 of |d| of the scene vehicles on their own route, each point counted once."""
    d = np.concatenate([np.abs(scenes.arrays[f"{r}_sd"][..., 1].ravel()[_unique_points(scenes, r)]) for r in ("ego", "pred")])
    if len(d) == 0:
        return {"p50": None, "p95": None}
    return {"p50": float(np.percentile(d, 50)), "p95": float(np.percentile(d, 95))}


def route_accuracy(scenes, routeset):
    """How often the most probable route from the 1 s history is one the vehicle drove.

    "Drove" is the vehicle's full-track route set: routes that differ only outside the part of
    the track that was recorded cannot be told apart even in hindsight, and all count.
    Each (vehicle, t0) history is scored once.
    """
    out = {}
    H = scenes.n_hist
    for role in ("ego", "pred"):
        a = scenes.arrays
        keys = np.column_stack([a["file"], a[f"{role}_id"], a["t0"]])
        _, first = np.unique(keys, axis=0, return_index=True)
        hits = []
        for w in first:
            p, _ = route_posterior(routeset, a[f"{role}_xy"][w, :H])
            hits.append(bool(a[f"{role}_routes"][w, int(np.argmax(p))]))
        out[role] = float(np.mean(hits)) if hits else None
        out[f"n_{role}_histories"] = len(hits)
    return out


def summarize(scenes, routeset):
    """The JSON summary of ``particlepred scenes``.

    Keys: ``n_pairs``, ``n_windows``, ``per_file`` (pairs per recording), ``per_file_windows``,
    ``frenet_roundtrip_max_m``, ``route_top1_accuracy`` ({"ego", "pred"}),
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
        "route_top1_accuracy": {"ego": acc["ego"], "pred": acc["pred"]},
        "route_histories_scored": {"ego": acc["n_ego_histories"], "pred": acc["n_pred_histories"]},
        "refpath_offset_m": refpath_offset(scenes),
        "gt_min_gap_m": gap,
        "criteria": scenes.meta["criteria"],
        "tracks": {f: st for f, st in scenes.meta["file_stats"].items()},
        "routeset": {"tau": routeset.tau, "training_files": routeset.meta.get("training_files")},
    }
