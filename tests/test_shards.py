"""Sharding by recording: the serial run, ``--workers 2`` (local processes) and ``--engine ray``
(a local 2-CPU cluster) give the same JSON, bit for bit apart from timings; a worker's error is
the serial run's one line; the scene cache is keyed by what decides an extraction; and the
engine's arguments are refused in one line, as in ``test_hostile_cli.py``.

The inputs are the embedded recordings 033 and 034, cut down (one entrance, a pair stride, few
samples and particles) so the whole file runs in about a minute.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time

import numpy as np
import pytest

from particlepred.cli import main
from particlepred.errors import DataError, ParticlepredError
from particlepred.evaluation.shards import without_timings
from particlepred.evaluation.engine import RAY_MISSING, Engine, Progress, Runner
from particlepred.geometry.routeset import RouteSet
from particlepred.resources import data_dir, models_dir, routeset_path
from test_hostile_cli import DATA, EV, PR, WS, O, _args, refuse

FT = "DR_USA_Roundabout_FT"
FILES = "033,034"
def _strip(obj):
    """The JSON without its clocks and its command line (which names the engine flags)."""
    return without_timings(obj, also=("command",))


def _run(argv, out):
    """``main(argv)`` writing its JSON to ``out``: the parsed JSON and its raw text without timings."""
    assert main([*argv, "--json", str(out)]) == 0
    obj = json.loads(out.read_text())
    return obj, json.dumps(_strip(obj), sort_keys=True)


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray cluster of 2 CPUs for the module (recent Ray has no local mode)."""
    ray = pytest.importorskip("ray", reason='the Ray path needs the ray extra: pip install -e ".[ray]"')
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


ENGINES = {"workers-2": ["--workers", "2"], "ray": ["--engine", "ray"]}


# ----------------------------------------------------------------------------- identical results
EVAL = ["evaluate", "--data-dir", str(data_dir()), "--files", FILES, "--entrance", "30025", "--n-samples", "10",
        "--irl", str(models_dir() / "irl-ft" / "cost.json"), "--filter", "--pair-stride", "2",
        "--filter-particles", "50", "--tracker-noise", "0.05"]


@pytest.fixture(scope="module")
def serial_evaluate(tmp_path_factory):
    return _run(EVAL, tmp_path_factory.mktemp("serial") / "e.json")


@pytest.mark.parametrize("engine", ENGINES)
def test_evaluate_sharded_equals_serial(engine, serial_evaluate, ray_cluster, tmp_path):
    """The CVAE, the baselines, the MPC and the filter, with an entrance and tracker noise applied
    in the parent: every number the same as the serial run's."""
    ref, ref_text = serial_evaluate
    obj, text = _run(EVAL + ENGINES[engine], tmp_path / "e.json")
    assert text == ref_text
    assert ref["n_windows"] == 19 and ref["files"] == ["vehicle_tracks_033", "vehicle_tracks_034"]
    assert ref["filter_streams"]["n_pairs"] == 3 and {"mpc", "filter", "kf_ca_gauss"} <= set(ref["methods"])


def test_evaluate_api_is_the_serial_run(serial_evaluate, tmp_path):
    """``evaluate()`` from Python gives the CLI's CVAE numbers: the same recording-by-recording
    computation (here on the windows of one entrance of two recordings)."""
    from particlepred.evaluation.evaluate import entrance_mask, evaluate
    from particlepred.learning.predictor import CVAEPredictor
    from particlepred.scenes.build import build_scenes

    rs = RouteSet.load(routeset_path(FT))
    sc = build_scenes([str(data_dir() / "recorded_trackfiles" / FT / f"vehicle_tracks_{n}.csv") for n in ("033", "034")], rs)
    sc = sc.take(entrance_mask(sc, rs, 30006))
    got = evaluate(CVAEPredictor.load(models_dir() / "cvae-ft-1s"), sc, rs, n_samples=10, seed=3)[0]
    cli, _ = _run(["evaluate", "--data-dir", str(data_dir()), "--files", FILES, "--entrance", "30006", "--n-samples", "10",
                   "--seed", "3"], tmp_path / "e.json")
    assert got["n_windows"] == 64
    assert json.dumps(got["methods"]) == json.dumps(cli["methods"])


PREDICT = ["predict", "--data-dir", str(data_dir()), "--files", FILES, "--horizon", "1", "--conditional",
           "--n-particles", "50", "--pair-stride", "20"]


