"""A least-squares prior on clean and on tracked histories, and how it holds when its inputs change.

Run: ``python benchmarks/linear_prior_sensitivity.py --data-dir ../shared/data/interaction``.

Fits, on the training recordings 000–027, the linear map of :mod:`particlepred.learning.linear_prior`
(a history's positions and velocities in the frame of its last velocity, no constant, to its 1 s
future) and scores it on the validation recordings 028–031 at the horizon (RMSE, m):

- **clean**, the recordings' smoothed tracks: the free map; as recorded, with N(0, 5 cm/s) on
  the velocities, with the velocities replaced by ``numpy.gradient`` of the positions; a map on
  the positions alone, as recorded and with N(0, 1 cm) on the positions; a map regularised as if
  the velocities carried 5 cm/s and the positions 1 cm of noise;
- **tracked** at 10 cm (``learning.augment``'s simulated tracker, fitted and scored behind it):
  the map against a KF-CA tuned on the same tracked windows, then both behind trackers of 0.5 and
  8 (m/s²)² white-noise acceleration instead of 2, and with N(0, 0.1 m/s) more on the velocities.

The numbers are docs/learning.md's ("a learned linear prior for tracked histories").
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np


def _parts(sc, role, rng, vnoise=0.0, pnoise=0.0, grad=False):
    """The linear prior's own design rows (:func:`~particlepred.learning.linear_prior.design`) of
    ``role``'s histories, perturbed as asked, split into positions and velocities, with the 1 s
    targets in the same frame."""
    from particlepred.learning.features import _rot
    from particlepred.learning.linear_prior import design
    from particlepred.scenes.dataset import SceneSet

    a, H = {k: np.array(v) for k, v in sc.arrays.items()}, sc.n_hist
    xy = a[f"{role}_xy"][:, :H]
    if pnoise:
        xy += rng.normal(0, pnoise, xy.shape)
    if grad:
        a[f"{role}_v"][:, :H] = np.gradient(xy, 0.2, axis=1)
    elif vnoise:
        a[f"{role}_v"][:, :H] += rng.normal(0, vnoise, xy.shape)
    X, h, now = design(SceneSet(a, sc.meta), role)
    Y = _rot(sc.arrays[f"{role}_xy"][:, H : H + 5] - now[:, None], h[:, None]).reshape(len(X), -1)
    n_pos = 2 * (H - 1)
    return X[:, :n_pos], X[:, n_pos:], Y, h, xy, a[f"{role}_v"][:, :H]


def _fit(rel, vel, Y, use_vel=True, sig_v=0.0, sig_p=0.0):
    X = np.concatenate([rel, vel], 1) if use_vel else rel
    reg = np.zeros(X.shape[1])  # Tikhonov = training on inputs with that much noise
    reg[: rel.shape[1]] = sig_p**2 * len(X)
    if use_vel:
        reg[rel.shape[1] :] = sig_v**2 * len(X)
    return np.linalg.solve(X.T @ X + np.diag(reg) + 1e-9 * np.eye(X.shape[1]), X.T @ Y)


def _rmse(W, rel, vel, h, xy, fut, use_vel=True):
    from particlepred.learning.features import _rot

    X = np.concatenate([rel, vel], 1) if use_vel else rel
    last = (X @ W).reshape(len(X), 5, 2)[:, -1]
    pred = _rot(last, -h) + xy[:, -1]
    return float(np.sqrt(np.mean(np.sum((pred - fut) ** 2, -1))))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", required=True)
    args = p.parse_args(argv)
    import particlepred.learning.augment as augment
    from particlepred.geometry.routeset import RouteSet
    from particlepred.kinematics import kf_ca, tune_kf
    from particlepred.resources import routeset_path
    from particlepred.scenes.build import build_scenes
    from particlepred.scenes.selection import Criteria

    scen = "DR_USA_Roundabout_FT"
    rs = RouteSet.load(routeset_path(scen))
    d = os.path.join(args.data_dir, "recorded_trackfiles", scen)
    get = lambda r: build_scenes([os.path.join(d, f"vehicle_tracks_{f:03d}.csv") for f in r], rs, Criteria(n_future=5))
    tr, va = get(range(0, 28)), get(range(28, 32))
    H = tr.n_hist
    for role in ("pred", "ego"):
        fut = va.arrays[f"{role}_xy"][:, H + 4]
        rel, vel, Y, *_ = _parts(tr, role, np.random.default_rng(0))
        cases = {}
        for name, kw, fit in (("positions and velocities", {}, dict()),
                              ("positions only", {}, dict(use_vel=False)),
                              ("regularised (5 cm/s, 1 cm)", {}, dict(sig_v=0.05, sig_p=0.01))):
            W = _fit(rel, vel, Y, **fit)
            uv = fit.get("use_vel", True)
            row = {}
            for cond, ckw in (("as recorded", {}), ("velocities + N(0, 5 cm/s)", dict(vnoise=0.05)),
                              ("gradient velocities", dict(grad=True)), ("positions + N(0, 1 cm)", dict(pnoise=0.01))):
                r2, v2, _, h, xy, _ = _parts(va, role, np.random.default_rng(1), **ckw)
                row[cond] = round(_rmse(W, r2, v2, h, xy, fut, uv), 3)
            cases[name] = row
        print(f"{role}, clean, RMSE at 1 s (m):", cases)
        augment.ACCEL_VAR = 2.0
        trt = augment.tracked_histories(tr, 0.1, np.random.default_rng(1), exact=True)
        rel, vel, Y, R0, xy0, v0 = _parts(trt, role, np.random.default_rng(0))
        W = _fit(rel, vel, Y)
        kf, _ = tune_kf(xy0, v0[:, 0], trt.arrays[f"{role}_xy"][:, H : H + 5], grid_r=(0.05, 0.1, 0.2, 0.3, 0.5))
        row = {}
        for av, vn in ((2.0, 0.0), (0.5, 0.0), (8.0, 0.0), (2.0, 0.1)):
            augment.ACCEL_VAR = av
            vat = augment.tracked_histories(va, 0.1, np.random.default_rng(0), exact=True)
            r2, v2, _, h, xy, vv = _parts(vat, role, np.random.default_rng(5), vnoise=vn)
            k = kf_ca(xy, vv[:, 0], 5, kf)[:, -1]
            row[f"tracker accel var {av:g}, +{vn:g} m/s"] = (round(_rmse(W, r2, v2, h, xy, fut), 3),
                                                              round(float(np.sqrt(np.mean(np.sum((k - fut) ** 2, -1)))), 3))
        augment.ACCEL_VAR = 2.0
        print(f"{role}, 10 cm tracker, (map, KF-CA q {kf.q:g} r {kf.r:g}) RMSE at 1 s (m):", row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
