"""The console command: contracts and one-line errors (no tracebacks)."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import hand_made
from particlepred.cli import main
from particlepred.resources import data_dir


def run(*args):
    return subprocess.run([sys.executable, "-m", "particlepred.cli", *args], capture_output=True, text=True)


def test_scenes_command_writes_npz_and_summary(tmp_path):
    out, js = tmp_path / "s.npz", tmp_path / "s.json"
    rc = main(["scenes", "--data-dir", str(data_dir()), "--scenario", "DR_USA_Roundabout_FT", "--files", "033",
               "--out", str(out), "--json", str(js)])
    assert rc == 0 and out.exists()
    s = json.loads(js.read_text())
    assert s["n_pairs"] == 23 and s["per_file"] == {"vehicle_tracks_033": 23}
    assert set(s["route_top1_accuracy"]) == {"ego", "pred"} and set(s["refpath_offset_m"]) == {"p50", "p95"}


def test_demo_writes_figure_and_summary(tmp_path):
    rc = main(["demo", "--out-dir", str(tmp_path), "--json", str(tmp_path / "again.json")])
    assert rc == 0
    assert (tmp_path / "again.json").read_text() == (tmp_path / "stream.json").read_text()
    assert (tmp_path / "scene.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["n_pairs"] == 81
    steps = json.loads((tmp_path / "stream.json").read_text())["steps"]
    assert len(steps) > 3 and all(0.0 <= s["rho_mean"] <= 1.0 for s in steps)
    assert (tmp_path / "rho.png").stat().st_size > 10_000


def test_demo_with_a_missing_model_is_one_line(tmp_path, capsys):
    assert main(["demo", "--out-dir", str(tmp_path), "--model", str(tmp_path / "nope")]) == 2
    assert "no such model" in capsys.readouterr().err


def _dataset_copy(tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(data_dir(), root)
    return root


@pytest.mark.parametrize(
    "damage, expected",
    [
        ("no_map", "DR_USA_Roundabout_FT.osm"),
        ("garbage_map", "DR_USA_Roundabout_FT.osm"),
        ("nan", "vehicle_tracks_033.csv"),
        ("bad_spec", "03x-"),
        ("missing_file", "vehicle_tracks_040"),
    ],
)
def test_bad_input_is_one_line_not_a_traceback(tmp_path, damage, expected):
    root = _dataset_copy(tmp_path)
    files = "033"
    osm = root / "maps" / "DR_USA_Roundabout_FT.osm"
    csv = root / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"
    if damage == "no_map":
        osm.unlink()
    elif damage == "garbage_map":
        osm.write_text("<osm><node id='1' lat=")
    elif damage == "nan":
        lines = csv.read_text().splitlines()
        parts = lines[5].split(",")
        parts[4] = "nan"
        lines[5] = ",".join(parts)
        csv.write_text("\n".join(lines) + "\n")
    elif damage == "bad_spec":
        files = "03x-"
    elif damage == "missing_file":
        files = "040"
    args = ["demo", "--data-dir", str(root), "--files", files, "--out-dir", str(tmp_path / "o")]
    if damage == "nan":
        args = ["scenes", "--data-dir", str(root), "--files", files, "--out", str(tmp_path / "x.npz")]
    r = run(*args)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], r.stderr
    assert not (tmp_path / "x.npz").exists()


def test_missing_route_set_says_how_to_build_one(tmp_path):
    r = run("scenes", "--data-dir", str(data_dir()), "--scenario", "DR_USA_Roundabout_FT", "--files", "033",
            "--routes", str(tmp_path / "none.npz"), "--out", str(tmp_path / "x.npz"))
    assert r.returncode == 2 and "particlepred refpaths" in r.stderr


def test_evaluate_json_contract(tmp_path):
    from particlepred.resources import models_dir

    js = tmp_path / "e.json"
    rc = main(["evaluate", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s"),
               "--json", str(js), "--n-samples", "20", "--figure", str(tmp_path / "f.png")])
    assert rc == 0 and (tmp_path / "f.png").exists()
    r = json.loads(js.read_text())
    assert r["horizon_s"] == 1.0 and r["n_windows"] == 249
    # the shipped model is calibrated, so the calibrated KF-CA Gaussian is scored beside it
    assert set(r["methods"]) == {"cvae", "cv", "kf_ca", "kf_ca_gauss"}
    base = {"rmse", "rmse_std", "min_ade", "min_fde", "collision_rate"}
    for name in ("cvae", "cv", "kf_ca"):
        m = r["methods"][name]
        assert set(m) == base | ({"worse_than_prior_rate", "worse_than_prior_threshold_m", "coverage90", "energy_score",
                                  "coverage90_by_situation"} if name == "cvae" else set())
        for key in ("rmse", "rmse_std"):
            assert set(m[key]) == {"ego", "pred"} and all(len(v) == 5 for v in m[key].values())
        assert set(m["min_ade"]) == {"ego", "pred"} and 0.0 <= m["collision_rate"] <= 1.0
    cv, kg = r["methods"]["cvae"], r["methods"]["kf_ca_gauss"]
    assert cv["worse_than_prior_threshold_m"] == 0.5
    for role in ("ego", "pred"):
        assert 0.0 <= cv["worse_than_prior_rate"][role] <= 1.0
        for m in (cv, kg):
            assert len(m["coverage90"][role]) == 5 and all(0.0 <= c <= 1.0 for c in m["coverage90"][role])
            assert len(m["energy_score"][role]) == 5 and all(e > 0 for e in m["energy_score"][role])
        # the energy score grows with the horizon for both (a proper score of a growing error)
        assert cv["energy_score"][role][-1] > cv["energy_score"][role][0]
        n = sum(v["n_windows"] for v in cv["coverage90_by_situation"][role].values())
        assert n == r["n_windows"]
    # a point method's minADE is the ADE of its single prediction: CV's is worse than the KF's,
    # and an average error never exceeds the RMSE at the last step of a growing error
    assert r["methods"]["cv"]["min_ade"]["pred"] > r["methods"]["kf_ca"]["min_ade"]["pred"]
    assert r["methods"]["kf_ca"]["min_ade"]["pred"] <= r["methods"]["kf_ca"]["rmse"]["pred"][-1]


def test_evaluate_with_the_filter_streams_pairs_and_scores_both_parts(tmp_path):
    from particlepred.resources import models_dir

    js = tmp_path / "e.json"
    rc = main(["evaluate", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s"),
               "--irl", str(models_dir() / "irl-ft" / "cost.json"), "--filter", "--filter-particles", "100",
               "--pair-stride", "6", "--n-samples", "10", "--json", str(js)])
    assert rc == 0
    r = json.loads(js.read_text())
    n = r["filter_streams"]["n_windows"]
    assert r["filter_streams"]["n_pairs"] == 4 and 4 <= n <= 249
    for name in ("filter", "filter_learned_only", "filter_null_rational"):
        m = r["methods"][name]
        assert len(m["rmse"]["pred"]) == 5 and 0 <= m["collision_rate"] <= 1
        assert m["min_ade"]["pred"] <= m["expected_ade"] + 1e-12  # the best of 6 beats the average
        assert np.isfinite(m["log_evidence_per_step"]) and m["energy_score"] > 0
        assert len(m["coverage90"]) == 5 and all(0 <= c <= 1 for c in m["coverage90"])
        assert m["interacting"]["n_windows"] <= m["n_windows"] == n
    assert r["methods"]["filter_learned_only"]["rho_mean"] == 0.0 and 0 < r["methods"]["filter"]["rho_mean"] < 1
    gain = r["filter_streams"]["evidence_gain"]["filter_learned_only"]
    assert gain["ci95"][0] <= gain["mean"] <= gain["ci95"][1]
    assert main(["evaluate", "--data-dir", str(data_dir()), "--files", "033", "--model",
                 str(models_dir() / "cvae-ft-1s"), "--filter"]) == 2  # needs --irl
    assert main(["evaluate", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s"),
                 "--irl", str(models_dir() / "irl-ft" / "cost.json"), "--filter", "--obs-sigma", "inf"]) == 2


def test_evaluate_refuses_a_horizon_the_model_was_not_trained_for(tmp_path):
    from particlepred.resources import models_dir

    r = run("evaluate", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-3s"),
            "--horizon", "1", "--json", str(tmp_path / "e.json"))
    assert r.returncode == 2 and "predicts 3 s" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("args", [
    ["evaluate", "--n-samples", "0"], ["evaluate", "--seed", "-1"], ["train", "--epochs", "0"],
    ["fit-irl", "--stride", "0"], ["evaluate", "--entrance", "99999"], ["train", "--exclude-entrance", "5"],
    ["train", "--noise-aware"], ["train", "--copies", "2"], ["train", "--copies", "0"],
    ["evaluate", "--filter-particles", "10000000"], ["evaluate", "--seed", str(2**64)],
    ["evaluate", "--figure", "out.txt"], ["train", "--epochs", "10000000"],
])
def test_bad_arguments_exit_2_without_traceback(tmp_path, args):
    from particlepred.resources import models_dir

    base = {"evaluate": ["--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s")],
            "train": ["--data-dir", str(data_dir()), "--files", "033-034", "--out", str(tmp_path / "m")],
            "fit-irl": ["--data-dir", str(data_dir()), "--files", "033-034", "--out", str(tmp_path / "c.json")]}
    r = run(args[0], *base[args[0]], *args[1:])
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.strip()


def test_calibrate_writes_beside_the_weights_and_refuses_training_recordings(tmp_path):
    """``calibrate`` on recordings the model never fitted writes calibration.json into the
    folder (then ``evaluate`` scores the calibrated KF-CA Gaussian too); on its own training
    recordings it refuses in one line and writes nothing."""
    import shutil

    from particlepred.resources import models_dir

    folder = tmp_path / "m"
    shutil.copytree(models_dir() / "cvae-ft-1s", folder)
    hand_made(folder)  # edited below by hand (train_files)
    (folder / "calibration.json").unlink()
    r = run("evaluate", "--data-dir", str(data_dir()), "--files", "033", "--model", str(folder), "--n-samples", "10",
            "--json", str(tmp_path / "e.json"))
    assert r.returncode == 0 and "kf_ca_gauss" not in json.loads((tmp_path / "e.json").read_text())["methods"]
    cfg = json.loads((folder / "config.json").read_text())
    cfg["train_files"] = cfg["train_files"] + ["vehicle_tracks_034"]  # as if it had trained on 034
    (folder / "config.json").write_text(json.dumps(cfg))
    r = run("calibrate", "--data-dir", str(data_dir()), "--files", "034", "--model", str(folder))
    assert r.returncode == 2 and "vehicle_tracks_034 trained" in r.stderr and "Traceback" not in r.stderr
    assert not (folder / "calibration.json").exists()
    r = run("calibrate", "--data-dir", str(data_dir()), "--files", "033", "--model", str(folder), "--n-samples", "20")
    assert r.returncode == 0 and (folder / "calibration.json").exists()
    r = run("evaluate", "--data-dir", str(data_dir()), "--files", "033", "--model", str(folder), "--n-samples", "10",
            "--json", str(tmp_path / "e.json"))
    assert r.returncode == 0 and "kf_ca_gauss" in json.loads((tmp_path / "e.json").read_text())["methods"]


def test_evaluate_defaults_to_the_shipped_model_of_its_horizon(tmp_path):
    js = tmp_path / "e.json"
    assert main(["evaluate", "--data-dir", str(data_dir()), "--files", "033", "--n-samples", "10", "--json", str(js)]) == 0
    out = json.loads(js.read_text())
    assert out["model"].endswith("cvae-ft-1s") and out["horizon_s"] == 1.0


def test_train_and_fit_irl_require_files(tmp_path):
    for cmd in ("train", "fit-irl"):
        r = run(cmd, "--data-dir", str(data_dir()), "--out", str(tmp_path / "x"))
        assert r.returncode == 2 and "--files" in r.stderr


def test_json_to_a_directory_is_one_line(tmp_path):
    r = run("scenes", "--data-dir", str(data_dir()), "--files", "033", "--out", str(tmp_path / "s.npz"),
            "--json", str(tmp_path))
    assert r.returncode == 2 and "is a directory" in r.stderr and "Traceback" not in r.stderr


def test_stream_json_contract(tmp_path):
    from particlepred.resources import models_dir

    js = tmp_path / "s.json"
    rc = main(["stream", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s"),
               "--irl", str(models_dir() / "irl-ft" / "cost.json"), "--n-particles", "100", "--json", str(js),
               "--figure", str(tmp_path / "rho.png")])
    assert rc == 0 and (tmp_path / "rho.png").exists()
    steps = json.loads(js.read_text())["steps"]
    assert len(steps) > 3
    for s in steps:
        assert {"t", "rho_mean", "rho_ci90", "p_rational_now", "r", "n_s", "n_opt", "ess", "collision_rate"} <= set(s)
        lo, hi = s["rho_ci90"]
        # an equal-tailed interval need not hold the mean of a skewed posterior: the fitted 1 s
        # prior, a Beta of mean 0.002 with a + b = 0.5, has its 95 % quantile below 1e-22
        assert 0 <= lo <= hi <= 1 and 0 <= s["rho_mean"] <= 1 and s["r"] >= 0 and s["ess"] > 0
        assert 0 <= s["p_rational_now"] <= 1 and "follows" not in s
    assert [s["t"] for s in steps] == sorted(s["t"] for s in steps)


def test_stream_closed_loop_tells_the_hypotheses_apart(tmp_path):
    """--pred-follows: the observations are drawn from one hypothesis of the filter's own last
    prediction; the current mode's probability must end on that hypothesis' side, and each
    step names what generated the observation it assimilated.

    The clean-track model: there the two hypotheses' 0.2 s densities are apart. With the
    default noise-aware model they overlap so much on these smoothed tracks that the mode needs
    about 14 rational steps to notice (docs/experiments.md, "Identifiability")."""
    from particlepred.resources import models_dir

    base = ["stream", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s-clean"),
            "--irl", str(models_dir() / "irl-ft" / "cost.json"), "--n-particles", "200"]
    last = {}
    for follows in ("rational", "learned", "switch"):
        js = tmp_path / f"{follows}.json"
        assert main(base + ["--pred-follows", follows, "--switch-every", "5", "--json", str(js)]) == 0
        out = json.loads(js.read_text())
        steps = out["steps"]
        assert out["pred_follows"] == follows and steps[0]["follows"] is None
        if follows == "switch":
            assert [s["follows"] for s in steps[1:11]] == ["rational"] * 5 + ["learned"] * 5
        else:
            assert all(s["follows"] == follows for s in steps[1:])
        last[follows] = np.mean([s["p_rational_now"] for s in steps[5:]])
    # the switching rate bounds how sure the mode gets; the fitted propensity is small (rho0 = 0.01)
    assert last["rational"] > 0.6 and last["learned"] < 0.05


def test_stream_separation_leaves_the_stream_as_it_was(tmp_path):
    """--separation N: each step after the first carries the log-likelihood ratios of N draws from
    each hypothesis of the prediction it was scored under; its own generator leaves the stream's
    numbers bit for bit as without it. Under the clean-track model the hypotheses are apart:
    a draw's own density wins more often than not."""
    from particlepred.resources import models_dir

    base = ["stream", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s-clean"),
            "--irl", str(models_dir() / "irl-ft" / "cost.json"), "--n-particles", "100", "--pred-follows", "rational"]
    runs = {}
    for sep in ("0", "300"):
        js = tmp_path / f"s{sep}.json"
        assert main(base + ["--separation", sep, "--json", str(js)]) == 0
        runs[sep] = json.loads(js.read_text())["steps"]
    plain, with_sep = runs["0"], runs["300"]
    assert all("separation" not in s for s in plain) and "separation" not in with_sep[0]
    assert all("separation" in s for s in with_sep[1:])
    for a, b in zip(plain, with_sep):
        assert a["log_l"] == b["log_l"] and a["p_rational_now"] == b["p_rational_now"]
    for h in ("rational", "learned"):
        q = [s["separation"][h] for s in with_sep[1:]]
        assert all(x["q10"] <= x["median"] <= x["q90"] and 0 <= x["p_own_wins"] <= 1 for x in q)
        assert np.mean([x["p_own_wins"] for x in q]) > 0.5
    assert main(base + ["--separation", "-1"]) == 2


