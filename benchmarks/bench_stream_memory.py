"""Memory and slowdown over a long stream: 5,000 model steps through the public verbs.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_stream_memory.py [--steps 5000] [--n 200] [--json out.json]``.

The demo pair of the embedded recording ``vehicle_tracks_033`` (ego 60, pred 63; 14 s, 65 model
steps) is streamed at 5 Hz with ``track``, ``update(z)`` and ``predict(plan)`` (the ego holding
its newest velocity as the plan), and looped: each lap's times are offset past the last one's
by a 3 s silence, longer than the buffer's 2 s memory, so the buffer forgets the pair and the
filter restarts the stream (a flagged gap) instead of seeing a jump back to the lap's start.
Around the pair, 4 surrounding vehicles move with the pred at fixed offsets; each keeps its id
for 1 to 15 ticks and is then replaced by a vehicle with an id never used before, as a tracker
that keeps opening tracks does: about 2,800 ids over the run, all of which the buffer must
forget.

Reported: the resident set size (VmRSS from ``/proc/self/status``, after ``gc.collect()``) after
a warm-up of 200 model steps and at the end, with their ratio (target <= 1.05), and the median
time of a model step's tick (``update(z)`` that ran a step, plus ``predict(plan)``) over the
first and the last 500 steps after the warm-up, with their ratio (target <= 1.10); the same in
process CPU time, which another busy process on this shared machine disturbs less than the wall
clock. Then a control: the long-lived filter and a fresh one stream 500 more steps tick for tick,
so that both see the same load; their median ratio says whether a slowdown is the stream's own
(long-lived / fresh > 1) or the machine's. torch runs on one thread (see ``bench_filter.py``).
"""

import argparse
import csv
import gc
import json
import time
import warnings

import numpy as np
import torch

from particlepred.adapters import Observation
from particlepred.resources import data_dir
from particlepred.smc.filter import PredictionFilter

warnings.filterwarnings("ignore")
EGO, PRED = 60, 63
GAP_MS = 3000  # silence between laps: more than the buffer's FORGET_S, so the pair restarts cleanly
N_SURR = 4
WARMUP = 200
EDGE = 500


def rss_mib():
    """Resident and peak resident set size of this process, MiB (Linux)."""
    out = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                out[line.split(":")[0]] = int(line.split()[1]) / 1024.0
    return out["VmRSS"], out["VmHWM"]


def recorded_pair():
    """The pair's rows on the 5 Hz grid: ``{track_id: (T, 5) x, y, vx, vy, psi}``, the grid
    (ms, from 0) and the vehicles' sizes."""
    path = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
    rows = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            if int(r["track_id"]) in (EGO, PRED):
                rows.setdefault(int(r["track_id"]), []).append(r)
    t0 = max(int(v[0]["timestamp_ms"]) for v in rows.values())
    t0 += (-t0) % 200
    t1 = min(int(v[-1]["timestamp_ms"]) for v in rows.values())
    grid = np.arange(t0, t1 + 1, 200)
    states, dims = {}, {}
    for tid, rs in rows.items():
        ts = np.array([int(r["timestamp_ms"]) for r in rs])
        cols = ("x", "y", "vx", "vy", "psi_rad")
        states[tid] = np.stack([np.interp(grid, ts, [float(r[k]) for r in rs]) for k in cols], -1)
        dims[tid] = (float(rs[0]["length"]), float(rs[0]["width"]))
    return states, grid - t0, dims


def ticks(states, grid_ms, dims, counter, seed=0):
    """Endless (t, [Observation]) at 5 Hz: the pair looped lap after lap, plus surrounding vehicles
    whose ids are always new (``counter["ids"]`` counts them)."""
    rng = np.random.default_rng(seed)
    lap_ms = int(grid_ms[-1]) + GAP_MS
    next_id, slots = 10_000, []
    for _ in range(N_SURR):
        slots.append([next_id, int(rng.integers(1, 16)), rng.uniform(-20, 20, 2)])
        next_id += 1
    counter["ids"] = N_SURR
    lap = 0
    while True:
        for k, g in enumerate(grid_ms):
            t = (lap * lap_ms + int(g)) / 1000.0
            z = []
            for tid, s in states.items():
                x, y, vx, vy, psi = s[k]
                z.append(Observation(t, tid, x, y, vx, vy, psi, *dims[tid]))
            x, y, vx, vy, psi = states[PRED][k]
            for slot in slots:
                if slot[1] == 0:  # the tracker drops this track and opens a new one
                    slot[:] = [next_id, int(rng.integers(1, 16)), rng.uniform(-20, 20, 2)]
                    next_id += 1
                    counter["ids"] += 1
                slot[1] -= 1
                z.append(Observation(t, slot[0], x + slot[2][0], y + slot[2][1], vx, vy, psi, 4.5, 1.8))
            yield t, z
        lap += 1


