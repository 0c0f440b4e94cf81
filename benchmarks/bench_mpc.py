"""MPC speed: one DPP re-solve of the convex subproblem, and a full SCP optimum.

Run: ``python benchmarks/bench_mpc.py``. Medians over the windows of the embedded recording
vehicle_tracks_033, shipped cost ``models/irl-ft/cost.json``.
"""

import time
import warnings

import numpy as np

from particlepred.geometry.routeset import RouteSet
from particlepred.planning.demos import problems
from particlepred.planning.irl import CostModel
from particlepred.planning.mpc import MPC
from particlepred.resources import data_dir, models_dir, routeset_path
from particlepred.scenes.build import build_scenes

warnings.filterwarnings("ignore")


def main():
    rs = RouteSet.load(routeset_path("DR_USA_Roundabout_FT"))
    csv = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
    scenes = build_scenes([str(csv)], rs)
    mpc = MPC(CostModel.load(models_dir() / "irl-ft" / "cost.json"))
    P, _ = problems(scenes, rs)
    mpc.optimum(P[0])
    full, single, iters = [], [], []
    for p in P:
        t = time.perf_counter()
        r = mpc.optimum(p)
        full.append(time.perf_counter() - t)
        iters.append(r.iterations)
        t = time.perf_counter()
        mpc.problem.solve(solver=mpc.solver, warm_start=True)  # parameters as left by the last iteration
        single.append(time.perf_counter() - t)
    print(f"{len(P)} problems; DPP: {mpc.problem.is_dpp()}")
    print(f"one DPP re-solve (OSQP): median {1e3 * np.median(single):.2f} ms")
    print(f"full SCP optimum: median {1e3 * np.median(full):.2f} ms, p90 {1e3 * np.percentile(full, 90):.2f} ms, "
          f"median {np.median(iters):.0f} iterations")


if __name__ == "__main__":
    main()
