# %% [markdown]
# # 01 — Reference paths, Frenet frames and interactive scenes
#
# This tutorial uses only what ships with particlepred: the FT map and two held-out FT
# recordings in `data/`, and the FT route set in `models/refpaths/`. It walks through the
# paper's steps (i)-(iv) for one real vehicle pair.

# %%
import os
import tempfile

import numpy as np

from particlepred.geometry.pairframe import PairFrame
from particlepred.geometry.route_posterior import route_posterior
from particlepred.geometry.routeset import RouteSet
from particlepred.io import load_map, read_tracks
from particlepred.resources import data_dir, routeset_path
from particlepred.scenes.build import build_scenes
from particlepred.viz import plot_roundabout_scene, save_figure

SCENARIO = "DR_USA_Roundabout_FT"
routes = RouteSet.load(routeset_path(SCENARIO))
print(f"{len(routes)} routes, DTW temperature {routes.tau:.3f} m, fitted on {len(routes.meta['training_files'])} recordings")

# %% [markdown]
# ## A recording at 5 Hz
# The CSVs are 10 Hz; `resample(2)` keeps even frames, so every track shares one time grid.

# %%
csv = data_dir() / "recorded_trackfiles" / SCENARIO / "vehicle_tracks_033.csv"
rec = read_tracks(csv).resample(2)
# the longest track that drives one of the routes (parked cars drive none)
on_a_route = [t for t in rec.tracks.values() if routes.consistent(t.xy[None])[0].any()]
track = max(on_a_route, key=lambda t: t.n)
print(f"{rec.name}: {len(rec.tracks)} tracks, dt = {rec.dt} s; track {track.track_id} has {track.n} points")

# %% [markdown]
# ## Step (i): which route is it on? DTW over the last 1 s
# Routes that only diverge ahead of the vehicle look the same from its history; the prior
# (route frequencies in training) decides between them.

# %%
mid = track.n // 2
hist = track.xy[mid - 5 : mid + 1]
probs, on_route = route_posterior(routes, hist)
for r in np.argsort(probs)[::-1][:3]:
    print(f"  {routes.names[r]:>14}: {probs[r]:.3f}")

# %% [markdown]
# ## Steps (ii)-(iv): Frenet coordinates and back
# The round trip is exact (to ~1e-12 m) for points closer to the path than its radius of
# curvature.

# %%
best = routes.paths[int(np.argmax(probs))]
s, d = best.to_frenet(track.xy)
back, _ = best.to_cartesian(s, d)
print(f"max round-trip error {np.hypot(*(back - track.xy).T).max():.1e} m; |d| median {np.median(np.abs(d)):.2f} m")

# %% [markdown]
# ## Interactive pairs
# The ego is about to enter the ring, the pred is on it, their paths meet at the cross point
# (s = 0 for both) and they reach it within 3 s of each other.

# %%
scenes = build_scenes([str(csv)], routes)
print(f"{scenes.n_pairs()} pairs, {scenes.n_windows} windows of 1 s history + 1 s future")
w = int(np.argmin(np.abs(scenes.t_ego - scenes.t_pred)))
frame = PairFrame.from_paths(routes.paths[scenes.ego_route[w]], routes.paths[scenes.pred_route[w]])
print(f"window {w}: ego {scenes.ego_id[w]} at s = {scenes.ego_sd[w, 5, 0]:.1f} m, "
      f"pred {scenes.pred_id[w]} at s = {scenes.pred_sd[w, 5, 0]:.1f} m from the cross point")
assert np.allclose(frame.cross_xy, scenes.cross_xy[w])

# %%
out = os.path.join(tempfile.mkdtemp(), "scene.png")
save_figure(plot_roundabout_scene(load_map(data_dir() / "maps" / f"{SCENARIO}.osm"), routes, scenes, w), out)
print("figure written to", out)
