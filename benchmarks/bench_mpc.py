"""MPC speed: the full SCP optimum and one convex subproblem, for both backends, same problems.

Run: ``python benchmarks/bench_mpc.py``. Medians over the windows of the embedded recording
vehicle_tracks_033 (every 2nd), shipped cost ``models/irl-ft/cost.json``; also the largest cost
difference between the two backends' optima.
"""

import time
import warnings

import numpy as np

from particlepred.geometry.routeset import RouteSet
from particlepred.planning.irl import CostModel
from particlepred.planning.mpc import MPC
from particlepred.resources import data_dir, models_dir, routeset_path
from particlepred.scenes.build import build_scenes

warnings.filterwarnings("ignore")


def main():
    rs = RouteSet.load(routeset_path("DR_USA_Roundabout_FT"))
    csv = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
    scenes = build_scenes([str(csv)], rs)
    cm = CostModel.load(models_dir() / "irl-ft" / "cost.json")
    P, _ = cm.problems(scenes, rs, windows=np.arange(0, scenes.n_windows, 2))
    res = {}
    for backend in ("osqp", "cvxpy"):
        mpc = MPC(cm, backend=backend)
        mpc.optimum(P[0])  # warm-up: numba, cvxpy canonicalisation
        full, single, iters, costs = [], [], [], []
        for p in P:
            t = time.perf_counter()
            r = mpc.optimum(p)
            full.append(time.perf_counter() - t)
            iters.append(r.iterations)
            costs.append(r.cost)
            x = np.concatenate([r.u[:, 0], r.u[:, 1]])
            t = time.perf_counter()
            mpc._subsolve(x, np.zeros_like(x), p, 0.5)  # one subproblem at the optimum
            single.append(time.perf_counter() - t)
        res[backend] = (np.median(full), np.median(single), np.median(iters), np.array(costs))
        print(f"{backend:>5}: full SCP median {1e3 * np.median(full):.2f} ms (p90 {1e3 * np.percentile(full, 90):.2f}), "
              f"one subproblem {1e3 * np.median(single):.3f} ms, median {np.median(iters):.0f} iterations")
    a, b = res["osqp"], res["cvxpy"]
    print(f"{len(P)} problems; cvxpy / osqp: full {b[0] / a[0]:.1f}x, subproblem {b[1] / a[1]:.1f}x; "
          f"max |C_osqp - C_cvxpy| = {np.abs(a[3] - b[3]).max():.2e}")


if __name__ == "__main__":
    main()