@pytest.mark.parametrize("engine", ENGINES)
def test_predict_sharded_equals_serial(engine, ray_cluster, tmp_path):
    ref, ref_text = _run(PREDICT + ["--out", str(tmp_path / "a.csv")], tmp_path / "a.json")
    _, text = _run(PREDICT + ["--out", str(tmp_path / "b.csv")] + ENGINES[engine], tmp_path / "b.json")
    assert text.replace("b.csv", "a.csv") == ref_text
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert ref["n_cases"] > 10 and {"vehicle_tracks_033", "vehicle_tracks_034"} == set(ref["files"])


def test_scenes_and_fit_irl_sharded_equal_serial(tmp_path, ray_cluster):
    base = ["scenes", "--data-dir", str(data_dir()), "--files", FILES]
    _, a = _run(base + ["--out", str(tmp_path / "a.npz")], tmp_path / "a.json")
    _, b = _run(base + ["--out", str(tmp_path / "b.npz"), "--workers", "2"], tmp_path / "b.json")
    assert a == b
    za, zb = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert za.files == zb.files and all(np.array_equal(za[k], zb[k], equal_nan=za[k].dtype.kind == "f") for k in za.files)
    fit = ["fit-irl", "--data-dir", str(data_dir()), "--files", FILES, "--stride", "12"]
    _, a = _run(fit + ["--out", str(tmp_path / "a-cost.json")], tmp_path / "fa.json")
    _, b = _run(fit + ["--out", str(tmp_path / "b-cost.json"), "--engine", "ray"], tmp_path / "fb.json")
    assert a == b


# ----------------------------------------------------------------------------- the scene cache
def test_merged_shards_are_the_serial_build_and_the_cache_skips_extraction(tmp_path, monkeypatch, ft_routes):
    import particlepred.scenes.build as build
    from particlepred.evaluation.shards import extract_scenes, merge_scenes
    from particlepred.scenes import cache
    from particlepred.scenes.selection import Criteria

    files = [str(data_dir() / "recorded_trackfiles" / FT / f"vehicle_tracks_{n}.csv") for n in ("033", "034")]
    crit = Criteria()
    ref = build.build_scenes(files, ft_routes, crit)
    with Runner() as run:
        got = merge_scenes(extract_scenes(run, files, ft_routes, crit, cache=str(tmp_path)), ft_routes, crit)
    assert got.meta == ref.meta and set(got.arrays) == set(ref.arrays)
    for k, v in ref.arrays.items():
        assert got.arrays[k].dtype == v.dtype and np.array_equal(got.arrays[k], v, equal_nan=True), k
    assert len(list(tmp_path.glob("scenes-*.npz"))) == 2

    def no_extraction(*a, **k):
        raise AssertionError("extracted again")

    monkeypatch.setattr(build, "build_scenes", no_extraction)
    with Runner() as run:
        again = merge_scenes(extract_scenes(run, files, str(routeset_path(FT)), crit, cache=str(tmp_path)), ft_routes, crit)
    assert again.meta == ref.meta and all(np.array_equal(again.arrays[k], v, equal_nan=True) for k, v in ref.arrays.items())
    # the key follows the recording's bytes, the criteria and the route set
    key = cache.key(files[0], ft_routes, crit)
    assert key == cache.key(files[0], ft_routes, Criteria())
    assert key != cache.key(files[1], ft_routes, crit)
    assert key != cache.key(files[0], ft_routes, Criteria(n_future=15))
    assert key != cache.key(files[0], ft_routes.with_(tau=ft_routes.tau * 1.01), crit)
    copy = tmp_path / "vehicle_tracks_033.csv"
    shutil.copy(files[0], copy)
    assert cache.key(str(copy), ft_routes, crit) == key  # the name and the content, not the folder
    shutil.copy(files[0], tmp_path / "vehicle_tracks_099.csv")
    assert cache.key(str(tmp_path / "vehicle_tracks_099.csv"), ft_routes, crit) != key
    copy.write_text(copy.read_text().replace(",", ", ", 1))
    assert cache.key(str(copy), ft_routes, crit) != key
    # a corrupt entry is a miss, not an error
    for p in tmp_path.glob("scenes-*.npz"):
        p.write_bytes(b"not an npz")
    assert cache.load(str(tmp_path), key) is None


