"""Fit the route set of a scenario: map routes, refinement from tracks, DTW temperature.

This is the only step that needs training recordings; its output (:class:`RouteSet`, one
``.npz``) is all that inference needs.
"""

from __future__ import annotations

import os

import numpy as np

from particlepred.geometry.refine import refine_routes, route_sets
from particlepred.geometry.route_posterior import fit_tau
from particlepred.geometry.routes import routes_from_map


def _histories(tracks, member, n_hist, every):
    hists, truth = [], []
    for xy, m in zip(tracks, member):
        if not m.any():
            continue
        for end in range(n_hist, len(xy) + 1, every):
            hists.append(xy[end - n_hist : end])
            truth.append(m)
    return hists, np.array(truth, dtype=bool).reshape(len(truth), member.shape[1])


EXTRAPOLATE_STEPS = 12
"""2.4 s at 5 Hz; chosen on FT 028-031 among 0, 5, 8, 12, 16, 20 steps (route top-1 of pred)."""


def fit_routeset(map_path, files, scenario, n_hist=6, every=5, extrapolate_steps=EXTRAPOLATE_STEPS):
    """Routes of ``map_path`` refined on ``files``, with prior and temperature fitted there.

    Parameters
    ----------
    map_path : str
        Lanelet2 map.
    files : list of str
        Training recordings (never the test recordings).
    scenario : str
    n_hist : int
        History length of the route posterior (6 points = 1 s at 5 Hz).
    every : int
        Stride between training histories along each track, in 5 Hz steps.
    extrapolate_steps : int
        Kinematic extrapolation of each history before DTW, see
        :func:`particlepred.geometry.route_posterior.query`.

    Returns
    -------
    RouteSet
    """
    from particlepred.io import load_map, read_tracks, routing_graph

    lanelet_map = load_map(map_path)
    routeset = routes_from_map(lanelet_map, routing_graph(lanelet_map), scenario)
    tracks = []
    for f in files:
        rec = read_tracks(f).resample(2)
        tracks += [tr.xy for tr in rec.tracks.values() if tr.n >= 2]
    routeset = refine_routes(routeset, tracks).with_(extrapolate_steps=int(extrapolate_steps))
    member, _ = route_sets(routeset, tracks)
    hists, truth = _histories(tracks, member, n_hist, every)
    tau, info = fit_tau(routeset, hists, truth)
    meta = dict(
        routeset.meta,
        map=os.path.basename(map_path),
        training_files=[os.path.splitext(os.path.basename(f))[0] for f in files],
        tau_fit=dict(info, n_histories=len(hists)),
    )
    return routeset.with_(tau=tau, meta=meta)
