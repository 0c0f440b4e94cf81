"""The INTERPRET submission format, its metrics, and ``particlepred predict`` on a real recording."""

import csv
import json

import numpy as np
import pytest

from particlepred.cli import main
from particlepred.errors import DataError
from particlepred.evaluation.interpret import (COLUMNS, case_metrics, lon_threshold, miss, read_csv, score_csv,
                                               select_modes, to_10hz)
from particlepred.io import read_tracks
from particlepred.resources import data_dir

REC = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv"


def test_the_longitudinal_threshold_follows_the_challenge():
    assert lon_threshold(0.0) == 1.0 and lon_threshold(1.4) == 1.0
    assert lon_threshold(11.0) == 2.0 and lon_threshold(30.0) == 2.0
    assert lon_threshold(6.2) == pytest.approx(1.5)


def test_a_miss_is_judged_in_the_final_heading_frame():
    heading = np.pi / 2  # driving north: longitudinal is y, lateral is x
    gt = np.array([10.0, 20.0])
    assert not miss(np.array([[10.0, 21.5]]), gt, heading, 11.0)  # 1.5 m ahead at 11 m/s: within 2 m
    assert miss(np.array([[10.0, 21.5]]), gt, heading, 0.5)  # the same at walking pace: beyond 1 m
    assert miss(np.array([[11.2, 20.0]]), gt, heading, 11.0)  # 1.2 m to the side: beyond 1 m at any speed
    assert not miss(np.array([[11.2, 20.0], [10.5, 19.5]]), gt, heading, 0.5)  # one modality suffices


def test_case_metrics_take_the_best_modality_for_each():
    gt = np.zeros((4, 2))
    modes = np.stack([np.full((4, 2), 3.0), np.zeros((4, 2))])
    modes[1, -1] = [0.0, 0.5]
    ade, fde, m = case_metrics(modes, gt, 0.0, 5.0)
    assert ade == pytest.approx(0.125) and fde == pytest.approx(0.5) and not m


def test_modes_are_ordered_by_weight_and_repeat_when_too_few_are_distinct():
    rng = np.random.default_rng(1)
    trajs = np.concatenate([np.zeros((50, 3, 2)), np.full((30, 3, 2), 4.0), np.full((20, 3, 2), -4.0)])
    trajs = trajs + 0.01 * rng.standard_normal(trajs.shape)
    modes, probs = select_modes(trajs, np.ones(len(trajs)), np.random.default_rng(0))
    assert modes.shape == (6, 3, 2) and np.isfinite(modes).all()
    assert probs.sum() == pytest.approx(1.0) and (np.diff(probs) <= 1e-12).all()
    assert abs(modes[0, -1, 0]) < 0.1  # the heaviest cluster first
    two = np.concatenate([np.zeros((5, 3, 2)), np.ones((3, 3, 2))])
    modes, probs = select_modes(two, np.ones(8), np.random.default_rng(0))
    assert modes.shape == (6, 3, 2) and probs.tolist()[:2] == [0.625, 0.375] and probs[2:].sum() == 0
    assert (modes[2:] == modes[0]).all()
    again = select_modes(trajs, np.ones(len(trajs)), np.random.default_rng(0))[0]
    assert np.array_equal(again, select_modes(trajs, np.ones(len(trajs)), np.random.default_rng(0))[0])


def test_ten_hz_frames_interpolate_between_the_five_hz_steps():
    traj = np.array([[[2.0, 2.0], [4.0, 6.0]]])
    out = to_10hz(traj, np.zeros((1, 2)))
    assert out.shape == (1, 4, 2) and out[0].tolist() == [[1.0, 1.0], [2.0, 2.0], [3.0, 4.0], [4.0, 6.0]]


def _independent_score(path, rec):
    """The challenge's metrics recomputed here from the CSV with nothing but csv and numpy."""
    cases = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            cases.setdefault((r["recording"], r["case_id"]), []).append(r)
    ade, fde, mr = [], [], []
    for rows in cases.values():
        tr = rec.tracks[int(rows[0]["track_id"])]
        at = {int(f): i for i, f in enumerate(tr.frame)}
        gt = np.array([tr.xy[at[int(r["frame_id"])]] for r in rows])
        pr = np.array([[[float(r[f"x{k}"]), float(r[f"y{k}"])] for r in rows] for k in range(1, 7)])
        e = np.linalg.norm(pr - gt[None], axis=-1)
        ade.append(e.mean(1).min())
        fde.append(e[:, -1].min())
        j = at[int(rows[-1]["frame_id"])]
        v, h = np.linalg.norm(tr.vxy[j]), tr.psi[j]
        lon_thr = 1.0 if v < 1.4 else (2.0 if v >= 11 else 1.0 + (v - 1.4) / 9.6)
        d = pr[:, -1] - gt[-1]
        lon = np.abs(d @ np.array([np.cos(h), np.sin(h)]))
        lat = np.abs(d @ np.array([-np.sin(h), np.cos(h)]))
        mr.append(not ((lon <= lon_thr) & (lat <= 1.0)).any())
    return {"minADE": np.mean(ade), "minFDE": np.mean(fde), "MR": np.mean(mr), "n_cases": len(cases)}


