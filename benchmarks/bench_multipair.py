"""Latency of one multi-pair tick at N = 1000 for K = 1, 4, 16 and 32 pairs, and the CVAE's own
sampling pass over the same K windows.

Run: ``python benchmarks/bench_multipair.py [--ticks 20] [--workers 2] [--json OUT]``.

The pairs are the interacting pairs of the embedded recording vehicle_tracks_033
(:func:`~particlepred.scenes.build.build_scenes`), streamed as 10 Hz
:class:`~particlepred.adapters.Observation` frames (:func:`~particlepred.adapters.from_interaction_row`,
as the README's first code block). The recording has at most 4 interacting pairs alive at
once, so the pairs are **replicated**: pair instance i is one of the pairs that stays alive
long enough, its two tracks with ids shifted by 1000·(i + 1) and its recording time shifted so
that every instance starts together (copies of one pair 0.4 s apart in phase). Positions are
the recorded ones (on the map, so the route posteriors are real); each instance's surrounding
vehicles are the other instances' vehicles near it (a busier roundabout). Only the instances'
own tracks are streamed, so the buffer holds 2·K tracks.

A tick is ``update(z, plans)`` at a frame where every pair takes its model step (5 Hz; the
plans: each ego's recorded future, as in bench_filter.py). ``cvae_pass_p50_ms`` is the CVAE's
sampling pass (condition, prior draw, decoder) over the same K windows × N particles in one
call, timed right after each tick so that both see the same load on this shared machine.
torch runs on one thread.

With ``--workers W`` (default 2; 0 skips it) the same ticks are also run, in the same run, by a
:class:`~particlepred.smc.parallel.ParallelMultiPairFilter` of W worker processes (each on one
torch thread), given the same observations and plans: ``parallel.tick_p50_ms`` etc. in the
JSON, and ``parallel.identical``, whether every pair's particle set, weights and ρ equal the
one-process filter's bit for bit at every tick.
"""

import argparse
import csv
import json
import time
import warnings

import numpy as np
import torch

from particlepred.adapters import from_interaction_row
from particlepred.resources import data_dir
from particlepred.scenes.build import build_scenes
from particlepred.scenes.selection import Criteria
from particlepred.smc.multipair import MultiPairFilter
from particlepred.smc.parallel import ParallelMultiPairFilter

warnings.filterwarnings("ignore")
N = 1000
KS = (1, 4, 16, 32)
PHASE_S = 0.4  # copies of one pair this far apart in recording time


def _recording():
    path = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
    rows = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            rows.setdefault(int(r["track_id"]), {})[int(r["timestamp_ms"])] = r
    return path, rows


def _instances(pairs, rows, k_max, duration_ms):
    """K pair instances (pair, time shift in ms), every one alive for ``duration_ms`` from its shift."""
    spans = []
    for e, p in pairs:
        a = max(min(rows[e]), min(rows[p]))
        b = min(max(rows[e]), max(rows[p]))
        if b - a >= duration_ms:
            spans.append(((e, p), a, b))
    out, copy = [], 0
    while len(out) < k_max:
        added = False
        for pair, a, b in spans:
            start = a + int(copy * PHASE_S * 1000)
            if start + duration_ms <= b and len(out) < k_max:
                out.append((pair, start))
                added = True
        if not added:
            raise SystemExit(f"only {len(out)} pair instances fit {duration_ms} ms")
        copy += 1
    return out


def _frame(instances, rows, t_ms):
    """The Observations of every instance at benchmark time ``t_ms``."""
    z = []
    for i, ((e, p), start) in enumerate(instances):
        for tid in (e, p):
            r = dict(rows[tid][start + t_ms])
            r["track_id"], r["timestamp_ms"] = str(tid + 1000 * (i + 1)), str(t_ms)
            z.append(from_interaction_row(r))
    return z


def _plans(instances, rows, t_ms):
    plans = {}
    for i, ((e, p), start) in enumerate(instances):
        fut = [rows[e][start + t_ms + 200 * k] for k in range(1, 6)]
        plans[(e + 1000 * (i + 1), p + 1000 * (i + 1))] = np.array([[float(r["x"]), float(r["y"])] for r in fut])
    return plans