def test_evaluate_under_tracker_noise_and_its_refusals(tmp_path):
    from particlepred.resources import models_dir

    js = tmp_path / "e.json"
    base = ["evaluate", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s"),
            "--n-samples", "10"]
    assert main(base + ["--tracker-noise", "0.1", "--json", str(js)]) == 0
    r = json.loads(js.read_text())
    assert r["tracker_noise_m"] == 0.1 and r["n_windows"] == 249
    assert r["methods"]["kf_ca"]["rmse"]["pred"][-1] > 1.0  # the clean-tuned KF breaks under 10 cm of noise
    assert main(base + ["--tracker-noise", "-0.1"]) == 2
    assert main(base + ["--tracker-noise", "0.1", "--card"]) == 2


def test_train_with_tracker_noise_and_its_bad_value(tmp_path):
    out = tmp_path / "m"
    rc = main(["train", "--data-dir", str(data_dir()), "--files", "033,034", "--out", str(out), "--epochs", "2",
               "--no-surr", "--tracker-noise", "0.1", "--quiet"])
    assert rc == 0 and json.loads((out / "config.json").read_text())["tracker_noise_m"] == 0.1
    assert "tracker noise" in (out / "README.md").read_text()
    assert main(["train", "--data-dir", str(data_dir()), "--files", "033,034", "--out", str(out), "--epochs", "2",
                 "--tracker-noise", "-1"]) == 2


