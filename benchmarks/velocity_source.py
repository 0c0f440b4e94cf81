"""How much a CVAE model leans on the recordings' own velocities.

Run: ``python benchmarks/velocity_source.py --data-dir ../shared/data/interaction --files 032-035
[--model models/cvae-ft-1s --model models/cvae-ft-1s-robust ...] [--json OUT]``.

INTERACTION's reported velocities were smoothed together with its positions. A model that reads
the velocity at every history point (``hist_velocity``) can lean on that relation, which another
source's velocities do not share. For each model this scores the 1 s windows of the recordings
twice, with the recorded velocities and with the velocities replaced by ``numpy.gradient`` of the
same history positions (a finite difference, as a simple pipeline would deliver), and prints the
RMSE at the horizon of the mean of 100 samples (seed 0), pred and ego.

It is an accuracy measurement, not a timing one; it lives here beside the other scripts that
reproduce a documented number (docs/learning.md, "velocities that are not the recordings'").
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", required=True, help="dataset root with recorded_trackfiles/")
    p.add_argument("--scenario", default="DR_USA_Roundabout_FT")
    p.add_argument("--files", default="032-035", help="recordings, e.g. 028-031")
    p.add_argument("--model", action="append", help="model folder (repeatable; default the 1 s models)")
    p.add_argument("--json", help="write the numbers here")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from particlepred.io.maps import select_files
    from particlepred.geometry.routeset import RouteSet
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.resources import models_dir, routeset_path
    from particlepred.scenes.build import build_scenes
    from particlepred.scenes.dataset import SceneSet
    from particlepred.scenes.selection import Criteria

    rs = RouteSet.load(routeset_path(args.scenario))
    files = select_files(os.path.join(args.data_dir, "recorded_trackfiles", args.scenario), args.files)
    models = args.model or [str(models_dir() / m) for m in ("cvae-ft-1s", "cvae-ft-1s-robust", "cvae-ft-1s-clean")]
    out = {"files": [os.path.basename(f) for f in files], "models": {}}
    for m in models:
        pred = CVAEPredictor.load(m)
        F = pred.n_future
        sc = build_scenes(files, rs, Criteria(n_future=F))
        H = sc.n_hist
        a = {k: np.array(v) for k, v in sc.arrays.items()}
        for role in ("pred", "ego"):
            a[f"{role}_v"][:, :H] = np.gradient(a[f"{role}_xy"][:, :H], 0.2, axis=1)
        row = {}
        for name, s in (("recorded", sc), ("gradient", SceneSet(a, sc.meta))):
            mean = pred.sample(pred.batch(s, rs, "posterior", targets=False), rs, 100,
                               torch.Generator().manual_seed(0))["xy"].mean(1)
            row[name] = {r: float(np.sqrt(np.mean(np.sum((mean[:, j, -1] - sc.arrays[f"{r}_xy"][:, H + F - 1]) ** 2, -1))))
                         for j, r in enumerate(("pred", "ego"))}
            print(f"{os.path.basename(os.path.normpath(m))}: {name} velocities, RMSE at {F * 0.2:g} s "
                  f"pred {row[name]['pred']:.3f} m, ego {row[name]['ego']:.3f} m")
        out["models"][m] = row
    if args.json:
        with open(args.json + ".tmp", "w") as fh:
            json.dump(out, fh, indent=2)
        os.replace(args.json + ".tmp", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
