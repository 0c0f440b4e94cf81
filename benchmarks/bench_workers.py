"""Wall time of ``particlepred evaluate`` run serially and sharded by recording (``--workers 2``,
optionally ``--engine ray``), on recordings 028-031 of the shared dataset, and whether their
JSON agrees (apart from the MPC's solve times).

Run: ``python benchmarks/bench_workers.py [--data-dir DIR] [--files 028-031] [--repeats 3]
[--ray] [--json OUT] [-- EXTRA EVALUATE ARGS]``.

Each run is a fresh process (``python -m particlepred.cli evaluate ...``, ``OMP_NUM_THREADS=1``),
as a user's shell starts it: its imports, the workers' start and the scene extraction are part
of its time (no ``--cache-dir``). The engines take turns within each repeat, so that a change
in the machine's load (it is shared) falls on all of them; the medians and the minima over the
repeats are reported, with each run's CPU seconds (the command's and the workers' it reaped:
Ray's own processes are not counted) and the load average. On a shared machine the CPU seconds
are the steadier figure: ``--workers 2`` adds one cold process (imports, compiled kernels,
the model), which another job's load can cost more than the second core gains.
"""

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from particlepred.evaluation.shards import without_timings

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "interaction"


def _cpu():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(argv, out):
    """(wall s, CPU s of the command and the workers it reaped, its JSON without timings)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    t, c = time.perf_counter(), _cpu()
    r = subprocess.run([sys.executable, "-m", "particlepred.cli", *argv, "--json", str(out)], capture_output=True,
                       text=True, env=env, cwd=ROOT)
    wall, cpu = time.perf_counter() - t, _cpu() - c
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(argv)}: exit {r.returncode}: {r.stderr.strip()[-2000:]}")
    return wall, cpu, json.dumps(without_timings(json.loads(Path(out).read_text())), sort_keys=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", default=str(SHARED), help="dataset root (default: ../shared/data/interaction)")
    ap.add_argument("--files", default="028-031")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ray", action="store_true", help="also time --engine ray (a local 2-CPU cluster per run)")
    ap.add_argument("--json", help="also write the timings here")
    ap.add_argument("extra", nargs="*", help="more evaluate arguments, after --")
    args = ap.parse_args()
    base = ["evaluate", "--data-dir", args.data_dir, "--files", args.files, *args.extra]
    engines = {"serial": [], "workers-2": ["--workers", "2"]}
    if args.ray:
        engines["ray-2"] = ["--engine", "ray", "--workers", "2"]
    walls, cpus = {k: [] for k in engines}, {k: [] for k in engines}
    texts = {}
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            for name, extra in engines.items():
                wall, cpu, text = _run(base + extra, Path(tmp) / f"{name}.json")
                walls[name].append(round(wall, 2))
                cpus[name].append(round(cpu, 2))
                texts.setdefault(name, text)
                print(f"repeat {rep + 1}: {name:>9} {wall:6.1f} s wall, {cpu:6.1f} s CPU, load {os.getloadavg()[0]:.2f}",
                      flush=True)
    med = {k: statistics.median(v) for k, v in walls.items()}
    best = {k: min(v) for k, v in walls.items()}
    out = {"command": "particlepred " + " ".join(base), "cpus": os.cpu_count(), "repeats": args.repeats,
           "wall_s": walls, "cpu_s": cpus, "median_s": med, "min_s": best,
           "speedup": {k: round(med["serial"] / v, 3) for k, v in med.items() if k != "serial"},
           "speedup_of_min": {k: round(best["serial"] / v, 3) for k, v in best.items() if k != "serial"},
           "identical_json": all(t == texts["serial"] for t in texts.values()),
           "load_average_before": [round(x, 2) for x in load_before],
           "load_average_after": [round(x, 2) for x in os.getloadavg()]}
    print(json.dumps({k: out[k] for k in ("median_s", "min_s", "speedup", "speedup_of_min", "identical_json",
                                          "load_average_before", "load_average_after")}))
    if args.json:
        from particlepred._atomic import atomic_path

        with atomic_path(args.json) as tmp, open(tmp, "w") as fh:
            json.dump(out, fh, indent=2)
            fh.write("\n")


if __name__ == "__main__":
    main()