def _same(a, b):
    """Two pairs' results (StepResult or None) with the same particles, weights and ρ, bit for bit."""
    if a is None or b is None:
        return a is None and b is None
    return (np.array_equal(a.pred_xy, b.pred_xy) and np.array_equal(a.weights, b.weights)
            and np.array_equal(a.rho_posterior, b.rho_posterior) and a.p_rational_now == b.p_rational_now)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=20, help="timed model-step ticks per K")
    ap.add_argument("--workers", type=int, default=2, help="also time a ParallelMultiPairFilter of this many "
                                                            "processes (0: skip)")
    ap.add_argument("--json", help="also write the medians here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    path, rows = _recording()
    m0 = MultiPairFilter.from_pretrained(n_particles=N, seed=0)
    pred, rs = m0.predictor, m0.routeset
    scenes = build_scenes([str(path)], rs, Criteria(n_future=5))
    pairs = sorted({(int(e), int(p)) for e, p in zip(scenes.ego_id, scenes.pred_id)})
    warm_ms = 1200  # the 1 s history, then the first (untimed) step
    duration_ms = warm_ms + 200 * (args.ticks + 1) + 1000  # + the plans' 1 s future
    instances = _instances(pairs, rows, max(KS), duration_ms)
    print(f"{len(pairs)} interacting pairs in {path.name}; {len(instances)} instances of "
          f"{len({p for p, _ in instances})} of them (replicated: ids + 1000 (i + 1), time-shifted)")
    out = {"k": list(KS), "tick_p50_ms": [], "tick_p90_ms": [], "cvae_pass_p50_ms": [], "n": N,
           "stages_p50_ms": [], "replicated": True}
    par_out = {"workers": args.workers, "tick_p50_ms": [], "tick_p90_ms": [], "identical": True}
    g = torch.Generator().manual_seed(0)
    for K in KS:
        inst = instances[:K]
        m = MultiPairFilter(pred, m0.cost_model, rs, n_particles=N, seed=0)
        keys = [(e + 1000 * (i + 1), p + 1000 * (i + 1)) for i, ((e, p), _) in enumerate(inst)]
        m.track(keys)
        par = (ParallelMultiPairFilter(pred, m0.cost_model, rs, n_particles=N, seed=0, workers=args.workers).track(keys)
               if args.workers else None)
        ticks, passes, stages, par_ticks = [], [], {}, []
        for t_ms in range(0, warm_ms + 200 * (args.ticks + 1), 100):
            z, plans = _frame(inst, rows, t_ms), _plans(inst, rows, t_ms)
            t = time.perf_counter()
            res = m.update(z, plans)
            dt = time.perf_counter() - t
            if par is not None:  # the same tick over the workers, right after: the same load
                t = time.perf_counter()
                res_par = par.update(z, plans)
                par_dt = time.perf_counter() - t
                par_out["identical"] &= all(_same(res[k], res_par[k]) for k in res)
            stepped = [r for r in res.values() if r is not None]
            if t_ms <= warm_ms or not stepped:
                continue
            if len(stepped) != K:
                raise SystemExit(f"K = {K}: only {len(stepped)} pairs stepped at t = {t_ms} ms")
            ticks.append(dt)
            if par is not None:
                par_ticks.append(par_dt)
            for name in ("features", "cvae_pass", "futures", "pairs"):
                stages.setdefault(name, []).append(m.timings[name])
            for name in ("ratio_update", "mpc_and_density", "rational_draws", "weights", "resample",
                         "collision_and_outputs"):  # summed over the pairs
                stages.setdefault("pair." + name, []).append(sum(f.timings[name] for f in m.filters.values()))
            # the CVAE's own sampling pass over the same K windows, in one call
            windows = [m.buffer.window(*pair, t=r.t) for pair, r in res.items()]
            from particlepred.scenes.dataset import SceneSet

            batch = pred.batch(SceneSet.concat(windows), rs, "posterior", targets=False)
            x, surr, mask = pred.tensors(batch)
            t = time.perf_counter()
            pred.model.sample(x, surr, mask, N, g)
            passes.append(time.perf_counter() - t)
        p50, p90, c50 = (1e3 * float(v) for v in (np.median(ticks), np.percentile(ticks, 90), np.median(passes)))
        out["tick_p50_ms"].append(p50)
        out["tick_p90_ms"].append(p90)
        out["cvae_pass_p50_ms"].append(c50)
        out["stages_p50_ms"].append({k: 1e3 * float(np.median(v)) for k, v in stages.items()})
        print(f"K = {K:2d}: tick p50 {p50:7.1f} ms, p90 {p90:7.1f} ms; CVAE pass p50 {c50:6.1f} ms; "
              f"tick / pass {p50 / c50:4.1f} over {len(ticks)} ticks")
        for k, v in out["stages_p50_ms"][-1].items():
            print(f"    {k:<28} {v:8.2f} ms")
        if par is not None:
            par.close()
            q50, q90 = (1e3 * float(v) for v in (np.median(par_ticks), np.percentile(par_ticks, 90)))
            par_out["tick_p50_ms"].append(q50)
            par_out["tick_p90_ms"].append(q90)
            print(f"    {args.workers} worker processes: tick p50 {q50:7.1f} ms, p90 {q90:7.1f} ms "
                  f"({p50 / q50:.2f}x the one-process tick); identical so far: {par_out['identical']}")
    out["tick_over_cvae_pass"] = [a / b for a, b in zip(out["tick_p50_ms"], out["cvae_pass_p50_ms"])]
    if args.workers:
        out["parallel"] = par_out
    if args.json:
        from particlepred._atomic import atomic_path

        with atomic_path(args.json) as tmp, open(tmp, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
