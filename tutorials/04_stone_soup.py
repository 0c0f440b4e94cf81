# %% [markdown]
# # 04 — particlepred behind a Stone Soup tracker
#
# A Stone Soup constant-velocity Kalman tracker runs on an embedded held-out recording at 10 Hz,
# its timestamps jittered by ±10 ms and 10 cm of noise on every position; each tick its tracks
# become `Observation`s (`particlepred.adapters.stonesoup`), the prediction filter assimilates
# them with `update(z)`, and `predict(plan)` gives the particle set for the next second, the
# ego's recorded next second as its plan. Needs the `stonesoup` extra
# (`pip install -e ".[stonesoup]"`). Shipped data and models only; seeded throughout.

# %%
import csv
import datetime
import pickle

import numpy as np
from stonesoup.models.measurement.linear import LinearGaussian
from stonesoup.models.transition.linear import CombinedLinearGaussianTransitionModel, ConstantVelocity
from stonesoup.predictor.kalman import KalmanPredictor
from stonesoup.types.detection import Detection
from stonesoup.types.hypothesis import SingleHypothesis
from stonesoup.types.state import GaussianState
from stonesoup.types.track import Track
from stonesoup.updater.kalman import KalmanUpdater

import particlepred as pp
from particlepred.adapters.stonesoup import observations, particle_states, to_seconds
from particlepred.resources import data_dir

csv_path = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
EGO, PRED = 60, 63  # the demo's pair
NOISE, JITTER_S = 0.1, 0.010
rng = np.random.default_rng(0)

rows = {}
with open(csv_path, newline="") as fh:
    for r in csv.DictReader(fh):
        rows.setdefault(int(r["track_id"]), []).append(r)
table = {tid: {k: np.array([float(r[k]) for r in rs]) for k in ("timestamp_ms", "x", "y", "vx", "vy")}
         for tid, rs in rows.items()}
size = {tid: (float(rs[0]["length"]), float(rs[0]["width"])) for tid, rs in rows.items()}


def truth(tid, t):
    """The recorded position of ``tid`` at ``t`` seconds (interpolated)."""
    a = table[tid]
    return np.array([np.interp(1000 * t, a["timestamp_ms"], a["x"]), np.interp(1000 * t, a["timestamp_ms"], a["y"])])


# %% [markdown]
# ## The Stone Soup tracker
# One `Track` per vehicle; each tick a `Detection` per vehicle present, predicted to and updated
# at its own jittered timestamp. Length and width go into the track's metadata, as Stone Soup
# carries them over from detections.

# %%
transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(2.0), ConstantVelocity(2.0)])
measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=np.eye(2) * NOISE**2)
predictor, updater = KalmanPredictor(transition), KalmanUpdater(measurement)
EPOCH = datetime.datetime(1970, 1, 1)  # Stone Soup timestamps are datetimes; the adapter counts seconds from here
t_start = max(table[EGO]["timestamp_ms"][0], table[PRED]["timestamp_ms"][0]) - 2000
t_end = min(table[EGO]["timestamp_ms"][-1], table[PRED]["timestamp_ms"][-1]) - 1000  # the plan needs 1 s more
tracks = {}


def tick(t_ms):
    """Detections of every vehicle seen at ``t_ms``, assimilated by its track."""
    for tid, a in table.items():
        if not (a["timestamp_ms"][0] <= t_ms <= a["timestamp_ms"][-1]):
            continue
        t = t_ms / 1000.0 + rng.uniform(-JITTER_S, JITTER_S)
        z = truth(tid, t) + rng.normal(0.0, NOISE, 2)
        stamp = EPOCH + datetime.timedelta(seconds=t)
        det = Detection(z.reshape(2, 1), timestamp=stamp, measurement_model=measurement)
        if tid not in tracks:
            v = (np.interp(t_ms, a["timestamp_ms"], a["vx"]), np.interp(t_ms, a["timestamp_ms"], a["vy"]))
            tracks[tid] = Track([GaussianState([[z[0]], [v[0]], [z[1]], [v[1]]], np.diag([NOISE**2, 1.0, NOISE**2, 1.0]),
                                               timestamp=stamp)], id=tid)
            tracks[tid].metadata.update(length=size[tid][0], width=size[tid][1])
            continue
        prior = predictor.predict(tracks[tid].state, timestamp=stamp)
        tracks[tid].append(updater.update(SingleHypothesis(prior, det)))


# %% [markdown]
# ## The filter on the tracker's output
# `update(z)` then `predict(plan)` at every tick. The filter steps (and updates ρ) once per
# 0.2 s; between steps `predict` forecasts from the newest tick. Halfway through, the filter is
# pickled, and the copy must continue bit-identically.

# %%
f = pp.PredictionFilter.from_pretrained(horizon=1.0, n_particles=500, seed=0).track(EGO, PRED)
ticks, preds, errors, copy_checks = 0, 0, [], 0
t_first = None
checkpoint = None
for t_ms in range(int(t_start), int(t_end), 100):
    tick(t_ms)
    z = observations({tid: tr for tid, tr in tracks.items() if abs(to_seconds(tr.timestamp) - t_ms / 1000.0) < 0.05})
    f.update(z)
    t_now = min(f.buffer.last_time(EGO) or -1, f.buffer.last_time(PRED) or -1)
    plan = np.array([truth(EGO, t_now + 0.2 * k) for k in range(1, 6)])  # the ego's recorded next second
    p = f.predict(plan) if f.last is not None else None
    if checkpoint is not None:  # the pickled copy, fed the same, must give the same set
        checkpoint.update(z)
        q = checkpoint.predict(plan) if checkpoint.last is not None else None
        assert (p is None) == (q is None) and (p is None or np.array_equal(p.pred_xy, q.pred_xy))
        copy_checks += 1
    if t_first is None and f.buffer.last_time(PRED) is not None:
        t_first = t_ms
    if t_first is not None and t_ms >= t_first + 1200:
        ticks += 1
        if p is not None:
            preds += 1
            assert np.isfinite(p.pred_xy).all()
            errors.append(np.hypot(*(p.pred_xy.mean(0)[-1] - truth(PRED, p.t + 1.0))))
    if preds == 20 and checkpoint is None:
        checkpoint = pickle.loads(pickle.dumps(f))

rmse = float(np.sqrt(np.mean(np.square(errors))))
print(f"{ticks} ticks after the first 1.2 s, a prediction on {preds} ({preds / ticks:.0%}); "
      f"set mean at 1 s: RMSE {rmse:.2f} m against the recorded truth; {copy_checks} ticks checked on the pickled copy; "
      f"rho {f.last.rho_mean:.3f}")
assert preds >= 0.9 * ticks and rmse < 0.8 and copy_checks > 10

# %% [markdown]
# The set back in Stone Soup's types: one `ParticleState` per future step.

# %%
states = particle_states(p, EPOCH + datetime.timedelta(seconds=p.t))
print(f"{len(states)} ParticleStates, the last at {states[-1].timestamp}, mean {np.asarray(states[-1].mean).ravel()}")
