"""Cold start: the wall time from interpreter start to the end of the first predicted step.

Run: ``python benchmarks/bench_cold_start.py [--runs 3] [--horizon 1] [--json OUT]``.

Each run is a fresh interpreter (``subprocess.run([sys.executable, "-c", ...])``) that does
what a new user's first script does with the public API: import the filter and the scene
builder, ``PredictionFilter.from_pretrained("DR_USA_Roundabout_FT", horizon)`` (route set,
CVAE, IRL cost; N = 1000 particles), build the windows of the embedded recording
``vehicle_tracks_033`` as ``benchmarks/bench_filter.py`` does, and run ``f.step`` on the first
window with the ego's recorded future as the plan. Three conditions, ``--runs`` times each:

- **uncached**, as on a fresh install: numba's ``NUMBA_CACHE_DIR`` points at a new empty
  folder. Where ``pip install`` compiled the kernels ahead of time (:mod:`particlepred._aot`;
  the output says whether it did) nothing compiles and numba is not imported; elsewhere every
  kernel compiles. With ``NUMBA_CACHE_DIR`` set numba neither reads nor writes the
  ``__pycache__`` beside the kernel modules (its user-provided locator comes first, and
  :mod:`particlepred._numba_cache` leaves a set folder alone), so cache files a development
  checkout keeps there are not used either;
- **cached**: the same process again with that folder as the previous run left it;
- **JIT**: uncached with ``PARTICLEPRED_AOT=0``, an install where the kernels could not be
  compiled ahead of time (no C compiler): every kernel compiles just in time.

Python's own bytecode caches are kept in both (pip writes them at install). The child runs in
the repository root, so it measures the checkout this file belongs to.

The phases, each from the end of the one before: ``startup`` (interpreter start to the first
line of the script: the parent's clock before ``subprocess.run``, so it includes the fork
and Python's own start-up), ``imports`` (torch, the filter, the scene builder), ``load``
(``from_pretrained``), ``scenes`` (reading the recording and building its windows; the first
Frenet conversion imports the geometry kernels, which just in time compile then, or load from
the cache), ``first_step`` (the step; its first cost evaluation imports the planning kernels,
and the first KF prior imports filterpy, whose package imports scipy.stats); ``total`` is
their sum. Medians over the runs (a failing child raises with
its stderr). torch runs on one thread, as in the other benchmarks.

The wall times are what a user waits; beside them, the child's own CPU time per phase
(``time.process_time()``; ``startup`` is the CPU the interpreter used before the script's
first line). On a shared machine the wall times move by seconds with the other work running
there, while the CPU times stay within a few per cent, so compare changes by CPU time and
report both. Each round runs the uncached process and then the cached one, so that both
conditions see the same load.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PHASES = ("startup", "imports", "load", "scenes", "first_step")

# the child: prints the wall clock (time.time(), the parent's clock too) and its own CPU time
# after each phase
CHILD = """
import time
marks, cpu = [time.time()], [time.process_time()]
import warnings
warnings.filterwarnings("ignore")
import torch
torch.set_num_threads(1)
from particlepred.resources import data_dir
from particlepred.scenes.build import build_scenes
from particlepred.scenes.selection import Criteria
from particlepred.smc.filter import PredictionFilter
marks.append(time.time()); cpu.append(time.process_time())
f = PredictionFilter.from_pretrained("DR_USA_Roundabout_FT", {horizon}, n_particles=1000, seed=0)
marks.append(time.time()); cpu.append(time.process_time())
csv = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
scenes = build_scenes([str(csv)], f.routeset, Criteria(n_future=f.predictor.n_future))
marks.append(time.time()); cpu.append(time.process_time())
res = f.step(scenes, 0, scenes.ego_xy[0, scenes.n_hist:])
marks.append(time.time()); cpu.append(time.process_time())
assert res.pred_xy.shape == (1000, f.predictor.n_future, 2)
from particlepred import _aot
print("AOT", int(_aot.module() is not None))
print("MARKS", *marks)
print("CPU", *cpu)
"""


def run_once(cache_dir, horizon, cwd=ROOT, aot=True):
    """One fresh interpreter's phase times (s) with ``NUMBA_CACHE_DIR=cache_dir``: wall
    seconds by phase, the child's CPU seconds as ``cpu_<phase>``, and ``aot`` (1 where the
    kernels compiled at install were in use). ``aot=False`` sets ``PARTICLEPRED_AOT=0``: the
    kernels compile just in time, as on an install where they could not be compiled.

    ``cwd`` is where the child runs: ``python -c`` imports ``particlepred`` from there first.
    """
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, OMP_NUM_THREADS="1", PARTICLEPRED_AOT="1" if aot else "0")
    code = CHILD.format(horizon=float(horizon))
    t0 = time.time()
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=cwd)
    if r.returncode != 0:
        raise RuntimeError(f"the cold-start child failed ({r.returncode}):\n{r.stderr[-3000:]}")
    lines = {ln.split()[0]: [float(v) for v in ln.split()[1:]] for ln in r.stdout.splitlines()
             if ln.startswith(("MARKS ", "CPU ", "AOT "))}
    marks, cpu = [t0] + lines["MARKS"], [0.0] + lines["CPU"]
    times = dict(zip(PHASES, np.diff(marks)))
    times["total"] = marks[-1] - t0
    times.update({f"cpu_{k}": v for k, v in zip(PHASES, np.diff(cpu))})
    times["cpu_total"] = cpu[-1]
    times["aot"] = int(lines["AOT"][0])
    return times


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3, help="fresh processes per condition (default 3)")
    ap.add_argument("--horizon", type=float, default=1.0, choices=[1.0, 3.0])
    ap.add_argument("--json", help="also write the medians and every run here")
    args = ap.parse_args()
    runs = {"uncached": [], "cached": [], "jit_uncached": []}
    for _ in range(args.runs):
        # the three conditions interleaved: each sees the same load on this shared machine
        folder, jit_folder = tempfile.mkdtemp(prefix="pp-cold-start-"), tempfile.mkdtemp(prefix="pp-cold-start-")
        try:
            runs["uncached"].append(run_once(folder, args.horizon))
            runs["cached"].append(run_once(folder, args.horizon))
            runs["jit_uncached"].append(run_once(jit_folder, args.horizon, aot=False))
        finally:
            shutil.rmtree(folder, ignore_errors=True)
            shutil.rmtree(jit_folder, ignore_errors=True)
    keys = PHASES + ("total",)
    med = {c: {k: float(np.median([r[k] for r in rs])) for k in keys + tuple(f"cpu_{k}" for k in keys)}
           for c, rs in runs.items()}
    print(f"cold start to the end of the first step, horizon {args.horizon:g} s, median of {args.runs} fresh processes")
    aot = sorted({r["aot"] for r in runs["uncached"]})
    print(f"  kernels compiled at install in use: {'yes' if aot == [1] else 'no' if aot == [0] else 'in some runs'}")
    print(f"  {'phase':<12}{'uncached':>10}{'cached':>10}{'JIT':>8}   {'CPU: uncached':>14}{'cached':>9}{'JIT':>8}")
    for k in keys:
        print(f"  {k:<12}{med['uncached'][k]:>9.2f}s{med['cached'][k]:>9.2f}s{med['jit_uncached'][k]:>7.2f}s   "
              f"{med['uncached']['cpu_' + k]:>13.2f}s{med['cached']['cpu_' + k]:>8.2f}s"
              f"{med['jit_uncached']['cpu_' + k]:>7.2f}s")
    print("  totals per run: " + "; ".join(f"{c} " + ", ".join(f"{r['total']:.2f}" for r in rs) for c, rs in runs.items()))
    if args.json:
        from particlepred._atomic import atomic_path

        res = {"horizon_s": args.horizon, "runs": args.runs, "median_s": med,
               "runs_s": {c: [{k: float(v) for k, v in r.items()} for r in rs] for c, rs in runs.items()}}
        with atomic_path(args.json) as tmp, open(tmp, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