def test_stream_options_change_how_rho_moves(tmp_path):
    from particlepred.resources import models_dir

    base = ["stream", "--data-dir", str(data_dir()), "--files", "033", "--model", str(models_dir() / "cvae-ft-1s"),
            "--irl", str(models_dir() / "irl-ft" / "cost.json"), "--n-particles", "100"]
    gaps, outs = {}, {}
    for sigma in ("0.005", "0.3"):
        js = tmp_path / f"s{sigma}.json"
        assert main(base + ["--obs-sigma", sigma, "--rho0", "0.3", "--switch-rate", "1.0", "--json", str(js)]) == 0
        out = outs[sigma] = json.loads(js.read_text())
        assert out["obs_sigma_m"] == float(sigma) and out["weighting"] == "mixture"
        assert out["rho0"] == 0.3 and out["switch_rate"] == 1.0
        assert out["steps"][0]["rho_mean"] == pytest.approx(0.3, abs=0.01)  # the prior's mean before any evidence
        gaps[sigma] = np.mean([abs(s["log_l"][0] - s["log_l"][1]) for s in out["steps"][1:]])
    assert gaps["0.3"] < gaps["0.005"]  # a wide observation noise tells the hypotheses apart less
    assert main(base + ["--forgetting", "1.5"]) == 2
    assert main(base + ["--rho0", "1.0"]) == 2 and main(base + ["--switch-rate", "0.01"]) == 2
    assert main(base + ["--obs-sigma", "-1"]) == 2 and main(base + ["--obs-sigma", "inf"]) == 2


