"""From a stream of :class:`~particlepred.adapters.Observation` to the filter's scene windows.

:class:`ObservationBuffer` keeps the last second of every track (6 points at 5 Hz) and builds
the one-window :class:`~particlepred.scenes.dataset.SceneSet` the filter steps on: ego and pred
histories, the surrounding vehicles' histories, sizes. It never raises on an odd observation:
:meth:`ObservationBuffer.add` returns the problem (NaN, a size <= 0, time going backwards) and
drops that observation, so the stream carries on.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from particlepred.scenes.dataset import KEYS, OPTIONAL, SceneSet

DT = 0.2
FORGET_S = 2.0  # s: a track unseen this long is dropped from the buffer


class ObservationBuffer:
    """The recent history of every track.

    Parameters
    ----------
    n_hist : int
        History points per window (6 = 1 s at 5 Hz, t0 included).
    n_surr, surr_radius_m : int, float
        Surrounding vehicles kept per window, nearest first, within this distance of ego or pred.
    forget_s : float
        A track whose last observation is this much older than the newest one is dropped.
    """

    def __init__(self, n_hist=6, n_surr=6, surr_radius_m=30.0, scenario="stream", routes=(), forget_s=FORGET_S):
        self.n_hist, self.n_surr, self.surr_radius_m, self.forget_s = n_hist, n_surr, surr_radius_m, forget_s
        self.tracks = {}
        self.latest = -np.inf  # the newest observation time seen
        self.meta = {"scenario": scenario, "files": ["stream"], "routes": list(routes),
                     "criteria": {"n_hist": n_hist, "n_future": 0, "dt": DT}}

    def add(self, ob):
        """Append an observation; returns None, or why it was dropped."""
        problem = ob.problem()
        if problem is None and ob.t > self.latest:
            self.latest = ob.t
            # a track not seen for forget_s is gone: without this the buffer keeps every id it
            # has ever seen, and window() slows down with them
            stale = [tid for tid, buf in self.tracks.items() if buf and buf[-1].t < self.latest - self.forget_s]
            for tid in stale:
                del self.tracks[tid]
        if problem is None:
            buf = self.tracks.setdefault(ob.track_id, deque(maxlen=self.n_hist))
            if buf and ob.t <= buf[-1].t:
                problem = f"time {ob.t} is not after {buf[-1].t}"
            elif buf and abs(ob.t - buf[-1].t - DT) > 0.05:
                buf.clear()  # a gap: the history restarts, it is not interpolated
                buf.append(ob)
            else:
                buf.append(ob)
        return None if problem is None else f"track {ob.track_id} at t={ob.t}: {problem}"

    def ready(self, track_id):
        return len(self.tracks.get(track_id, ())) == self.n_hist

    def window(self, ego_id, pred_id):
        """The one-window SceneSet of the pair, or None until both have a full history."""
        if not (self.ready(ego_id) and self.ready(pred_id)):
            return None
        H, K = self.n_hist, self.n_surr
        a = {}
        for role, tid in (("ego", ego_id), ("pred", pred_id)):
            obs = self.tracks[tid]
            a[f"{role}_xy"] = np.array([[o.x, o.y] for o in obs])[None]
            a[f"{role}_v"] = np.array([[o.vx, o.vy] for o in obs])[None]
            a[f"{role}_psi"] = np.array([o.heading for o in obs])[None]
            a[f"{role}_dims"] = np.array([[obs[-1].length, obs[-1].width]])
            a[f"{role}_pos_std"] = np.array([_pos_std(obs)])
        now = {r: a[f"{r}_xy"][0, -1] for r in ("ego", "pred")}
        t0 = self.tracks[ego_id][-1].t
        near = []
        for tid, obs in self.tracks.items():
            if tid in (ego_id, pred_id) or abs(obs[-1].t - t0) > 1e-6:
                continue
            dist = min(np.hypot(*(np.array([obs[-1].x, obs[-1].y]) - now[r])) for r in now)
            if dist <= self.surr_radius_m:
                near.append((dist, tid))
        sxy = np.full((1, K, H, 2), np.nan)
        spsi = np.full((1, K, H), np.nan)
        sdims = np.full((1, K, 2), np.nan)
        for k, (_, tid) in enumerate(sorted(near)[:K]):
            obs = list(self.tracks[tid])
            m = len(obs)
            sxy[0, k, H - m :] = [[o.x, o.y] for o in obs]
            spsi[0, k, H - m :] = [o.heading for o in obs]
            sdims[0, k] = (obs[-1].length, obs[-1].width)
        a.update(surr_xy=sxy, surr_psi=spsi, surr_dims=sdims)
        # Fields only a recorded future could fill stay neutral: nothing at inference reads them.
        zeros = {"file": 0, "ego_id": ego_id, "pred_id": pred_id, "t0": int(round(t0 * 10)), "ego_route": 0,
                 "pred_route": 0, "s0_ego": 0.0, "s0_pred": 0.0, "t_ego": np.nan, "t_pred": np.nan}
        for k, v in zeros.items():
            a[k] = np.array([v])
        a["cross_xy"] = np.full((1, 2), np.nan)
        a["ego_routes"] = a["pred_routes"] = np.zeros((1, max(len(self.meta["routes"]), 1)), bool)
        a["ego_sd"] = a["pred_sd"] = np.full((1, H, 2), np.nan)
        assert set(a) == set(KEYS) | set(OPTIONAL)
        return SceneSet(a, self.meta)


def _pos_std(obs):
    """The history's position std per axis from the observations' covariances (the mean of
    sqrt(trace / 2) over those that carry a finite, positive semi-definite one; 0 without)."""
    vals = []
    for o in obs:
        c = getattr(o, "covariance", None)
        if c is None:
            continue
        c = np.asarray(c, dtype=np.float64)
        if c.shape == (2, 2) and np.isfinite(c).all() and np.trace(c) >= 0:
            vals.append(np.sqrt(np.trace(c) / 2.0))
    return float(np.mean(vals)) if vals else 0.0