def test_a_turned_yaw_is_reported_from_the_scene_cache_too(tmp_path, ft_routes):
    """A recording with a track whose psi_rad points backwards: the extraction warns (read_tracks)
    and keeps the ids with the windows, and a cache hit, which reads no recording, warns again."""
    import csv
    import warnings

    from particlepred.evaluation.shards import SceneTask, scene_task
    from particlepred.scenes.selection import Criteria

    src = data_dir() / "recorded_trackfiles" / FT / "vehicle_tracks_033.csv"
    with open(src, newline="") as fh:
        rows = list(csv.DictReader(fh))
    tid = rows[0]["track_id"]
    for r in rows:
        if r["track_id"] == tid:
            r["psi_rad"] = str(float(r["psi_rad"]) + np.pi)
    path = tmp_path / "vehicle_tracks_033.csv"
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    task = SceneTask(str(path), ft_routes, Criteria(), str(tmp_path / "cache"))
    for source in ("the recording", "the cache"):
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            scenes = scene_task(task)
        msgs = [str(x.message) for x in got if "yaw was turned" in str(x.message)]
        assert len(msgs) == 1 and f"track(s) {tid}" in msgs[0], (source, msgs)
        assert ("from the cache" in msgs[0]) == (source == "the cache")
        assert scenes.meta["file_stats"]["vehicle_tracks_033"]["turned_yaw"] == [int(tid)]


def test_scenes_command_with_a_cache_dir(tmp_path):
    base = ["scenes", "--data-dir", str(data_dir()), "--files", "033", "--cache-dir", str(tmp_path / "c")]
    _, a = _run(base + ["--out", str(tmp_path / "a.npz")], tmp_path / "a.json")
    _, b = _run(base + ["--out", str(tmp_path / "b.npz")], tmp_path / "b.json")
    assert a == b and len(list((tmp_path / "c").glob("scenes-*.npz"))) == 1


# ----------------------------------------------------------------------------- errors
def _fails_on_odd(x):
    """A task function: shard 3 fails late, shard 5 early; the serial run stops at 3."""
    if x == 3:
        time.sleep(0.5)
    if x % 2:
        raise DataError(f"shard {x} is odd")
    return x * 10


def _pid(_):
    time.sleep(0.3)  # long enough for both processes to take shards
    return os.getpid()


def test_the_first_failing_shard_in_order_is_the_error():
    with Runner(Engine(workers=1)) as run:
        assert run.map(_fails_on_odd, [0, 2, 4]) == [0, 20, 40]
        with pytest.raises(DataError, match="shard 3 is odd"):
            run.map(_fails_on_odd, [0, 2, 3, 4, 5])
    with Runner(Engine(workers=2)) as run:
        assert run.wait_ready(timeout=120)
        pids = run.map(_pid, range(6))
        assert len(set(pids)) == 2 and os.getpid() in pids  # this process and one other
        assert run.map(_fails_on_odd, [4, 2, 0, 6]) == [40, 20, 0, 60]  # the shards' order, not completion's
        with pytest.raises(DataError, match="shard 3 is odd"):
            run.map(_fails_on_odd, [0, 2, 3, 4, 5])


def test_a_worker_error_is_the_serial_one_line(tmp_path, ray_cluster, capsys):
    root = tmp_path / "ds"
    shutil.copytree(DATA, root)
    csv = root / "recorded_trackfiles" / FT / "vehicle_tracks_034.csv"
    lines = csv.read_text().splitlines()
    cols = lines[5].split(",")
    cols[4] = "nan"
    lines[5] = ",".join(cols)
    csv.write_text("\n".join(lines) + "\n")
    errs = []
    for extra in ([], ["--workers", "2"], ["--engine", "ray"]):
        capsys.readouterr()
        assert main(["scenes", "--data-dir", str(root), "--files", FILES, "--out", str(tmp_path / "s.npz"), *extra]) == 2
        errs.append(capsys.readouterr().err.strip().splitlines())
    assert errs[0] == errs[1] == errs[2] and len(errs[0]) == 1 and "vehicle_tracks_034.csv: line 6" in errs[0][0]
    assert not (tmp_path / "s.npz").exists()


