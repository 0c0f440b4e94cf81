"""The surroundings check: its features read the surrounding vehicles where they are, its
targets are the deviation from the model's own prior, and the table has the ego check's layout."""

import json

import numpy as np
import pytest

from particlepred.cli import main
from particlepred.errors import DataError
from particlepred.experiments.ego_signal import gain_interval, shuffled_r2
from particlepred.experiments.surroundings_signal import (OWN, ROLES, SURR, own_features, surroundings_features,
                                                          surroundings_signal, targets)
from particlepred.learning.features import kf_prior
from particlepred.learning.predictor import CVAEPredictor
from particlepred.resources import data_dir, models_dir
from particlepred.scenes.build import build_scenes
from particlepred.scenes.dataset import SceneSet
from particlepred.scenes.selection import Criteria

FT = data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT"


@pytest.fixture(scope="module")
def two(ft_routes):
    return [build_scenes([str(FT / f"vehicle_tracks_{k}.csv")], ft_routes, Criteria(n_future=5)) for k in ("033", "034")]


@pytest.fixture(scope="module")
def model():
    return CVAEPredictor.load(models_dir() / "cvae-ft-1s")


def test_one_vehicle_ahead_in_the_lane_is_read_as_such(two):
    sc = two[0].take(np.arange(3))
    a = {k: v.copy() for k, v in sc.arrays.items()}
    H, j = sc.n_hist, ROLES.index("ego")
    psi, pos = a["ego_psi"][:, H - 1], a["ego_xy"][:, H - 1]
    head = np.stack([np.cos(psi), np.sin(psi)], -1)
    a["surr_xy"][:] = np.nan
    a["surr_xy"][:, 0, H - 1] = pos + 10.0 * head  # 10 m straight ahead
    a["surr_xy"][:, 0, H - 2] = pos + 10.0 * head - 0.2 * 4.0 * head  # moving along at 4 m/s
    f = surroundings_features(SceneSet(a, sc.meta), j)
    speed = np.hypot(*a["ego_v"][:, H - 1].T)
    col = {k: f[:, i] for i, k in enumerate(SURR)}
    assert np.all(col["n_15m"] == 1) and np.all(col["n_30m"] == 1)
    np.testing.assert_allclose(col["near"], np.exp(-1.0))
    np.testing.assert_allclose(col["ahead_near"], np.exp(-1.0))
    np.testing.assert_allclose(col["ahead_closing"], speed - 4.0, atol=1e-9)
    assert np.all(col["left_near"] == 0) and np.all(col["right_near"] == 0)
    left = np.stack([-np.sin(psi), np.cos(psi)], -1)
    a["surr_xy"][:, 1, H - 1] = pos + 5.0 * left  # a second one 5 m to the left, level with it
    g = surroundings_features(SceneSet(a, sc.meta), j)
    col = {k: g[:, i] for i, k in enumerate(SURR)}
    np.testing.assert_allclose(col["left_near"], np.exp(-0.5))
    assert np.all(col["right_near"] == 0) and np.all(col["n_15m"] == 2)
    np.testing.assert_allclose(col["near"], np.exp(-0.5))  # now the nearest
    np.testing.assert_allclose(col["ahead_near"], np.exp(-1.0))  # still the one ahead
    a["surr_xy"][:, :2] = np.nan  # nobody around: every feature 0
    assert np.all(surroundings_features(SceneSet(a, sc.meta), j) == 0)


def test_own_features_put_the_other_vehicle_where_it_is(two):
    sc = two[0]
    a, H = sc.arrays, sc.n_hist
    for j, (me, other) in enumerate((("pred", "ego"), ("ego", "pred"))):
        f = own_features(sc, j)
        col = {k: f[:, i] for i, k in enumerate(OWN)}
        d = a[f"{other}_xy"][:, H - 1] - a[f"{me}_xy"][:, H - 1]
        psi = a[f"{me}_psi"][:, H - 1]
        np.testing.assert_allclose(col["other_along"], np.cos(psi) * d[:, 0] + np.sin(psi) * d[:, 1], atol=1e-12)
        np.testing.assert_allclose(col["other_across"], -np.sin(psi) * d[:, 0] + np.cos(psi) * d[:, 1], atol=1e-12)
        np.testing.assert_allclose(col["other_dist"], np.hypot(*d.T))
        np.testing.assert_allclose(col["centripetal"], col["speed"] * col["yaw_rate"])


