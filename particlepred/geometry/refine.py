"""Refine centreline reference paths from the tracks that drove each route.

Lanelet centrelines are poor reference paths (on FT, tracks sit a median 0.70 m and a p95 of
4.7 m from their own route's centreline). Starting from the routing-graph paths, each
iteration

1. assigns every training track to its route set: the routes that contain the whole track
   (all points within ``max_d`` laterally, inside the path's ends, moving forwards), keeping
   those whose mean ``|d|`` is within ``tie_m`` of the best. A track cut by the file boundary
   keeps every route that agrees with the part it shows;
2. for each route, takes the lateral offsets d(s) of its tracks and their Gaussian-kernel
   mean along s, shrunk towards 0 where few points fall (``n0`` pseudo-points at d = 0);
3. moves the path by that offset along its normals and re-smooths it.

The first pass uses a loose ``max_d`` (the centrelines can be 7 m off); later passes tighten
it. The route prior is the share of training tracks on each route (ties split evenly, plus a
half-count so that unseen routes keep a small probability).
"""

from __future__ import annotations

import numpy as np

from particlepred.geometry.refpath import KAPPA_MAX, ReferencePath, _gaussian_filter1d  # scipy.ndimage on first use
from particlepred.geometry.routeset import END_MARGIN_M, CONSISTENT_D_M, RouteSet  # noqa: F401 (doctests)

SCHEDULE = (7.5, 4.5, CONSISTENT_D_M, CONSISTENT_D_M)
"""``max_d`` of each refinement pass, metres."""

TIE_M = 0.3


def route_sets(routeset, tracks, max_d=CONSISTENT_D_M, tie_m=TIE_M, margin=END_MARGIN_M):
    """Route set of each trajectory, and its mean ``|d|`` on every route.

    Parameters
    ----------
    routeset : RouteSet
    tracks : list of ndarray, each (T_k, 2)

    Returns
    -------
    member : ndarray of bool, shape (K, R)
        True for the routes a trajectory drove (possibly several, or none).
    mean_d : ndarray, shape (K, R)
        Mean ``|d|`` of each trajectory on each route (inf where inconsistent).

    Examples
    --------
    >>> a = ReferencePath(np.column_stack([np.linspace(0, 50, 101), np.zeros(101)]), name="a")
    >>> b = ReferencePath(np.column_stack([np.linspace(0, 50, 101), np.full(101, 3.5)]), name="b")
    >>> member, _ = route_sets(RouteSet("toy", (a, b)), [np.array([[1.0, 0.2], [9.0, 0.3]])])
    >>> member
    array([[ True, False]])
    """
    if not tracks:
        return np.zeros((0, len(routeset)), bool), np.zeros((0, len(routeset)))
    lengths = np.array([len(t) for t in tracks])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    pts = np.vstack(tracks)
    K, R = len(tracks), len(routeset)
    max_abs = np.empty((K, R))
    mean_d = np.empty((K, R))
    ok_s = np.empty((K, R), bool)
    for r, path in enumerate(routeset.paths):
        s, d = path.to_frenet(pts)
        ad = np.abs(d)
        max_abs[:, r] = np.maximum.reduceat(ad, starts)
        mean_d[:, r] = np.add.reduceat(ad, starts) / lengths
        inside = (s >= -margin) & (s <= path.length + margin)
        ok_s[:, r] = np.minimum.reduceat(inside, starts).astype(bool)
        forward = s[starts + lengths - 1] - s[starts] >= -1.0
        ok_s[:, r] &= forward
    consistent = (max_abs <= max_d) & ok_s
    mean_d = np.where(consistent, mean_d, np.inf)
    best = mean_d.min(axis=1, keepdims=True)
    member = consistent & (mean_d <= best + tie_m)
    return member, mean_d


