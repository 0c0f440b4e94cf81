"""Build a :class:`SceneSet` from recordings, and summarise it."""

from __future__ import annotations

import os

import numpy as np

from particlepred.io import read_tracks
from particlepred.scenes.dataset import SceneSet
from particlepred.scenes.selection import Criteria, select_windows


def _rows(track, idx):
    """Rows ``idx`` of a track (indices on its own grid), NaN outside it."""
    ok = (idx >= 0) & (idx < track.n)
    j = np.clip(idx, 0, track.n - 1)
    xy = np.where(ok[:, None], track.xy[j], np.nan)
    psi = np.where(ok, track.psi[j], np.nan)
    v = np.where(ok[:, None], track.vxy[j], np.nan)
    return xy, psi, v


def _surrounding(rec_tracks, starts, ego, pred, t0, c):
    K, H = c.n_surr, c.n_hist
    xy = np.full((K, H, 2), np.nan)
    psi = np.full((K, H), np.nan)
    dims = np.full((K, 2), np.nan)
    here = []
    for tid, tr in rec_tracks.items():
        i = t0 - starts[tid]
        if tid in (ego.track_id, pred.track_id) or not (0 <= i < tr.n):
            continue
        dist = min(np.hypot(*(tr.xy[i] - ego.xy[t0 - starts[ego.track_id]])), np.hypot(*(tr.xy[i] - pred.xy[t0 - starts[pred.track_id]])))
        if dist <= c.surr_radius_m:
            here.append((dist, tid))
    for k, (_, tid) in enumerate(sorted(here)[:K]):
        tr = rec_tracks[tid]
        hxy, hpsi, _ = _rows(tr, np.arange(t0 - H + 1, t0 + 1) - starts[tid])
        xy[k], psi[k], dims[k] = hxy, hpsi, (tr.length, tr.width)
    return xy, psi, dims


def build_scenes(files, routeset, criteria=Criteria(), progress=None):
    """Select windows in every recording of ``files``.

    Parameters
    ----------
    files : list of str
        INTERACTION track files (10 Hz); they are resampled to 5 Hz on a shared grid.
    routeset : RouteSet
    criteria : Criteria
    progress : callable, optional
        Called with each file name as it is processed.

    Returns
    -------
    SceneSet
    """
    c = criteria
    cols = {k: [] for k in ("file ego_id pred_id t0 ego_xy pred_xy ego_psi pred_psi ego_v pred_v ego_dims "
                             "pred_dims ego_route pred_route ego_routes pred_routes ego_sd pred_sd s0_ego s0_pred "
                             "cross_xy t_ego t_pred surr_xy surr_psi surr_dims").split()}
    names, stats, cache = [], {}, {}
    step = int(round(c.dt / 0.1))
    for fi, f in enumerate(files):
        name = os.path.splitext(os.path.basename(f))[0]
        names.append(name)
        if progress:
            progress(name)
        rec = read_tracks(f).resample(step)
        wins, st, _ = select_windows(rec, routeset, c, cache)
        # the tracks whose recorded yaw read_tracks turned round, kept with the windows so that a
        # scene cache hit (which reads no recording) can still say so
        stats[name] = dict(st, turned_yaw=[int(t) for t in rec.turned_yaw])
        starts = {tid: int(tr.frame[0]) // step for tid, tr in rec.tracks.items()}
        for w in wins:
            E, P, t0, fr = w["ego"], w["pred"], w["t0"], w["frame"]
            rng = np.arange(t0 - c.n_hist + 1, t0 + c.n_future + 1)
            for role, info, s0 in (("ego", E, fr.s0_ego), ("pred", P, fr.s0_pred)):
                xy, psi, v = _rows(info.track, rng - info.start)
                cols[f"{role}_xy"].append(xy)
                cols[f"{role}_psi"].append(psi)
                cols[f"{role}_v"].append(v)
                cols[f"{role}_dims"].append((info.track.length, info.track.width))
                cols[f"{role}_route"].append(info.route)
                cols[f"{role}_routes"].append(info.member)
                j = rng - info.start
                cols[f"{role}_sd"].append(np.column_stack([info.s[j] - s0, info.d[j]]))
            sxy, spsi, sdims = _surrounding(rec.tracks, starts, E.track, P.track, t0, c)
            cols["surr_xy"].append(sxy)
            cols["surr_psi"].append(spsi)
            cols["surr_dims"].append(sdims)
            cols["file"].append(fi)
            cols["ego_id"].append(E.track.track_id)
            cols["pred_id"].append(P.track.track_id)
            cols["t0"].append(t0 * step)
            cols["s0_ego"].append(fr.s0_ego)
            cols["s0_pred"].append(fr.s0_pred)
            cols["cross_xy"].append(fr.cross_xy)
            cols["t_ego"].append(w["t_ego"])
            cols["t_pred"].append(w["t_pred"])
    H, F, K, R = c.n_hist, c.n_future, c.n_surr, len(routeset)
    empty = {"ego_xy": (0, H + F, 2), "pred_xy": (0, H + F, 2), "ego_v": (0, H + F, 2), "pred_v": (0, H + F, 2),
             "ego_sd": (0, H + F, 2), "pred_sd": (0, H + F, 2), "ego_psi": (0, H + F), "pred_psi": (0, H + F),
             "ego_dims": (0, 2), "pred_dims": (0, 2), "ego_routes": (0, R), "pred_routes": (0, R),
             "cross_xy": (0, 2), "surr_xy": (0, K, H, 2), "surr_psi": (0, K, H), "surr_dims": (0, K, 2)}
    arrays = {}
    for k, v in cols.items():
        arrays[k] = np.asarray(v) if v else np.zeros(empty.get(k, (0,)))
    for k in ("file", "ego_id", "pred_id", "t0", "ego_route", "pred_route"):
        arrays[k] = arrays[k].astype(np.int64)
    for k in ("ego_routes", "pred_routes"):
        arrays[k] = arrays[k].astype(bool)
    meta = {
        "scenario": routeset.scenario,
        "files": names,
        "routes": routeset.names,
        "criteria": c.as_dict(),
        "file_stats": stats,
    }
    return SceneSet(arrays, meta)