def test_without_ray_the_engine_is_one_line_naming_the_extra(monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a, **k: None if name == "ray" else real(name, *a, **k))
    assert main(["scenes", "--data-dir", str(data_dir()), "--files", "033", "--out", "x.npz", "--engine", "ray"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"particlepred scenes: error: {RAY_MISSING}"] and 'pip install -e ".[ray]"' in err[0]
    monkeypatch.setitem(sys.modules, "ray", None)  # an import that fails at run time, past the check
    with pytest.raises(ParticlepredError, match=r"pip install -e \"\.\[ray\]\""):
        Runner(Engine(kind="ray")).map(abs, [1, -1])


def test_a_ray_address_nothing_answers_on_is_one_line():
    from particlepred.evaluation.engine import _probe

    with pytest.raises(ParticlepredError, match=r"--ray-address 127.0.0.1:1: no Ray cluster answers there"):
        _probe("127.0.0.1:1")
    with pytest.raises(ParticlepredError, match="no Ray cluster answers"):
        _probe("ray://127.0.0.1:1")


def test_the_progress_bar_counts_shards_and_windows(capsys):
    with Runner(Engine(progress=True)) as run:
        run.map(len, ["abc", "de"], label="particlepred test", count=lambda n: n)
    err = capsys.readouterr().err
    assert err.endswith("\rparticlepred test: 2/2 recordings, 5 windows\n")
    bar = Progress("x", 1)  # not a terminal: nothing
    bar.advance(3)
    bar.close()
    assert capsys.readouterr().err == ""


SC = ("scenes", "--data-dir", DATA, "--files", "033")
ENGINE_CASES = {  # name: (argv, the flag its line must name)
    "workers-zero": (_args(*EV, "--files", "033", "--workers", "0", "--json", O("r.json")), "--workers"),
    "workers-negative": (_args(*EV, "--files", "033", "--workers", "-2", "--json", O("r.json")), "--workers"),
    "workers-float": (_args(*EV, "--files", "033", "--workers", "1.5", "--json", O("r.json")), "--workers"),
    "workers-huge": (_args(*EV, "--files", "033", "--workers", "100000", "--json", O("r.json")), "--workers"),
    "workers-empty": (_args(*EV, "--files", "033", "--workers", "", "--json", O("r.json")), "--workers"),
    "engine-unknown": (_args(*EV, "--files", "033", "--engine", "dask", "--json", O("r.json")), "--engine"),
    "ray-address-without-engine-ray": (_args(*EV, "--files", "033", "--ray-address", "auto", "--json", O("r.json")),
                                       "--ray-address"),
    "ray-address-empty": (_args(*EV, "--files", "033", "--engine", "ray", "--ray-address", " ", "--json", O("r.json")),
                          "--ray-address"),
    "cache-dir-is-a-file": (_args(*EV, "--files", "033", "--cache-dir", DATA / "README.md", "--json", O("r.json")),
                            "--cache-dir"),
    "cache-dir-empty": (_args(*EV, "--files", "033", "--cache-dir", "", "--json", O("r.json")), "--cache-dir"),
    "predict-workers-zero": (_args(*PR, "--files", "033", "--horizon", "1", "--workers", "0", "--out", O("x.csv")),
                             "--workers"),
    "predict-ray-address-without-engine-ray": (_args(*PR, "--files", "033", "--horizon", "1", "--ray-address", "auto",
                                                     "--out", O("x.csv")), "--ray-address"),
    "scenes-workers-letters": (_args(*SC, "--workers", "two", "--out", O("s.npz")), "--workers"),
    "scenes-engine-empty": (_args(*SC, "--engine", "", "--out", O("s.npz")), "--engine"),
    "fit-irl-workers-zero": (_args("fit-irl", "--data-dir", DATA, "--files", "033-034", "--workers", "0",
                                   "--out", O("c.json")), "--workers"),
    "fit-irl-cache-dir-is-a-file": (_args("fit-irl", "--data-dir", DATA, "--files", "033-034", "--cache-dir",
                                          DATA / "README.md", "--out", O("c.json")), "--cache-dir"),
}


@pytest.mark.parametrize("name", ENGINE_CASES)
def test_a_bad_engine_argument_is_refused_in_one_line(name, tmp_path, monkeypatch, capsys):
    """Exit 2, one line naming the flag, no traceback, nothing written (``test_hostile_cli.refuse``)."""
    build, flag = ENGINE_CASES[name]
    ws = WS(tmp_path)
    assert flag in refuse(ws, build(ws), monkeypatch, capsys)
