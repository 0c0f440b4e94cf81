"""Speed of the geometry layer: Frenet conversion, DTW route posterior, footprint overlap.

Run: ``python benchmarks/bench_geometry.py``. Prints medians of repeated runs, measured in one
process after a warm-up call (numba compiles on first use; that cost is printed separately).
"""

import time

import numpy as np

from particlepred.geometry.footprint import overlaps
from particlepred.geometry.route_posterior import route_posterior
from particlepred.geometry.routeset import RouteSet
from particlepred.io import read_tracks
from particlepred.resources import data_dir, routeset_path


def median_time(fn, repeat=30):
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return float(np.median(out))


def main():
    csv = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
    print(f"read_tracks, {csv.name} (17,907 rows): {1e3 * median_time(lambda: read_tracks(csv), 10):.1f} ms")
    rs = RouteSet.load(routeset_path("DR_USA_Roundabout_FT"))
    path = rs.paths[rs.index("30011->30010")]
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    path.to_frenet(path.xy[:2])
    print(f"first call (numba load/compile): {1e3 * (time.perf_counter() - t):.0f} ms")
    s = rng.uniform(0, path.length, (1000, 15))
    d = rng.uniform(-2, 2, (1000, 15))
    xy, _ = path.to_cartesian(s, d)
    tf = median_time(lambda: path.to_frenet(xy))
    tc = median_time(lambda: path.to_cartesian(s, d))
    print(f"Cartesian -> Frenet, 1000 x 15 points: {1e3 * tf:.2f} ms ({1e9 * tf / xy[..., 0].size:.0f} ns/point)")
    print(f"Frenet -> Cartesian, 1000 x 15 points: {1e3 * tc:.2f} ms")
    hist = path.to_cartesian(np.linspace(40, 48, 6))[0]
    route_posterior(rs, hist)
    tp = median_time(lambda: route_posterior(rs, hist))
    print(f"route posterior over {len(rs)} routes from a 1 s history: {1e3 * tp:.2f} ms")
    ego = xy[:1]
    psi = np.zeros((1000, 15))
    to = median_time(lambda: overlaps(ego, psi[:1], 4.6, 1.8, xy, psi, 4.6, 1.8))
    print(f"footprint overlap, 1 ego vs 1000 particles x 15 steps: {1e3 * to:.2f} ms")


if __name__ == "__main__":
    main()
