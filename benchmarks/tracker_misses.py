"""How often a model's first predicted step misses by more than 1 m behind a simulated tracker.

Run: ``python benchmarks/tracker_misses.py --data-dir ../shared/data/interaction [--files 028-031]
[--level 0.15 --level 0.12 ...] [--model models/cvae-ft-3s ...]``.

A frame failure in training once widened one noise level of the defaults (docs/learning.md,
"Stop 23"): behind a tracker of that level the ego's mean at 0.2 s was metres off in dozens of
windows. For each model and tracker level (``learning.augment.tracked_histories`` with that
noise, seed 0, the futures as recorded) this counts the windows whose mean of 100 samples
(seed 0) is more than 1 m from the recorded position at 0.2 s, per role, and prints the
largest miss. It is an accuracy check, not a timing one; it lives here beside the other scripts
that reproduce a documented number.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", required=True, help="dataset root with recorded_trackfiles/")
    p.add_argument("--scenario", default="DR_USA_Roundabout_FT")
    p.add_argument("--files", default="028-031", help="recordings, e.g. 028-031")
    p.add_argument("--level", type=float, action="append", help="tracker noise, m (repeatable; default 0.06 0.09 0.12 0.15)")
    p.add_argument("--model", action="append", help="model folder (repeatable; default the 1 s and 3 s defaults)")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from particlepred.geometry.routeset import RouteSet
    from particlepred.io.maps import select_files
    from particlepred.learning.augment import tracked_histories
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.resources import models_dir, routeset_path
    from particlepred.scenes.build import build_scenes
    from particlepred.scenes.selection import Criteria

    rs = RouteSet.load(routeset_path(args.scenario))
    files = select_files(os.path.join(args.data_dir, "recorded_trackfiles", args.scenario), args.files)
    models = args.model or [str(models_dir() / m) for m in ("cvae-ft-1s", "cvae-ft-3s")]
    for m in models:
        pred = CVAEPredictor.load(m)
        clean = build_scenes(files, rs, Criteria(n_future=pred.n_future))
        H = clean.n_hist
        for level in args.level or (0.06, 0.09, 0.12, 0.15):
            sc = tracked_histories(clean, level, np.random.default_rng(0), exact=True)
            mean = pred.sample(pred.batch(sc, rs, "posterior", targets=False), rs, 100,
                               torch.Generator().manual_seed(0))["xy"].mean(1)
            for j, role in enumerate(("pred", "ego")):
                miss = np.hypot(*(mean[:, j, 0] - sc.arrays[f"{role}_xy"][:, H]).T)
                print(f"{os.path.basename(os.path.normpath(m))} at {level:g} m, {role}: {int((miss > 1.0).sum())} of "
                      f"{len(miss)} windows more than 1 m off at 0.2 s, the largest miss {miss.max():.2f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