def test_targets_are_the_deviation_from_the_models_prior_in_the_heading_frame(two, model):
    sc = two[0]
    H, F = sc.n_hist, model.n_future
    for j, role in enumerate(ROLES):
        y = targets(sc, j, F, model)
        prior = kf_prior(sc, j, F, model.kf, model.noise_prior, model.prior_max_curvature)[0][:, -1]
        dev = sc.arrays[f"{role}_xy"][:, H + F - 1] - prior
        psi = sc.arrays[f"{role}_psi"][:, H - 1]
        np.testing.assert_allclose(np.hypot(*y.T), np.hypot(*dev.T), atol=1e-12)  # a rotation
        np.testing.assert_allclose(y[:, 0], np.cos(psi) * dev[:, 0] + np.sin(psi) * dev[:, 1], atol=1e-12)
        np.testing.assert_allclose(y[:, 1], -np.sin(psi) * dev[:, 0] + np.cos(psi) * dev[:, 1], atol=1e-12)  # left +


def test_a_planted_signal_shows_in_the_gain_and_not_in_the_shuffles():
    rng = np.random.default_rng(4)
    base, extra = rng.normal(size=(800, 2)), rng.normal(size=(800, 3))
    y = np.column_stack([base[:, 0] + 3.0 * extra[:, 2], base[:, 1]]) + 0.1 * rng.normal(size=(800, 2))
    groups = np.repeat(np.arange(40), 10)  # 40 "pairs" of 10 windows in the test half
    tr, te = slice(0, 400), slice(400, None)
    lo, hi = gain_interval(base[tr], extra[tr], y[tr], base[te], extra[te], y[te], groups, rng, 300)
    assert lo[0] > 0.8 and abs(lo[1]) < 0.05 and abs(hi[1]) < 0.05  # column 0 gains ~0.9, column 1 nothing
    shuf = shuffled_r2(base[tr], y[tr], base[te], y[te], lambda k: extra[tr][k], lambda k: extra[te][k], rng, 5)
    assert shuf.shape == (5, 2) and np.all(shuf[:, 0] < 0.2)


def test_too_few_windows_name_the_role(two, model):
    with pytest.raises(DataError, match="too few pred windows"):
        surroundings_signal(model, two[0].take(np.arange(20)), two[1])


def test_surroundings_signal_table_is_seeded_and_consistent(two, model):
    out = surroundings_signal(model, two[0], two[1], seed=2, n_shuffles=3, n_boot=200)
    for role in ROLES:
        r, g = out[role]["r2"], out[role]["gain_surroundings"]
        for c in ("along", "across"):
            assert g[c]["mean"] == pytest.approx(r["own_surroundings"][c] - r["own"][c])
            assert g[c]["ci95"][0] <= g[c]["ci95"][1]
        assert r["own_shuffled_surroundings"]["along_std"] > 0
        assert out[role]["n_heldout_pairs"] == len(np.unique(two[1].pair_keys(), axis=0))
    assert surroundings_signal(model, two[0], two[1], seed=2, n_shuffles=3, n_boot=200) == out


def test_the_command_runs_and_keeps_the_split(tmp_path, capsys):
    js = tmp_path / "s.json"
    assert main(["surroundings-signal", "--data-dir", str(data_dir()), "--files", "033", "--heldout-files", "034",
                 "--shuffles", "2", "--json", str(js)]) == 0
    assert set(json.loads(js.read_text())) >= {"pred", "ego", "train_files", "heldout_files", "model"}
    assert main(["surroundings-signal", "--data-dir", str(data_dir()), "--files", "033", "--heldout-files", "033"]) == 2
    assert "share vehicle_tracks_033" in capsys.readouterr().err
