"""The ego-signal diagnostic: its regression detects a planted dependence, its ego features are
the ones of the ego it is given, and the command keeps the split by recording."""

import json

import numpy as np
import pytest

from particlepred.cli import main
from particlepred.errors import DataError
from particlepred.experiments.ego_signal import EGO, OWN, _ego, _own, deviations, ego_signal, heldout_r2
from particlepred.planning.features import rollout
from particlepred.planning.mpc import path_xy
from particlepred.planning.irl import CostModel
from particlepred.resources import data_dir, models_dir
from particlepred.scenes.build import build_scenes
from particlepred.scenes.selection import Criteria

FT = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT"


@pytest.fixture(scope="module")
def two(ft_routes):
    sets = [build_scenes([str(FT / f"vehicle_tracks_{k}.csv")], ft_routes, Criteria(n_future=5)) for k in ("033", "034")]
    return ft_routes, sets


def test_heldout_r2_sees_a_planted_signal_and_not_a_shuffled_one():
    rng = np.random.default_rng(0)
    own, ego = rng.normal(size=(600, 3)), rng.normal(size=(600, 2))
    y = np.column_stack([own[:, 0] + 2.0 * ego[:, 1], own[:, 1]]) + 0.1 * rng.normal(size=(600, 2))
    tr, te = slice(0, 400), slice(400, None)
    r_own = heldout_r2(own[tr], y[tr], own[te], y[te])
    r_ego = heldout_r2(np.hstack([own, ego])[tr], y[tr], np.hstack([own, ego])[te], y[te])
    shuf = ego[rng.permutation(600)]
    r_shuf = heldout_r2(np.hstack([own, shuf])[tr], y[tr], np.hstack([own, shuf])[te], y[te])
    assert r_ego[0] > 0.99 and r_own[0] < 0.3 and r_shuf[0] < 0.3  # the ego explains column 0
    assert abs(r_ego[1] - r_own[1]) < 0.01  # and adds nothing to column 1


def test_heldout_r2_scores_against_the_training_mean():
    # a perfect fit of x, but the held-out set is shifted by c: against the training mean its
    # R² is 1 − c² / (var f + c²), not the 1 − c² / var f a test-set baseline would give
    x = np.linspace(0.0, 1.0, 50)[:, None]
    f, c = 3.0 * x, 0.5
    r2 = heldout_r2(x, f, x, f + c)[0]
    assert r2 == pytest.approx(1.0 - c**2 / (f.var() + c**2))


def test_deviations_are_the_recorded_futures_offset_from_the_nominal(two):
    rs, (a, _) = two
    cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
    P, U = cost.problems(a, rs, windows=np.arange(0, a.n_windows, 50))
    dev = deviations(P, U)
    for p, u, row in zip(P, U, dev):
        _, s, d = rollout(u, p)
        assert row == pytest.approx([s[-1] - p.s_nom[-1], d[-1] - p.d_nom[-1]], abs=1e-9)


def test_ego_features_follow_the_ego_they_are_given(two):
    rs, (a, _) = two
    cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
    P, _ = cost.problems(a, rs, windows=np.arange(0, a.n_windows, 50), demos=False)
    ego = np.array([p.ego_xy for p in P])
    np.testing.assert_array_equal(_ego(P, ego), _ego(P, ego.copy()))
    far = _ego(P, ego + 500.0)  # egos moved 500 m away: never near, ahead or behind
    assert far.shape == (len(P), len(EGO)) and np.all(far[:, :5] < 1e-12)
    np.testing.assert_allclose(far[:, 5], _ego(P, ego)[:, 5])  # the same speed
    i_ahead, i_close, i_behind = EGO.index("ahead"), EGO.index("ahead_close"), EGO.index("behind")
    ahead = np.array([path_xy(p, p.s_nom + 10.0, p.d_nom) for p in P])  # 10 m ahead on the pred's own path
    behind = np.array([path_xy(p, p.s_nom - 10.0, p.d_nom) for p in P])
    fa, fb = _ego(P, ahead), _ego(P, behind)
    assert np.all(fa[:, i_ahead] == 1.0) and np.all(fa[:, i_behind] == 0.0)
    np.testing.assert_allclose(fa[:, i_close], np.exp(-1.0), atol=0.05)  # exp(−10 m / 10 m), to the vertex spacing
    assert np.all(fb[:, i_behind] == 1.0) and np.all(fb[:, i_ahead] == 0.0)


def test_own_curvature_is_the_paths(two):
    rs, (a, _) = two
    cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
    w = np.arange(0, a.n_windows, 25)
    P, _ = cost.problems(a, rs, windows=w, demos=False)
    kap = _own(P)[:, OWN.index("kappa")]
    ref = [rs.paths[int(r)].curvature_at(p.s0) for r, p in zip(a.arrays["pred_route"][w], P)]
    np.testing.assert_allclose(kap, ref, atol=0.02)


def test_ego_signal_table_on_the_embedded_recordings(two):
    rs, (a, b) = two
    cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
    out = ego_signal(cost, a, b, rs, seed=1, n_shuffles=3, n_boot=200)
    r = out["r2"]
    assert set(r) == {"own", "own_ego", "own_shuffled_ego"}
    assert all(np.isfinite([v["s"], v["d"]]).all() for v in r.values())
    assert r["own_shuffled_ego"]["s"] != r["own_ego"]["s"] and r["own_shuffled_ego"]["s_std"] > 0  # egos were moved
    for c in ("s", "d"):
        g = out["gain_ego"][c]
        assert g["mean"] == pytest.approx(r["own_ego"][c] - r["own"][c])
        assert g["ci95"][0] <= g["ci95"][1]
    assert out["n_heldout_pairs"] == len(np.unique(b.pair_keys(), axis=0)) and out["horizon_s"] == 1.0
    assert ego_signal(cost, a, b, rs, seed=1, n_shuffles=3, n_boot=200) == out  # seeded


def test_ego_signal_refuses_scenes_without_the_costs_future(two):
    rs, (a, b) = two
    with pytest.raises(DataError, match="15-step future"):
        ego_signal(CostModel.load(models_dir() / "irl-ft-3s" / "cost.json"), a, b, rs)


def test_the_command_writes_its_table_and_refuses_a_split_within_a_recording(tmp_path, capsys):
    js = tmp_path / "e.json"
    assert main(["ego-signal", "--data-dir", str(data_dir()), "--files", "033", "--heldout-files", "034",
                 "--shuffles", "2", "--json", str(js)]) == 0
    out = json.loads(js.read_text())
    assert out["train_files"] == ["vehicle_tracks_033"] and out["heldout_files"] == ["vehicle_tracks_034"]
    assert main(["ego-signal", "--data-dir", str(data_dir()), "--files", "033-034", "--heldout-files", "034"]) == 2
    assert "share vehicle_tracks_034" in capsys.readouterr().err
