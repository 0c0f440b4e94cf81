# %% [markdown]
# # 03 — Streaming from a tracker, and the paper's corner cases
#
# The filter where a filterpy filter stands: each vehicle of an embedded held-out recording is
# tracked by a filterpy constant-acceleration `KalmanFilter`, its state turned into an
# `Observation`, and the prediction filter takes every time step's observations through
# `update(z)`. A `Recorder` keeps what we ask for. Then the corner cases of the paper on the same
# recording. Shipped data and models only; seeded throughout.

# %%
import csv

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from particlepred.adapters import from_filterpy_ca
from particlepred.experiments.run import corner_cases
from particlepred.geometry.routeset import RouteSet
from particlepred.learning.predictor import CVAEPredictor
from particlepred.planning.irl import CostModel
from particlepred.resources import data_dir, models_dir, routeset_path
from particlepred.scenes.build import build_scenes
from particlepred.smc.filter import PredictionFilter
from particlepred.smc.recorder import Recorder

csv_path = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
routes = RouteSet.load(routeset_path("DR_USA_Roundabout_FT"))
cvae = CVAEPredictor.load(models_dir() / "cvae-ft-1s")
cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
EGO, PRED = 60, 63  # the demo's pair: the ego waits at the entry while the pred passes

# %% [markdown]
# ## A tracker per vehicle
# The recording at 5 Hz (every 200 ms), each vehicle tracked by its own filterpy KF on positions
# with `noise` metres of Gaussian noise added.

# %%
rows = {}
with open(csv_path, newline="") as fh:
    for row in csv.DictReader(fh):
        t_ms = int(row["timestamp_ms"])
        if t_ms % 200 == 0:
            rows.setdefault(t_ms, []).append(row)


def new_tracker(x, y, vx, vy, noise, dt=0.2):
    kf = KalmanFilter(dim_x=6, dim_z=2)
    f1 = np.array([[1, dt, 0.5 * dt * dt], [0, 1, dt], [0, 0, 1]])
    kf.F = np.kron(np.eye(2), f1)
    kf.H = np.zeros((2, 6))
    kf.H[0, 0] = kf.H[1, 3] = 1.0
    kf.R *= max(noise, 0.01) ** 2
    kf.Q = np.kron(np.eye(2), Q_discrete_white_noise(3, dt=dt, var=2.0))
    kf.x = np.array([x, vx, 0.0, y, vy, 0.0])
    kf.P = np.diag([max(noise, 0.01) ** 2, 1.0, 4.0] * 2)
    return kf


def observe(t_ms, trackers, noise, rng):
    """This time step's tracker outputs as Observations (position covariance from kf.P)."""
    z = []
    for row in rows.get(t_ms, []):
        tid = int(row["track_id"])
        xy = np.array([float(row["x"]), float(row["y"])]) + rng.normal(0.0, noise, 2)
        if tid not in trackers:
            trackers[tid] = new_tracker(*xy, float(row["vx"]), float(row["vy"]), noise)
        else:
            trackers[tid].predict()
            trackers[tid].update(xy)
        # the heading from the tracker's velocity, the recorded one while nearly standing
        moving = np.hypot(*trackers[tid].x[[1, 4]].ravel()) > 0.5
        z.append(from_filterpy_ca(trackers[tid], t_ms / 1000.0, tid, float(row["length"]), float(row["width"]),
                                  heading=None if moving else float(row["psi_rad"])))
    return z


def truth(t_ms, tid):
    return next(np.array([float(r["x"]), float(r["y"])]) for r in rows[t_ms] if int(r["track_id"]) == tid)


# %% [markdown]
# ## The prediction filter on the stream
# No ego plan here, so the ego's own predicted marginal stands in for it (the filter's
# documented behaviour); `update` returns None until both vehicles have 1 s of history. We
# score the filter's mean prediction 0.2 s ahead against the recorded (noise-free) position.

# %%
pair_times = sorted(t for t, rs in rows.items() if {EGO, PRED} <= {int(r["track_id"]) for r in rs})


def stream(model, noise, seed=0):
    f = PredictionFilter(model, cost, routes, n_particles=500, seed=seed).track(EGO, PRED)
    rec = Recorder(["rho_mean", "rho_ci90", "p_rational_now", "n_s", "n_opt", "ess", "collision_rate", "mean_prediction"])
    trackers, rng, err = {}, np.random.default_rng(seed), []
    for t_ms in range(pair_times[0] - 2000, pair_times[-1] - 200, 200):  # tracks start before the pair exists
        res = f.update(observe(t_ms, trackers, noise, rng))
        if res is not None:
            rec.record(t_ms / 1000.0, res)
            err.append(np.hypot(*(res.pred_xy.mean(0)[0] - truth(t_ms + 200, PRED))))
    return rec, np.array(err), f


clean = CVAEPredictor.load(models_dir() / "cvae-ft-1s-clean")  # trained on the smoothed tracks only
errors = {}
for name, model, noise in (("cvae-ft-1s", cvae, 0.0), ("cvae-ft-1s", cvae, 0.1), ("cvae-ft-1s-clean", clean, 0.1)):
    rec, err, f = stream(model, noise)
    errors[name, noise] = np.median(err)
    table = rec.to_pandas()
    assert len(table) > 5 and np.isfinite(rec.to_numpy()["mean_prediction"]).all()
    print(f"{name}, position noise {noise:.2f} m: {len(table)} steps, 0.2 s error of the mean: median "
          f"{np.median(err):.3f} m; rho {table.rho_mean.iloc[0]:.2f} -> {table.rho_mean.iloc[-1]:.2f}, "
          f"P(rational now) mean {table.p_rational_now.mean():.2f}")
print(table[["t", "rho_mean", "n_s", "n_opt", "ess"]].head(6).round(3).to_string(index=False))
assert errors["cvae-ft-1s", 0.0] < 0.05 and errors["cvae-ft-1s", 0.1] < errors["cvae-ft-1s-clean", 0.1]

# %% [markdown]
# On the recording's own (smoothed) positions the learned samples explain each new position
# to millimetres and the mode stays learned. The default `cvae-ft-1s` is noise-aware: each
# `Observation`'s covariance (here the tracker's `P`) tells it how much to trust the history, it
# picks the prior KF tuned for that uncertainty and sees the uncertainty as an input
# (`NoisePrior` in `particlepred/learning/features.py`), so with 10 cm of tracker noise its miss is
# about the tracker's own error. `cvae-ft-1s-clean`, trained on the smoothed tracks alone, trusts
# every tracked position, extrapolates the jitter and misses by decimetres; its mode turns
# rational because the learned samples explain the noisy positions worse.

# %% [markdown]
# ## The corner cases (paper Sec. IV-B-3)
# The pred keeps its real history, the ego its real start; the ego drives at 4, 6, 7 and 8 m/s.
# The scene is the top candidate of a geometry-only rule (see `corner_candidates`).

# %%
scenes = build_scenes([str(csv_path)], routes)
cc = corner_cases(scenes, routes, cvae, cost, n_particles=300, all_candidates=False)
print(f"scene: {cc['scene']['file']}, ego {cc['scene']['ego_id']}, pred {cc['scene']['pred_id']}")
for case in cc["cases"]:
    print(f"  ego {case['ego_speed']:g} m/s: feasible {case['feasible']}, CVAE {case['collision_rate_cvae']:.2f}, "
          f"filter (r = 1) {case['collision_rate_filter']:.2f}")