def test_commands_refuse_a_cost_of_another_horizon(capsys):
    from particlepred.resources import models_dir

    for cmd in (["stream", "--files", "033"], ["fit-regime", "--files", "033", "--out", "x.json"]):
        rc = main([cmd[0], "--data-dir", str(data_dir()), *cmd[1:], "--model", str(models_dir() / "cvae-ft-1s"),
                   "--irl", str(models_dir() / "irl-ft-3s" / "cost.json")])
        assert rc == 2 and "the cost plans 3 s" in capsys.readouterr().err


def test_an_interrupt_exits_130_in_one_line_and_leaves_no_output(tmp_path, monkeypatch, capsys):
    """Ctrl-C (KeyboardInterrupt) mid-command: exit 130, one line, and the output file that was
    being written is not left behind (atomic writes). The interrupt is raised inside the write,
    deterministically; a real SIGINT's timing decides where it lands (numba's compiler
    callbacks swallow one), so it is not used here."""
    import particlepred.scenes.dataset as dataset

    out = tmp_path / "s.npz"

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(dataset.np, "savez_compressed", interrupted)
    rc = main(["scenes", "--data-dir", str(data_dir()), "--files", "033", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 130 and err.strip().splitlines() == ["particlepred scenes: interrupted"]
    assert not out.exists() and not list(tmp_path.glob(".tmp-*"))