def tick(f, z):
    """One tracker tick through the public verbs: (whether a model step ran, wall s, CPU s)."""
    tic, cpu = time.perf_counter(), time.process_time()
    r = f.update(z)
    ego = f.buffer.tracks[EGO][-1]
    plan = np.array([ego.x, ego.y]) + np.outer(0.2 * np.arange(1, f.predictor.n_future + 1), [ego.vx, ego.vy])
    p = f.predict(plan)
    dt, dcpu = time.perf_counter() - tic, time.process_time() - cpu
    if r is not None:
        assert np.isfinite(p.pred_xy).all()
    return r is not None, dt, dcpu


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=5000, help="model steps after the warm-up")
    ap.add_argument("--n", type=int, default=200, help="particles")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    states, grid_ms, dims = recorded_pair()
    f = PredictionFilter.from_pretrained(n_particles=args.n, seed=0).track(EGO, PRED)
    step_s, step_cpu, n_steps, n_ticks, start = [], [], 0, 0, None
    wall = time.perf_counter()
    counter = {}
    stream = ticks(states, grid_ms, dims, counter)
    for t, z in stream:
        n_ticks += 1
        stepped, dt, dcpu = tick(f, z)
        if not stepped:
            continue
        n_steps += 1
        if n_steps == WARMUP:
            gc.collect()
            start = rss_mib()[0], len(f.buffer.tracks)
        elif n_steps > WARMUP:
            step_s.append(dt)
            step_cpu.append(dcpu)
        if n_steps >= WARMUP + args.steps:
            break
    gc.collect()
    end, peak = rss_mib()
    t_end, n_ids, n_tracks = t, counter["ids"], len(f.buffer.tracks)
    # the control: the long-lived filter and a fresh one, tick for tick (each on its own
    # stream), so that both see the same load from anything else running on the machine; a
    # slowdown of the stream's own making shows as long / fresh > 1, the machine's does not
    g = PredictionFilter.from_pretrained(n_particles=args.n, seed=0).track(EGO, PRED)
    ctrl = {"long": [], "fresh": []}
    for (_, za), (_, zb) in zip(stream, ticks(states, grid_ms, dims, {}, seed=1)):
        for name, filt, z in (("long", f, za), ("fresh", g, zb)):
            stepped, dt, _ = tick(filt, z)
            if stepped:
                ctrl[name].append(dt)
        if min(len(v) for v in ctrl.values()) >= EDGE:
            break
    first, last = np.median(step_s[:EDGE]) * 1e3, np.median(step_s[-EDGE:]) * 1e3
    cfirst, clast = np.median(step_cpu[:EDGE]) * 1e3, np.median(step_cpu[-EDGE:]) * 1e3
    c_long, c_fresh = (np.median(ctrl[k][:EDGE]) * 1e3 for k in ("long", "fresh"))
    out = {
        "n_particles": args.n, "model_steps": n_steps - WARMUP, "warmup_steps": WARMUP, "ticks": n_ticks,
        "stream_s": round(t_end, 1), "surrounding_ids": n_ids, "wall_s": round(time.perf_counter() - wall, 1),
        "rss_start_mib": round(start[0], 1), "rss_end_mib": round(end, 1), "rss_peak_mib": round(peak, 1),
        "rss_ratio": round(end / start[0], 4), "tracks_in_buffer_start": start[1],
        "tracks_in_buffer_end": n_tracks,
        "flags_kept": len(f.flags), "p50_first_ms": round(first, 2), "p50_last_ms": round(last, 2),
        "p50_ratio": round(last / first, 4), "p50_cpu_first_ms": round(cfirst, 2), "p50_cpu_last_ms": round(clast, 2),
        "p50_cpu_ratio": round(clast / cfirst, 4), "control_p50_long_ms": round(c_long, 2),
        "control_p50_fresh_ms": round(c_fresh, 2), "control_ratio": round(c_long / c_fresh, 4),
    }
    for k, v in out.items():
        print(f"{k:24s} {v}")
    ok_mem, ok_time = out["rss_ratio"] <= 1.05, out["p50_ratio"] <= 1.10
    print(f"RSS within 5 %: {ok_mem}; p50 step time within 10 %: {ok_time} "
          f"(interleaved control, long-lived / fresh filter: {out['control_ratio']:.3f})")
    if args.json:
        out.update(rss_within_5pct=bool(ok_mem), p50_within_10pct=bool(ok_time))
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
