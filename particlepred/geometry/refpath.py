"""Smooth reference paths with arc length, heading and curvature, and their Frenet frame.

A :class:`ReferencePath` is a dense polyline (0.5 m spacing) with exact cumulative arc length
``s`` and a continuous heading. Conversions are batched numba kernels
(:mod:`particlepred.geometry._kernels`); see that module for the exact definition of the frame,
which makes Cartesian -> Frenet -> Cartesian exact to 1e-9 m for every point closer to the
path than its radius of curvature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _gaussian_filter1d(*args, **kw):
    """scipy.ndimage's, imported on first use: scipy.ndimage takes ~0.4 s to import, and only
    building a path smooths one (loading a route set does not)."""
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(*args, **kw)


DS = 0.5
"""Vertex spacing of reference paths, in metres."""


def resample_polyline(xy, ds=DS):
    """Resample a polyline at uniform arc-length spacing.

    Parameters
    ----------
    xy : array_like, shape (M, 2)
        Vertices; consecutive duplicates are dropped.
    ds : float
        Target spacing in metres; the last vertex is always kept.

    Returns
    -------
    ndarray, shape (K, 2)

    Examples
    --------
    >>> resample_polyline([[0.0, 0.0], [2.0, 0.0]], ds=0.5).shape
    (5, 2)
    """
    xy = np.asarray(xy, dtype=np.float64)
    seg = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    xy = xy[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    n = max(int(np.ceil(s[-1] / ds)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])])


def smooth_polyline(xy, sigma_m=2.0, ds=DS):
    """Gaussian-smooth a polyline along its arc length, keeping both end points.

    The ends are padded by linear extrapolation, so smoothing neither shortens the path nor
    bends its ends towards the middle.

    Examples
    --------
    >>> line = smooth_polyline([[0.0, 0.0], [10.0, 0.0]])
    >>> bool(np.allclose(line[:, 1], 0.0))
    True
    """
    xy = resample_polyline(xy, ds)
    if len(xy) < 3 or sigma_m <= 0:
        return xy
    pad = int(np.ceil(3 * sigma_m / ds))
    k = np.arange(1, pad + 1)[:, None]
    head = xy[0] - k[::-1] * (xy[1] - xy[0])
    tail = xy[-1] + k * (xy[-1] - xy[-2])
    ext = np.vstack([head, xy, tail])
    sm = _gaussian_filter1d(ext, sigma_m / ds, axis=0, mode="nearest")[pad:-pad]
    return resample_polyline(sm, ds)


KAPPA_MAX = 0.25
"""Largest curvature (1/m) of a reference path: a 4 m radius, tighter than any car drives here."""


def limit_curvature(xy, kappa_max=KAPPA_MAX, ds=DS, max_iter=60):
    """Smooth a polyline only where its curvature exceeds ``kappa_max``.

    Map centrelines kink where lanelets meet, and routes with few training tracks keep those
    kinks after refinement. Each pass blends the vertices within 4 m of an offending vertex
    towards a 1 m Gaussian smoothing of themselves, leaving the rest untouched.

    Examples
    --------
    >>> corner = resample_polyline([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    >>> k = lambda xy: np.abs(np.gradient(np.unwrap(np.arctan2(*np.gradient(xy, axis=0).T[::-1])))).max() / DS
    >>> bool(k(corner) > 1.0), bool(k(limit_curvature(corner)) <= KAPPA_MAX + 1e-9)
    (True, True)
    """
    xy = resample_polyline(xy, ds)
    reach = int(round(4.0 / ds))
    for _ in range(max_iter):
        g = np.gradient(xy, axis=0)
        kappa = np.abs(np.gradient(np.unwrap(np.arctan2(g[:, 1], g[:, 0])))) / ds
        bad = kappa > kappa_max
        if not bad.any():
            break
        w = np.convolve(bad.astype(float), np.ones(2 * reach + 1), mode="same") > 0
        w = _gaussian_filter1d(w.astype(float), reach / 2.0)
        w[[0, -1]] = 0.0  # keep the end points where the map puts them
        sm = _gaussian_filter1d(xy, 1.0 / ds, axis=0, mode="nearest")
        xy = resample_polyline((1 - w[:, None]) * xy + w[:, None] * sm, ds)
    return xy


ROUND_TRIP_TOL_M = 1e-6  # a foot point reads back to its point within this (the kernels' own: 1e-9 m)


@dataclass(frozen=True, eq=False)
class ReferencePath:
    """A smooth path with exact arc length, continuous heading and curvature.

    Parameters
    ----------
    xy : ndarray, shape (M, 2)
        Vertices, about :data:`DS` apart.
    name : str
        Route name, for example ``"30046->30012"``.
    lanelets : tuple of int
        Lanelet ids the route passes, in driving order.
    lanelet_s : ndarray, shape (len(lanelets),)
        Arc length at which each lanelet starts on this path.
    ring_lanelets : tuple of int
        The lanelets of the route that belong to the roundabout's ring.

    Attributes
    ----------
    s : ndarray, shape (M,)
        Cumulative arc length of the vertices, ``s[0] == 0``.
    heading : ndarray, shape (M,)
        Unwrapped heading at the vertices, radians.
    curvature : ndarray, shape (M,)
        Signed curvature, 1/m, positive to the left.

    Examples
    --------
    >>> t = np.linspace(0, np.pi, 200)
    >>> arc = ReferencePath.from_polyline(np.column_stack([10 * np.cos(t), 10 * np.sin(t)]), sigma_m=0)
    >>> round(arc.length, 1), round(float(np.median(arc.curvature)), 3)
    (31.4, 0.1)
    >>> s, d = arc.to_frenet(np.array([[0.0, 12.0]]))
    >>> round(float(s[0]), 2), round(float(d[0]), 2)
    (15.71, -2.0)
    """

    xy: np.ndarray
    name: str = ""
    lanelets: tuple = ()
    lanelet_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ring_lanelets: tuple = ()
    s: np.ndarray = field(init=False, repr=False)
    heading: np.ndarray = field(init=False, repr=False)
    curvature: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        xy = np.ascontiguousarray(self.xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.isfinite(xy).all():
            raise ValueError(f"reference path {self.name!r}: need (M>=2, 2) finite vertices, got {xy.shape}")
        seg = np.hypot(*np.diff(xy, axis=0).T)
        if np.any(seg <= 1e-9):
            raise ValueError(f"reference path {self.name!r}: repeated vertices")
        s = np.concatenate([[0.0], np.cumsum(seg)])
        # Heading from central differences of the smooth polyline; unwrapped so that linear
        # interpolation between vertices never wraps through -pi/pi.
        g = np.gradient(xy, s, axis=0)
        heading = np.unwrap(np.arctan2(g[:, 1], g[:, 0]))
        curvature = np.gradient(heading, s)
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "heading", heading)
        object.__setattr__(self, "curvature", curvature)
        object.__setattr__(self, "lanelet_s", np.asarray(self.lanelet_s, dtype=np.float64))
        for a in ("xy", "s", "heading", "curvature", "lanelet_s"):
            getattr(self, a).setflags(write=False)

    @classmethod
    def from_polyline(cls, xy, sigma_m=2.0, kappa_max=None, **kw):
        """Build a path from raw vertices, resampled at :data:`DS`, smoothed, and with its
        curvature limited to ``kappa_max`` when given (see :func:`limit_curvature`)."""
        xy = smooth_polyline(xy, sigma_m)
        return cls(xy if kappa_max is None else limit_curvature(xy, kappa_max), **kw)

    @property
    def length(self):
        """Total arc length in metres."""
        return float(self.s[-1])

    def to_frenet(self, xy):
        """Cartesian points (..., 2) -> arc length s (...) and signed lateral offset d (...).

        d is positive to the left of the driving direction. Points beyond an end are projected
        on the straight continuation of the path, so s may be < 0 or > length. Non-finite
        points give NaN.
        """
        from particlepred.geometry import _kernels

        xy = np.asarray(xy, dtype=np.float64)
        flat = np.ascontiguousarray(xy.reshape(-1, 2))
        s, d = _kernels.to_frenet(self.xy, self.s, self.heading, flat)
        return s.reshape(xy.shape[:-1]), d.reshape(xy.shape[:-1])

    def to_frenet_along(self, xy, start_xy, sd=None, start_s=None):
        """:meth:`to_frenet` of trajectories, kept continuous along the path.

        A point's nearest foot point can lie on another part of the path than the trajectory's
        last one, where the path comes back near itself (a route that enters a roundabout and
        goes round it) and a trajectory leaves it (a constant-acceleration extrapolation
        running straight off the ring). Its s then jumps by tens of metres between two steps,
        and anything read in the frame (a residual added to it, a speed) is wrong there. Here
        each point whose s moves from the previous one's by more than twice the distance
        between the two points, plus 1 m, is projected again on the part of the path within
        that reach of the previous s, where a foot point there reads back to the point. Every
        other point keeps :meth:`to_frenet`'s numbers, and so does a trajectory that jumps at
        its first point only (the start is then what is ambiguous: a route crossing itself
        where the vehicle stands).

        Parameters
        ----------
        xy : ndarray (..., T, 2)
            Trajectories, T points each.
        start_xy : ndarray (..., 2)
            The point each trajectory starts from (not in ``xy``), projected with
            :meth:`to_frenet`.
        sd : (ndarray, ndarray), optional
            :meth:`to_frenet` of ``xy`` where the caller has it already.
        start_s : ndarray (...), optional
            :meth:`to_frenet`'s s of ``start_xy`` where the caller has it already.

        Returns
        -------
        s, d : ndarray (..., T)

        Examples
        --------
        >>> t = np.linspace(0.0, 1.5 * np.pi, 400)  # three quarters of a circle of radius 10
        >>> loop = ReferencePath.from_polyline(np.column_stack([10 * np.cos(t), 10 * np.sin(t)]), sigma_m=0)
        >>> line = np.column_stack([np.full(8, 10.0), 0.5 - 2.5 * np.arange(1, 9)])  # straight off its start
        >>> s_near, _ = loop.to_frenet(line)
        >>> s_along, _ = loop.to_frenet_along(line, np.array([10.0, 0.5]))
        >>> bool(np.abs(np.diff(s_near)).max() > 20), bool(np.abs(np.diff(s_along)).max() < 3)
        (True, True)
        """
        xy = np.asarray(xy, dtype=np.float64)
        start = np.asarray(start_xy, dtype=np.float64)
        if sd is None:
            s, d = self.to_frenet(xy)
        else:  # copies: the mended points are written into them
            s, d = np.array(sd[0], dtype=np.float64), np.array(sd[1], dtype=np.float64)
        T = xy.shape[-2]
        pts, s, d = xy.reshape(-1, T, 2), s.reshape(-1, T), d.reshape(-1, T)
        start = start.reshape(-1, 2)
        s_start = self.to_frenet(start)[0] if start_s is None else np.asarray(start_s, dtype=np.float64).reshape(-1)
        # one pass over every step against the unmended previous point: a trajectory with no
        # jump and no missing point (nearly all) is done; the others are walked step by step
        prev_xy = np.concatenate([start[:, None], pts[:, :-1]], 1)
        prev_s = np.concatenate([s_start[:, None], s[:, :-1]], 1)
        reach = 2.0 * np.hypot(*(pts - prev_xy).transpose(2, 0, 1)) + 1.0
        jump = np.abs(s - prev_s) > reach
        whole = np.isfinite(s).all(1)
        # a jump at the first point only, the rest continuous from it: the start is what is
        # ambiguous (a route crossing itself where the vehicle stands), not the trajectory
        walk = (jump.any(1) | ~whole) & ~(jump[:, 0] & ~jump[:, 1:].any(1) & whole)
        for r in np.flatnonzero(walk):
            last_xy, last_s = start[r], s_start[r]
            for t in range(T):
                reach_t = 2.0 * float(np.hypot(*(pts[r, t] - last_xy))) + 1.0
                if abs(s[r, t] - last_s) > reach_t:  # NaN compares False: kept as NaN
                    near = self._foot_between(pts[r, t], last_s - reach_t, last_s + reach_t)
                    if near is not None:  # else no foot point there: the nearest one stands
                        s[r, t], d[r, t] = near
                if math.isfinite(s[r, t]):  # after a missing point, the next is judged from the last one seen
                    last_xy, last_s = pts[r, t], s[r, t]
        return s.reshape(xy.shape[:-1]), d.reshape(xy.shape[:-1])

    def _foot_between(self, pt, s_lo, s_hi):
        """(s, d) of one point's foot point on the vertices between arc lengths ``s_lo`` and
        ``s_hi``, or None where that stretch holds none (the kernel, seeing the stretch as a
        whole path, would extend its ends: kept only where the stretch ends the path too, so
        that the reading goes back to the point)."""
        from particlepred.geometry import _kernels

        lo = max(int(np.searchsorted(self.s, s_lo)) - 2, 0)
        hi = min(int(np.searchsorted(self.s, s_hi)) + 2, len(self.s))
        out_s, out_d = np.empty((1, 1)), np.empty((1, 1))
        _kernels._frenet_into(self.xy, self.s, self.heading, np.array([lo]), np.array([hi]),
                              np.ascontiguousarray(pt[None]), out_s, out_d)
        back, _ = self.to_cartesian(out_s[0], out_d[0])
        if not float(np.hypot(*(back[0] - pt))) <= ROUND_TRIP_TOL_M:
            return None
        return float(out_s[0, 0]), float(out_d[0, 0])

    def to_cartesian(self, s, d=None):
        """Frenet (s, d), any shape (...) -> Cartesian xy (..., 2) and path heading (...)."""
        from particlepred.geometry import _kernels

        s = np.asarray(s, dtype=np.float64)
        d = np.zeros_like(s) if d is None else np.broadcast_to(np.asarray(d, dtype=np.float64), s.shape)
        xy, h = _kernels.to_cartesian(
            self.xy, self.s, self.heading, np.ascontiguousarray(s.ravel()), np.ascontiguousarray(d.ravel())
        )
        return xy.reshape(s.shape + (2,)), h.reshape(s.shape)

    def heading_at(self, s):
        """Path heading at arc length s (linear between vertices, constant beyond the ends)."""
        return np.interp(s, self.s, self.heading)

    def curvature_at(self, s):
        """Path curvature at arc length s."""
        return np.interp(s, self.s, self.curvature)

    def lanelet_at(self, s):
        """Lanelet id (int64 array) the path runs through at arc length s."""
        idx = np.clip(np.searchsorted(self.lanelet_s, s, side="right") - 1, 0, len(self.lanelets) - 1)
        return np.asarray(self.lanelets, dtype=np.int64)[idx]

    def ring_span(self):
        """(s_in, s_out): where the path enters and leaves the ring; (nan, nan) if it never does."""
        ring = np.isin(np.asarray(self.lanelets), np.asarray(self.ring_lanelets, dtype=np.int64))
        if not ring.any():
            return float("nan"), float("nan")
        first = int(np.argmax(ring))
        last = len(ring) - 1 - int(np.argmax(ring[::-1]))
        end = self.lanelet_s[last + 1] if last + 1 < len(self.lanelet_s) else self.length
        return float(self.lanelet_s[first]), float(end)
