"""From a stream of :class:`~particlepred.smc.observation.Observation` to the filter's scene windows.

:class:`ObservationBuffer` keeps the recent raw observations of every track, at whatever rate
and timing the tracker delivers them (10 Hz, 30 Hz, jittered, with drops), and builds the
one-window :class:`~particlepred.scenes.dataset.SceneSet` the filter steps on by interpolating
each track onto the model's 5 Hz grid ending at a given time: ego and pred histories, the
surrounding vehicles' histories, sizes, and the reported position std. A grid point needs two
observations that bracket it at most :data:`MAX_GAP_S` apart, or, just beyond the first or the
last observation (within :data:`TIME_TOL_S`), one that carries it there by its own velocity; a
longer gap therefore restarts the history until it again covers 1 s. Positions and velocities
are interpolated linearly, headings along the shorter arc; a track whose reported heading points
against its velocity in most of its observations moving at >= 1 m/s so far has it turned round
(:meth:`ObservationBuffer.yaw_turned`, the rule :func:`~particlepred.io.tracks.oriented_yaw`
applies to a recorded track).

It never raises on an odd observation: :meth:`ObservationBuffer.add` returns the problem (NaN, a
size <= 0, time not after the track's last) and drops that observation, so the stream carries on.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from particlepred.io.tracks import points_backwards, turned_round, yaw_votes
from particlepred.limits import MAX_SPEED_MPS

DT = 0.2
FORGET_S = 2.0  # s: a track unseen this long is dropped from the buffer
MAX_GAP_S = 0.5  # s: two observations further apart than this are not interpolated between
TIME_TOL_S = 0.02  # s: an observation this close to a grid time stands for it (jitter, float times)
KEEP_S = 1.6  # s of raw observations kept per track: the 1 s grid plus room for a gap at its start
JUMP_SLACK_M = 3.0  # m: a tracker's own position error on top of the largest plausible motion
JUMP_S = 30.0  # s: an observation this far ahead of the newest is dropped unless a second one confirms it
YAW_MIN_MOVING = 5  # moving observations a track needs before its heading may be turned round (noisy first velocities)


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
    dt : float
        The model's step, s: the grid's spacing (the filter passes its model's own).
    """

    def __init__(self, n_hist=6, n_surr=6, surr_radius_m=30.0, scenario="stream", routes=(), forget_s=FORGET_S,
                 dt=DT):
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite time step > 0, got {dt!r}")
        self.n_hist, self.n_surr, self.surr_radius_m, self.forget_s = n_hist, n_surr, surr_radius_m, forget_s
        self.dt = float(dt)
        # raw observations kept: the grid plus room for a gap at its start
        self.keep_s = max(KEEP_S, (n_hist - 1) * self.dt + MAX_GAP_S + TIME_TOL_S)
        self.tracks = {}
        self.latest = -np.inf  # the newest observation time seen
        self._jump = None  # a far-ahead time seen once, waiting for a second observation to confirm it
        # per track: [observations moving at >= 1 m/s, those whose heading points against the velocity]
        self.yaw_counts = {}
        self.newly_turned = []  # (track id, t, backwards, moving) of tracks turned since take_turned()
        self.meta = {"scenario": scenario, "files": ["stream"], "routes": list(routes),
                     "criteria": {"n_hist": n_hist, "n_future": 0, "dt": self.dt}}

    def add(self, ob):
        """Append an observation; returns None, or why it was dropped."""
        problem = ob.problem()
        if problem is None and self.tracks and ob.t > self.latest + JUMP_S:
            # one glitched timestamp far ahead would make every track stale at once; a stream that
            # really moved on confirms the jump with a second observation near that time
            if self._jump is None or abs(ob.t - self._jump) > 1.0:
                self._jump = ob.t
                return f"track {ob.track_id} at t={ob.t}: {ob.t - self.latest:.0f} s ahead of the stream, dropped"
        if problem is None:
            self._jump = None
        if problem is None and ob.t > self.latest:
            self.latest = ob.t
            # a track not seen for forget_s is gone: without this the buffer keeps every id it
            # has ever seen, and window() slows down with them
            stale = [tid for tid, buf in self.tracks.items() if buf and buf[-1].t < self.latest - self.forget_s]
            for tid in stale:
                del self.tracks[tid]
                self.yaw_counts.pop(tid, None)
        if problem is None:
            buf = self.tracks.setdefault(track_key(ob.track_id), deque())
            jump = np.hypot(ob.x - buf[-1].x, ob.y - buf[-1].y) if buf else 0.0
            if buf and ob.t <= buf[-1].t:
                problem = f"time {ob.t} is not after {buf[-1].t}"
            elif buf and jump > MAX_SPEED_MPS * (ob.t - buf[-1].t) + JUMP_SLACK_M:
                problem = f"implausible jump of {jump:.0f} m in {ob.t - buf[-1].t:.2f} s, dropped"
            else:
                buf.append(ob)
                while buf and buf[0].t < ob.t - self.keep_s:
                    buf.popleft()
                against, moving = yaw_votes(ob.heading, (ob.vx, ob.vy))
                if moving:  # counted over the track's life, not the buffer's
                    before = self.yaw_turned(ob.track_id)
                    n = self.yaw_counts.setdefault(track_key(ob.track_id), [0, 0])
                    n[0] += moving
                    n[1] += against
                    if not before and self.yaw_turned(ob.track_id):
                        self.newly_turned.append((ob.track_id, ob.t, n[1], n[0]))
        return None if problem is None else f"track {ob.track_id} at t={ob.t}: {problem}"

    def yaw_turned(self, track_id):
        """Whether the track's heading is turned round in its windows: of its observations so far
        moving at >= 1 m/s (at least :data:`YAW_MIN_MOVING`), more than half point more than 90°
        from their velocity. One decision per track, as :func:`~particlepred.io.tracks.oriented_yaw`
        makes for a recorded track: a vehicle that waits or briefly reverses keeps it."""
        n = self.yaw_counts.get(track_key(track_id))
        return n is not None and points_backwards(n[1], n[0], YAW_MIN_MOVING)

    def take_turned(self):
        """The flags' messages, (track id, t, message), of the tracks whose heading was turned
        round since the last call (each track once, when its observations first decide it)."""
        out = [(tid, t, f"track {tid} at t={t}: its heading points against its velocity in {b} of its {m} "
                        "moving observations; turned round") for tid, t, b, m in self.newly_turned]
        self.newly_turned = []
        return out

    def grid(self, t):
        """The history's grid times ending at ``t`` (n_hist,), oldest first."""
        return t - self.dt * np.arange(self.n_hist - 1, -1, -1)

    def last_time(self, track_id):
        buf = self.tracks.get(track_key(track_id))
        return buf[-1].t if buf else None

    def _at(self, track_id, times, partial=False):
        """The track interpolated at ``times``: (xy, v, psi, observations used), or None where a
        time is not covered (see the module docstring); with ``partial`` the uncovered times are
        NaN instead (None only for an unknown track)."""
        obs = self.tracks.get(track_key(track_id))
        if not obs:
            return None
        ts = np.fromiter((o.t for o in obs), np.float64, len(obs))
        vals = np.array([(o.x, o.y, o.vx, o.vy) for o in obs])
        psi = np.fromiter((o.heading for o in obs), np.float64, len(obs))
        if self.yaw_turned(track_id):  # its heading points backwards (see add): turned round
            psi = turned_round(psi)
        out, out_psi, used = np.full((len(times), 4), np.nan), np.full(len(times), np.nan), set()
        for k, tau in enumerate(times):
            j = int(np.argmin(np.abs(ts - tau)))
            if abs(ts[j] - tau) <= 1e-9:  # an observation at this very time: itself
                out[k], out_psi[k] = vals[j], psi[j]
                used.add(j)
                continue
            i = int(np.searchsorted(ts, tau)) - 1
            if 0 <= i and i + 1 < len(ts) and ts[i + 1] - ts[i] <= MAX_GAP_S:  # bracketed: interpolate
                f = (tau - ts[i]) / (ts[i + 1] - ts[i])
                out[k] = vals[i] + f * (vals[i + 1] - vals[i])
                out_psi[k] = np.angle(np.exp(1j * (psi[i] + f * np.angle(np.exp(1j * (psi[i + 1] - psi[i]))))))
                used.update((i, i + 1))
            elif abs(ts[j] - tau) <= TIME_TOL_S and (j == 0 or j == len(ts) - 1):
                # just beyond either end (jitter): carried by the observation's own velocity
                h = tau - ts[j]
                out[k] = vals[j] + h * np.array([vals[j, 2], vals[j, 3], 0.0, 0.0])
                out_psi[k] = psi[j]
                used.add(j)
            elif not partial:
                return None
        return out[:, :2], out[:, 2:], out_psi, [obs[j] for j in sorted(used)]

    def covariance_at(self, track_id, t):
        """The covariance of the track's observation nearest ``t`` (None without one)."""
        obs = self.tracks.get(track_key(track_id))
        return min(obs, key=lambda o: abs(o.t - t)).covariance if obs else None

    def ready(self, track_id, t=None):
        """Whether the track's history covers the grid ending at ``t`` (default: its last time)."""
        t = self.last_time(track_id) if t is None else t
        return t is not None and self._at(track_id, self.grid(t)) is not None

    def history(self, ego_id, pred_id, t=None):
        """The pair's :class:`~particlepred.scenes.history.PairHistory` on the grid ending at
        ``t`` (default: the older of the two tracks' last times), or None until both histories
        cover it."""
        from particlepred.scenes.history import PairHistory

        if t is None:
            t_e, t_p = self.last_time(ego_id), self.last_time(pred_id)
            if t_e is None or t_p is None:
                return None
            t = min(t_e, t_p)
        H, K = self.n_hist, self.n_surr
        times = self.grid(t)
        got = {"ego": self._at(ego_id, times), "pred": self._at(pred_id, times)}
        if got["ego"] is None or got["pred"] is None:
            return None
        kw = {}
        for role, tid in (("ego", ego_id), ("pred", pred_id)):
            xy, v, psi, used = got[role]
            last = self.tracks[track_key(tid)][-1]
            kw.update({f"{role}_xy": xy, f"{role}_v": v, f"{role}_psi": psi,
                       f"{role}_dims": (last.length, last.width), f"{role}_pos_std": _pos_std(used)})
        now = {r: kw[f"{r}_xy"][-1] for r in ("ego", "pred")}
        near = []
        for tid, obs in self.tracks.items():
            if tid in (track_key(ego_id), track_key(pred_id)) or obs[-1].t < t - MAX_GAP_S or obs[0].t > t + MAX_GAP_S:
                continue
            at = self._at(tid, times, partial=True)  # a neighbour's history as far back as it is covered
            if at is None or not np.isfinite(at[0][-1]).all():
                continue
            dist = min(np.hypot(*(at[0][-1] - now[r])) for r in now)
            if dist <= self.surr_radius_m:
                near.append((dist, tid, at))
        sxy, spsi, sdims = np.full((K, H, 2), np.nan), np.full((K, H), np.nan), np.full((K, 2), np.nan)
        for k, (_, tid, at) in enumerate(sorted(near, key=lambda n: n[0])[:K]):
            sxy[k], spsi[k] = at[0], at[2]
            sdims[k] = (self.tracks[tid][-1].length, self.tracks[tid][-1].width)
        return PairHistory(t=t, surr_xy=sxy, surr_psi=spsi, surr_dims=sdims, ego_id=ego_id, pred_id=pred_id,
                           dt=self.dt, **kw)

    def window(self, ego_id, pred_id, t=None):
        """:meth:`history` as the one-window SceneSet the models work on
        (:meth:`~particlepred.scenes.history.PairHistory.to_scenes`), or None."""
        h = self.history(ego_id, pred_id, t)
        return None if h is None else h.to_scenes(self.n_surr, meta=self.meta)


def track_key(tid):
    """A track id as the buffer keys it: integers (numpy's too) as int, so 7 and np.int64(7) are
    one track; anything else hashable (a tracker's string or UUID ids) as it is."""
    import numbers

    if isinstance(tid, numbers.Integral):
        return int(tid)
    hash(tid)  # a TypeError here names an id that cannot key a track
    return tid


def _pos_std(obs):
    """The history's position std per axis from the observations' covariances (the mean of
    sqrt(trace / 2) over those that carry a finite one with a non-negative trace; 0 without;
    :meth:`Observation.problem` already refused the others)."""
    vals = []
    for o in obs:
        c = getattr(o, "covariance", None)
        if c is None:
            continue
        c = np.asarray(c, dtype=np.float64)
        if c.shape == (2, 2) and np.isfinite(c).all() and np.trace(c) >= 0:
            vals.append(np.sqrt(np.trace(c) / 2.0))
    return float(np.mean(vals)) if vals else 0.0
