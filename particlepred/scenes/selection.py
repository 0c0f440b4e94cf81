"""Automatic selection of the paper's interacting pairs in one recording.

A window at time t0 (5 Hz) is kept for the pair (ego E, pred P) when

- E's route enters the ring and E is still on its entry lane at t0 (before the ring and before
  the cross point);
- P is on the ring at t0;
- their paths meet (:func:`~particlepred.geometry.pairframe.cross_point`, within 1 m), at a
  point on P's ring section and no more than 5 m before E's ring entry;
- P reaches the cross point within ``pred_arrival_max_s`` of t0, E reaches it after t0, and
  their arrival times differ by at most ``arrival_gap_max_s``;
- both are within ``max_dist_m`` (Euclidean) of the cross point at t0;
- both have the full history (``n_hist`` points, t0 included) and future (``n_future``).

Routes come from each track as a whole (its route set, :func:`particlepred.geometry.refine.
route_sets`); the representative route is the best-fitting one. Arrival times use the
recorded track, which is why selection needs the future and is a dataset tool only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from particlepred.geometry.pairframe import PairFrame
from particlepred.geometry.refine import route_sets


@dataclass(frozen=True)
class Criteria:
    """Pair-selection thresholds (defaults: the straightforward selection the project's design
    notes measured, about 1,900 FT pairs in 46 recordings)."""

    cross_tol_m: float = 1.0
    pred_arrival_max_s: float = 4.0
    arrival_gap_max_s: float = 3.0
    max_dist_m: float = 20.0
    entry_slack_m: float = 5.0
    n_hist: int = 6
    n_future: int = 5
    n_surr: int = 6
    surr_radius_m: float = 30.0
    dt: float = 0.2

    def as_dict(self):
        return asdict(self)


@dataclass
class _TrackInfo:
    track: object
    start: int  # index on the recording's 5 Hz grid
    route: int
    member: np.ndarray
    s: np.ndarray
    d: np.ndarray
    s_in: float
    s_out: float


def _track_infos(rec, routeset):
    tracks = [tr for tr in rec.tracks.values() if tr.n >= 2]
    member, mean_d = route_sets(routeset, [tr.xy for tr in tracks])
    step = int(round(rec.dt / 0.1))
    infos, n_off = {}, 0
    for k, tr in enumerate(tracks):
        if not member[k].any():
            n_off += 1
            continue
        r = int(np.argmin(mean_d[k]))
        path = routeset.paths[r]
        s, d = path.to_frenet(tr.xy)
        s_in, s_out = path.ring_span()
        infos[tr.track_id] = _TrackInfo(tr, int(tr.frame[0]) // step, r, member[k], s, d, s_in, s_out)
    return infos, n_off


def _first_reach(s, s0):
    hit = np.flatnonzero(s >= s0)
    return int(hit[0]) if len(hit) else -1


def select_windows(rec, routeset, criteria=Criteria(), frame_cache=None):
    """All selected windows of one 5 Hz recording.

    Parameters
    ----------
    rec : particlepred.io.Recording
        Resampled to 5 Hz (``rec.dt == 0.2``).
    routeset : RouteSet
    criteria : Criteria
    frame_cache : dict, optional
        Shared cache of :class:`PairFrame` by route pair, reused across recordings.

    Returns
    -------
    windows : list of dict
        One per window: ego and pred track ids, the grid index of t0, the pair frame, arrival
        offsets and the two track infos.
    stats : dict
        ``n_tracks`` and ``n_off_route`` (tracks no route contains, never selected).
    """
    c = criteria
    frames = {} if frame_cache is None else frame_cache
    infos, n_off = _track_infos(rec, routeset)
    ring_r = {i: np.isfinite(routeset.paths[i].ring_span()[0]) for i in range(len(routeset))}
    steps_arrive = int(round(c.pred_arrival_max_s / c.dt))
    steps_gap = int(round(c.arrival_gap_max_s / c.dt))
    out = []
    egos = [e for e in infos.values() if ring_r[e.route] and e.s[0] < e.s_in]
    preds = [p for p in infos.values() if ring_r[p.route] and np.any((p.s >= p.s_in) & (p.s <= p.s_out))]
    for E in egos:
        e_lo, e_hi = E.start, E.start + E.track.n - 1
        for P in preds:
            if P.track.track_id == E.track.track_id:
                continue
            lo = max(e_lo, P.start) + c.n_hist - 1
            hi = min(e_hi, P.start + P.track.n - 1) - c.n_future
            if hi < lo:
                continue
            key = (E.route, P.route)
            if key not in frames:
                frames[key] = PairFrame.from_paths(routeset.paths[E.route], routeset.paths[P.route], c.cross_tol_m)
            fr = frames[key]
            if fr is None or fr.s0_ego < E.s_in - c.entry_slack_m or not (P.s_in <= fr.s0_pred <= P.s_out):
                continue
            te = _first_reach(E.s, fr.s0_ego)
            tp = _first_reach(P.s, fr.s0_pred)
            if te < 0 or tp < 0:
                continue
            te += E.start
            tp += P.start
            if abs(te - tp) > steps_gap:
                continue
            t = np.arange(lo, hi + 1)
            ie, ip = t - E.start, t - P.start
            se, sp = E.s[ie], P.s[ip]
            de = np.hypot(*(E.track.xy[ie] - fr.cross_xy).T)
            dp = np.hypot(*(P.track.xy[ip] - fr.cross_xy).T)
            ok = (
                (se < fr.s0_ego)
                & (se < E.s_in)
                & (sp >= P.s_in)
                & (sp <= P.s_out)
                & (tp - t >= 0)
                & (tp - t <= steps_arrive)
                & (te > t)
                & (de <= c.max_dist_m)
                & (dp <= c.max_dist_m)
            )
            for t0 in t[ok]:
                out.append(
                    {"ego": E, "pred": P, "t0": int(t0), "frame": fr, "t_ego": (te - t0) * c.dt, "t_pred": (tp - t0) * c.dt}
                )
    return out, {"n_tracks": len(rec.tracks), "n_off_route": n_off}, infos
