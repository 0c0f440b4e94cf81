"""Routes through a roundabout from the Lanelet2 routing graph.

A route is a shortest lanelet sequence from a source lanelet (no predecessor: where vehicles
enter the mapped area) to a sink lanelet (no successor: where they leave it), without lane
changes. The ring is the largest strongly connected component of the routing graph: on a
roundabout it is the only cycle, so this finds it on any map without hand-made labels.

The first path of each route is its lanelet centrelines joined and smoothed; that is only a
starting point (tracks sit a median 0.7 m from it on FT), see
:mod:`particlepred.geometry.refine`.
"""

from __future__ import annotations

import numpy as np

from particlepred.errors import MapError
from particlepred.geometry.refpath import KAPPA_MAX, ReferencePath
from particlepred.geometry.routeset import RouteSet


def _graph_arrays(lanelet_map, graph):
    lls = sorted(lanelet_map.laneletLayer, key=lambda ll: ll.id)
    index = {ll.id: i for i, ll in enumerate(lls)}
    edges = [(index[a.id], index[b.id]) for a in lls for b in graph.following(a)]
    return lls, index, edges


def ring_lanelets(lanelet_map, graph):
    """Ids of the lanelets on the ring: the largest strongly connected component (size > 1)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    lls, _, edges = _graph_arrays(lanelet_map, graph)
    if not edges:
        return ()
    r, c = np.array(edges).T
    adj = coo_matrix((np.ones(len(r)), (r, c)), shape=(len(lls), len(lls)))
    _, labels = connected_components(adj, directed=True, connection="strong")
    counts = np.bincount(labels)
    # A two-lane ring (LN) has one component per lane when lane changes are not edges.
    big = np.flatnonzero(counts >= max(3, counts.max() // 2))
    return tuple(sorted(lls[i].id for i in np.flatnonzero(np.isin(labels, big))))


def _centreline(lanelet_seq):
    pts = []
    for ll in lanelet_seq:
        c = np.array([[p.x, p.y] for p in ll.centerline])
        if pts and np.hypot(*(c[0] - pts[-1][-1])) < 1e-6:
            c = c[1:]
        pts.append(c)
    return np.vstack(pts)


def routes_from_map(lanelet_map, graph, scenario, sigma_m=2.0):
    """One centreline reference path per reachable (source, sink) pair.

    Parameters
    ----------
    lanelet_map : lanelet2.core.LaneletMap
    graph : lanelet2.routing.RoutingGraph
    scenario : str
    sigma_m : float
        Gaussian smoothing of the joined centrelines along arc length, metres.

    Returns
    -------
    RouteSet
        Uniform prior and unit temperature; fit both with
        :func:`particlepred.geometry.refine.refine_routes`.
    """
    ring = ring_lanelets(lanelet_map, graph)
    lls = sorted(lanelet_map.laneletLayer, key=lambda ll: ll.id)
    sources = [ll for ll in lls if len(graph.previous(ll)) == 0]
    sinks = [ll for ll in lls if len(graph.following(ll)) == 0]
    paths = []
    for a in sources:
        for b in sinks:
            seq = graph.shortestPath(a, b, 0, False)
            if seq is None:
                continue
            seq = list(seq)
            path = ReferencePath.from_polyline(
                _centreline(seq), sigma_m=sigma_m, kappa_max=KAPPA_MAX, name=f"{a.id}->{b.id}"
            )
            paths.append(with_lanelets(path, seq, ring))
    if not paths:
        raise MapError(f"{scenario}: the routing graph has no route from an entry to an exit")
    return RouteSet(scenario, tuple(paths), meta={"built_from": "lanelet2 routing graph centrelines"})


def with_lanelets(path, lanelet_seq, ring):
    """Attach the lanelet sequence to ``path``: where each lanelet starts in arc length."""
    starts = np.array([[ll.centerline[0].x, ll.centerline[0].y] for ll in lanelet_seq])
    s, _ = path.to_frenet(starts)
    s = np.maximum.accumulate(np.clip(s, 0.0, path.length))
    s[0] = 0.0
    return ReferencePath(
        path.xy,
        name=path.name,
        lanelets=tuple(ll.id for ll in lanelet_seq),
        lanelet_s=s,
        ring_lanelets=tuple(i for i in ring if i in {ll.id for ll in lanelet_seq}),
    )
