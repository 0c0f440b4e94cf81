"""Latency of one filter step at N = 1000, stage by stage, and the CVAE decoder's own forward pass.

Run: ``python benchmarks/bench_filter.py [--horizon 3] [--model FOLDER] [--json OUT]``. Streams the first pairs of the
embedded recording vehicle_tracks_033 with the ego's recorded future as the plan; medians over
the steps (1 s: ``cvae-ft-1s`` with ``irl-ft``; 3 s: ``cvae-ft-3s`` with ``irl-ft-3s``). torch
runs on one thread: on this 2-core machine a second thread makes the CVAE pass 50x slower when
another process is busy. The
CVAE's sampling pass (condition, prior draw, decoder) is timed on each window right after its
step, so the ratio compares two medians measured under the same load.
"""

import argparse
import time
import warnings

import numpy as np
import torch

from particlepred.geometry.routeset import RouteSet
from particlepred.learning.predictor import CVAEPredictor
from particlepred.planning.irl import CostModel
from particlepred.resources import data_dir, models_dir, routeset_path
from particlepred.scenes.build import build_scenes
from particlepred.scenes.selection import Criteria
from particlepred.smc.filter import PredictionFilter

warnings.filterwarnings("ignore")
N = 1000


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--horizon", type=float, default=1.0, choices=[1.0, 3.0])
    ap.add_argument("--model", help="CVAE folder (default: the shipped cvae-ft-1s or -3s)")
    ap.add_argument("--json", help="also write the medians here")
    args = ap.parse_args()
    three = args.horizon == 3.0
    torch.set_num_threads(1)
    rs = RouteSet.load(routeset_path("DR_USA_Roundabout_FT"))
    F = 15 if three else 5
    scenes = build_scenes([str(data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv")], rs,
                          Criteria(n_future=F))
    pred = CVAEPredictor.load(args.model or models_dir() / ("cvae-ft-3s" if three else "cvae-ft-1s"))
    cost = CostModel.load(models_dir() / ("irl-ft-3s" if three else "irl-ft") / "cost.json")
    f = PredictionFilter(pred, cost, rs, n_particles=N, seed=0)
    windows = np.arange(min(60, scenes.n_windows))
    f.step(scenes, windows[0], scenes.ego_xy[windows[0], 6:])  # warm-up: numba, torch
    print(f"horizon {F * 0.2:g} s")
    totals, stages, dec = [], {}, []
    g = torch.Generator().manual_seed(0)
    for w in windows[1:]:
        t = time.perf_counter()
        f.step(scenes, w, scenes.ego_xy[w, 6:])
        totals.append(time.perf_counter() - t)
        for k, v in f.timings.items():
            stages.setdefault(k, []).append(v)
        # the CVAE's own sampling pass on this window, timed right after its step so that both
        # see the same load on this shared machine
        x, surr, mask = pred.tensors(pred.batch(scenes.take(np.array([w])), rs, "posterior", targets=False))
        t = time.perf_counter()
        pred.model.sample(x, surr, mask, N, g)
        dec.append(time.perf_counter() - t)
    p50 = np.median(totals)
    print(f"filter step, N = {N}: p50 {1e3 * p50:.1f} ms, p90 {1e3 * np.percentile(totals, 90):.1f} ms over {len(totals)} steps")
    for k, v in stages.items():
        print(f"  {k:<30} {1e3 * np.median(v):7.2f} ms")
    print(f"CVAE decoder forward, N = {N}: {1e3 * np.median(dec):.2f} ms; step / decoder = {p50 / np.median(dec):.1f}")
    if args.json:
        import json

        from particlepred._atomic import atomic_path

        res = {"n": N, "horizon_s": F * 0.2, "step_p50_ms": 1e3 * p50, "step_p90_ms": 1e3 * float(np.percentile(totals, 90)),
               "cvae_pass_p50_ms": 1e3 * float(np.median(dec)), "step_over_cvae_pass": float(p50 / np.median(dec)),
               "n_steps": len(totals), "stages_ms": {k: 1e3 * float(np.median(v)) for k, v in stages.items()}}
        with atomic_path(args.json) as tmp, open(tmp, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