def offset_profile(s, d, length, weights=None, n0=2.0, bin_m=1.0, sigma_m=3.0):
    """Mean lateral offset of the tracks along a path: Gaussian kernel regression on a 1 m grid.

    Sums and counts per bin are smoothed with the same kernel before dividing, so the profile
    is smooth however unevenly the tracks cover the path, and ``n0`` pseudo-points per bin at
    d = 0 shrink it towards the current path where data are sparse. Returns ``(grid_s, offset)``.
    """
    edges = np.arange(0.0, length + bin_m, bin_m)
    grid = np.clip(0.5 * (edges[:-1] + edges[1:]), 0.0, length)
    idx = np.clip(np.digitize(s, edges) - 1, 0, len(grid) - 1)
    w = np.ones(len(d)) if weights is None else np.asarray(weights, dtype=np.float64)
    total = np.bincount(idx, weights=w * d, minlength=len(grid)).astype(float)
    count = np.bincount(idx, weights=w, minlength=len(grid)).astype(float)
    k = sigma_m / bin_m
    total = _gaussian_filter1d(total, k, mode="constant")
    count = _gaussian_filter1d(count, k, mode="constant")
    off = total / (count + n0)
    grid = np.concatenate([[0.0], grid, [length]])
    off = np.concatenate([[off[0]], off, [off[-1]]])
    return grid, off


def _move(path, grid, off):
    xy, _ = path.to_cartesian(grid, off)
    new = ReferencePath.from_polyline(xy, sigma_m=1.0, kappa_max=KAPPA_MAX, name=path.name)
    # Lanelet boundaries move with the path: carry them over by projection.
    starts, _ = path.to_cartesian(path.lanelet_s)
    s, _ = new.to_frenet(starts)
    s = np.maximum.accumulate(np.clip(s, 0.0, new.length))
    if len(s):
        s[0] = 0.0
    return ReferencePath(
        new.xy, name=path.name, lanelets=path.lanelets, lanelet_s=s, ring_lanelets=path.ring_lanelets
    )


def refine_routes(routeset, tracks, schedule=SCHEDULE, stride=2):
    """Refine every path of ``routeset`` from training trajectories.

    Parameters
    ----------
    routeset : RouteSet
        Usually :func:`particlepred.geometry.routes.routes_from_map`.
    tracks : list of ndarray, each (T_k, 2)
        Training trajectories (5 Hz); only every ``stride``-th point is used.
    schedule : sequence of float
        ``max_d`` of each pass.

    Returns
    -------
    RouteSet
        Refined paths and the fitted route prior; ``meta`` records the pass statistics.
    """
    tracks = [np.asarray(t, dtype=np.float64)[::stride] for t in tracks if len(t) >= 2 * stride]
    history = []
    for max_d in schedule:
        member, _ = route_sets(routeset, tracks, max_d=max_d)
        pts = np.vstack(tracks)
        which = np.repeat(np.arange(len(tracks)), [len(t) for t in tracks])
        # A track cut by the file boundary fits every route it could have come from; its
        # weight is split among them so that it does not drag a route's own entry or exit.
        share = 1.0 / np.maximum(member.sum(axis=1), 1)
        paths = []
        for r, path in enumerate(routeset.paths):
            sel = member[which, r]
            s, d = path.to_frenet(pts[sel])
            inside = (s >= 0) & (s <= path.length)
            w = share[which[sel]][inside]
            paths.append(_move(path, *offset_profile(s[inside], d[inside], path.length, w)))
        routeset = routeset.with_(paths=tuple(paths))
        history.append({"max_d": max_d, "tracks_assigned": int(member.any(axis=1).sum())})
    member, _ = route_sets(routeset, tracks)
    counts = (member / np.maximum(member.sum(axis=1, keepdims=True), 1)).sum(axis=0)
    meta = dict(routeset.meta, refined={"passes": history, "n_tracks": len(tracks)})
    meta["route_track_counts"] = {n: float(c) for n, c in zip(routeset.names, counts)}
    return routeset.with_(prior=counts + 0.5, meta=meta)