@pytest.fixture(scope="module")
def submission(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("interpret")
    out, js = tmp / "sub.csv", tmp / "score.json"
    rc = main(["predict", "--data-dir", str(data_dir()), "--files", "033", "--horizon", "1", "--conditional",
               "--n-particles", "100", "--pair-stride", "4", "--out", str(out), "--json", str(js)])
    assert rc == 0
    return out, json.loads(js.read_text())


def test_predict_writes_one_row_per_case_target_and_frame(submission):
    out, score = submission
    with open(out, newline="") as fh:
        rd = csv.DictReader(fh)
        assert rd.fieldnames == COLUMNS
        rows = list(rd)
    cases = {}
    for r in rows:
        cases.setdefault((r["recording"], int(r["case_id"])), []).append(r)
    assert len(cases) == score["n_cases"] > 0
    rec = read_tracks(REC)
    for (name, _), rs in cases.items():
        assert name == "vehicle_tracks_033" and len(rs) == 10  # 1 s at the recording's 10 Hz
        frames = np.array([int(r["frame_id"]) for r in rs])
        assert (np.diff(frames) == 1).all()
        tr = rec.tracks[int(rs[0]["track_id"])]
        assert set(frames) <= set(tr.frame.tolist()) and frames[0] - 1 in set(tr.frame.tolist())
        assert all(int(r["timestamp_ms"]) == 100 * int(r["frame_id"]) for r in rs)
        assert np.isfinite([float(r[c]) for r in rs for c in COLUMNS[6:]]).all()
        assert len({r["ego_id"] for r in rs}) == 1 and rs[0]["ego_id"] != rs[0]["track_id"]


def test_the_score_matches_an_independent_computation_from_the_csv(submission):
    out, score = submission
    mine = _independent_score(out, read_tracks(REC))
    for k in ("minADE", "minFDE", "MR"):
        assert abs(score["methods"]["particlepred"][k] - mine[k]) < 1e-3, k
    assert score_csv(out, {"vehicle_tracks_033": read_tracks(REC)})["n_cases"] == mine["n_cases"]
    assert set(score["methods"]) == {"particlepred", "cvae", "kf_ca", "cv"}
    assert score["by_scenario"]["DR_USA_Roundabout_FT"]["cv"] == score["methods"]["cv"]
    # on real traffic the conditioned filter beats constant velocity by far
    assert score["methods"]["particlepred"]["minFDE"] < 0.5 * score["methods"]["cv"]["minFDE"]


def test_ratio_fixes_the_filter_s_r_and_is_recorded(submission, tmp_path):
    _, adaptive = submission
    assert adaptive["ratio"] == "adaptive"  # the 1 s default (evaluation/predict.py: RATIO)
    out, js = tmp_path / "fixed.csv", tmp_path / "fixed.json"
    assert main(["predict", "--data-dir", str(data_dir()), "--files", "033", "--horizon", "1", "--conditional",
                 "--n-particles", "100", "--pair-stride", "4", "--ratio", "1", "--out", str(out), "--json", str(js)]) == 0
    fixed = json.loads(js.read_text())
    assert fixed["ratio"] == 1.0 and fixed["n_cases"] == adaptive["n_cases"]
    # half the set is rational draws at r = 1, so the filter's modalities move; the others do not
    assert fixed["methods"]["particlepred"] != adaptive["methods"]["particlepred"]
    assert fixed["methods"]["cvae"] == adaptive["methods"]["cvae"]


def test_a_malformed_submission_is_named_in_one_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("recording,case_id\nx,1\n")
    with pytest.raises(DataError, match="columns must be") as err:
        read_csv(bad)
    assert "\n" not in str(err.value)
    nan = tmp_path / "nan.csv"
    nan.write_text(",".join(COLUMNS) + "\n" + ",".join(["vehicle_tracks_033", "0", "1", "2", "200", "3"] + ["nan"] * 12) + "\n")
    with pytest.raises(DataError, match="not finite"):
        read_csv(nan)


def test_predict_refuses_a_submission_that_is_not_csv(tmp_path, capsys):
    assert main(["predict", "--data-dir", str(data_dir()), "--files", "033", "--out", str(tmp_path / "x.txt")]) == 2
    assert "must be a .csv" in capsys.readouterr().err and not (tmp_path / "x.txt").exists()
