"""The learned linear prior of tracked histories: exact on motion it can represent, used at the
tracked levels only, saved and checked."""

import json

import numpy as np
import pytest
import torch

from conftest import hand_made
from particlepred.errors import DataError, ParticlepredError
from particlepred.kinematics import KFConfig, kf_ca
from particlepred.learning.features import NoisePrior, kf_prior
from particlepred.learning.linear_prior import LinearPrior, design, fit_linear_prior, n_design
from particlepred.learning.predictor import CVAEPredictor
from particlepred.learning.train import TrainConfig, train_cvae
from particlepred.scenes.build import build_scenes
from particlepred.scenes.dataset import SceneSet

NOISE = NoisePrior((0.0, 0.1), ((KFConfig(), KFConfig(q=0.3, r=0.2)), (KFConfig(), KFConfig(q=0.3, r=0.2))))


@pytest.fixture(scope="module")
def embedded(ft_files, ft_routes):
    return build_scenes(ft_files[:1], ft_routes), build_scenes(ft_files[1:], ft_routes)


def constant_acceleration(scenes, seed, std):
    """``scenes`` with every pred and ego track replaced by constant-acceleration motion of a random
    start, heading, speed and acceleration (velocities reported exactly), reported at ``std``."""
    rng = np.random.default_rng(seed)
    a = {k: np.array(v) for k, v in scenes.arrays.items()}
    W, T = a["ego_xy"].shape[:2]
    t = 0.2 * np.arange(T)[None, :, None]
    for role in ("pred", "ego"):
        p0 = rng.uniform(-50, 50, (W, 1, 2))
        head = rng.uniform(-np.pi, np.pi, W)
        v0 = (rng.uniform(2, 12, W)[:, None] * np.stack([np.cos(head), np.sin(head)], -1))[:, None]
        acc = rng.normal(0, 1.0, (W, 1, 2))
        a[f"{role}_xy"] = p0 + v0 * t + 0.5 * acc * t**2
        a[f"{role}_v"] = v0 + acc * t
        a[f"{role}_psi"] = np.arctan2(a[f"{role}_v"][..., 1], a[f"{role}_v"][..., 0])
        a[f"{role}_pos_std"] = np.full(W, std)
    return SceneSet(a, scenes.meta)


def many(scenes, copies):
    return SceneSet({k: np.concatenate([v] * copies) for k, v in scenes.arrays.items()}, scenes.meta)


def test_the_fit_is_exact_on_motion_linear_in_the_history(embedded):
    """Constant-acceleration motion is a linear function of the history in the last velocity's
    frame, so the map fitted on one set predicts another's future to rounding; the level's KF,
    which starts from a zero acceleration, does not."""
    tr = constant_acceleration(many(embedded[0], 3), 0, 0.1)
    va = constant_acceleration(embedded[1], 1, 0.1)
    lp = fit_linear_prior(tr, NOISE, 5)
    assert lp.weights.shape == (2, 2, n_design(tr.n_hist), 10) and lp.used == (False, True)
    H = va.n_hist
    for j, role in enumerate(("pred", "ego")):
        truth = va.arrays[f"{role}_xy"][:, H : H + 5]
        got, level = kf_prior(va, j, 5, None, NOISE, linear=lp)
        assert (level == 1).all()
        np.testing.assert_allclose(got, truth, atol=1e-6)
        assert np.abs(kf_prior(va, j, 5, None, NOISE)[0] - truth).max() > 0.1
        np.testing.assert_allclose(lp.predict(va, j, 3, level), truth[:, :3], atol=1e-6)
    with pytest.raises(ParticlepredError, match="fitted for 5 steps"):
        lp.predict(va, 0, 6, level)


def test_the_clean_level_keeps_its_kf_and_a_vehicle_at_rest_stays(embedded):
    """A free map on the recordings' smoothed tracks would learn their post-processing, so the
    clean level is never mapped; and with no constant in the design, rest maps to rest."""
    tr = constant_acceleration(many(embedded[0], 3), 0, 0.1)
    lp = fit_linear_prior(tr, NOISE, 5)
    clean = constant_acceleration(embedded[1], 2, 0.0)
    H = clean.n_hist
    for j, role in enumerate(("pred", "ego")):
        a = clean.arrays
        want = kf_ca(a[f"{role}_xy"][:, :H], a[f"{role}_v"][:, 0], 5, NOISE.kf[j][0])
        np.testing.assert_array_equal(kf_prior(clean, j, 5, None, NOISE, linear=lp)[0], want)
        assert np.isnan(lp.predict(clean, j, 5, np.zeros(clean.n_windows, int))).all()
    a = {k: np.array(v) for k, v in embedded[1].arrays.items()}
    a["pred_xy"][:, :H] = a["pred_xy"][:, H - 1 : H]  # parked where it is now
    a["pred_v"][:, :H] = 0.0
    a["pred_pos_std"] = np.full(len(a["pred_xy"]), 0.1)
    parked = SceneSet(a, embedded[1].meta)
    np.testing.assert_allclose(lp.predict(parked, 0, 5, np.ones(parked.n_windows, int)),
                               np.repeat(a["pred_xy"][:, H - 1 : H], 5, 1), atol=1e-12)


def test_design_rows_do_not_depend_on_where_or_which_way_the_vehicle_drives(embedded):
    """The rows are read in the frame of the last velocity, relative to the current position:
    a scene moved and turned as a whole gives the same rows."""
    sc = embedded[1]
    X, _, _ = design(sc, "pred")
    a = {k: np.array(v) for k, v in sc.arrays.items()}
    c, s = np.cos(0.7), np.sin(0.7)
    Rm = np.array([[c, -s], [s, c]])
    a["pred_xy"] = a["pred_xy"] @ Rm.T + np.array([100.0, -40.0])
    a["pred_v"] = a["pred_v"] @ Rm.T
    a["pred_psi"] = a["pred_psi"] + 0.7
    X2, _, _ = design(SceneSet(a, sc.meta), "pred")
    np.testing.assert_allclose(X2, X, atol=1e-9)


def test_each_tracked_level_gets_its_own_map_and_a_rare_one_the_nearest(embedded):
    from particlepred.learning.augment import tracked_histories

    tr = many(embedded[0], 3)
    rng = np.random.default_rng(0)
    trt = SceneSet.concat([tr, tracked_histories(tr, 0.15, rng, exact=True), tracked_histories(tr, 0.05, rng, exact=True)])
    lv = (0.0, 0.0471, 0.09, 0.131)  # the trackers' reported stds at 0.05 and 0.15 m; none at 0.09
    noise = NoisePrior(lv, ((KFConfig(),) * 4, (KFConfig(),) * 4))
    lp = fit_linear_prior(trt, noise, 5)
    assert lp.used == (False, True, True, True)
    assert not np.allclose(lp.weights[:, 1], lp.weights[:, 3])  # a noisier tracker is read otherwise
    np.testing.assert_array_equal(lp.weights[:, 2], lp.weights[:, 1])  # nearest fitted (ties: the lower)
    with pytest.raises(ParticlepredError, match="noise prior"):
        fit_linear_prior(trt, None, 5)
    with pytest.raises(ParticlepredError, match="tracked pred windows"):
        fit_linear_prior(tr, noise, 5)  # clean windows only


@pytest.fixture(scope="module")
def trained(embedded, ft_routes):
    from particlepred.learning.augment import tracked_histories

    tr, va = embedded
    rng = np.random.default_rng(0)
    trt = SceneSet.concat([tr, tracked_histories(many(tr, 5), 0.15, rng, exact=True)])
    vat = SceneSet.concat([va, tracked_histories(va, 0.15, rng, exact=True)])
    pred, _ = train_cvae(trt, vat, ft_routes, TrainConfig(epochs=2, hidden=32, z_dim=4, seed=1, noise_aware=True,
                                                          linear_prior=True, prior_max_curvature=0.2), progress=False)
    return pred, vat


def test_a_linear_prior_model_trains_saves_and_loads_to_the_same_samples(trained, ft_routes, tmp_path):
    """The map is fitted on the training windows, decoded on at the tracked level, saved in
    config.json; the clean level keeps its bounded KF, and the KF-CA baseline stays the KF."""
    pred, va = trained
    assert pred.linear_prior is not None and pred.linear_prior.used == (False, True)
    ours, level = kf_prior(va, 0, pred.n_future, pred.kf, pred.noise_prior, pred.prior_max_curvature,
                           pred.linear_prior)
    np.testing.assert_array_equal(pred.prior(va, 0), ours)
    bounded = kf_prior(va, 0, pred.n_future, pred.kf, pred.noise_prior, pred.prior_max_curvature)[0]
    np.testing.assert_array_equal(ours[level == 0], bounded[level == 0])
    assert not np.allclose(ours[level == 1], bounded[level == 1])
    pred.save(tmp_path / "m")
    hand_made(tmp_path / "m")
    back = CVAEPredictor.load(tmp_path / "m")
    np.testing.assert_array_equal(back.prior(va, 0), ours)
    b1, b2 = pred.batch(va, ft_routes, targets=False), back.batch(va, ft_routes, targets=False)
    x1 = pred.sample(b1, ft_routes, 3, torch.Generator().manual_seed(5))["xy"]
    x2 = back.sample(b2, ft_routes, 3, torch.Generator().manual_seed(5))["xy"]
    np.testing.assert_array_equal(x1, x2)
    assert np.isfinite(x1).all()


def test_a_linear_prior_without_tracked_levels_is_refused_before_it_trains(embedded, ft_routes):
    tr, va = embedded
    with pytest.raises(ParticlepredError, match="noise prior"):
        train_cvae(tr, va, ft_routes, TrainConfig(epochs=1, linear_prior=True), progress=False)


@pytest.mark.parametrize("edit, match", [
    (lambda lp: {"weights": "oops", "used": lp["used"]}, "nested list of shape"),
    (lambda lp: {"weights": lp["weights"][:1], "used": lp["used"]}, "nested list of shape"),
    (lambda lp: {"weights": lp["weights"]}, "fields 'weights' and 'used'"),
    (lambda lp: {**lp, "ridge": 1}, "fields 'weights' and 'used'"),
    (lambda lp: {"weights": lp["weights"], "used": [True]}, "used must list 2"),
    (lambda lp: {"weights": lp["weights"], "used": [0, 1]}, "used must list 2"),
    (lambda lp: {"weights": lp["weights"], "used": [True, True]}, "true at the tracked levels"),
    (lambda lp: {"weights": np.full(np.shape(lp["weights"]), np.nan).tolist(), "used": lp["used"]}, "finite numbers"),
    (lambda lp: {"weights": np.full(np.shape(lp["weights"]), 1e300).tolist(), "used": lp["used"]}, "finite numbers"),
    (lambda lp: {"weights": np.full(np.shape(lp["weights"]), "1.5").tolist(), "used": lp["used"]}, "finite numbers"),
    (lambda lp: {"weights": np.full(np.shape(lp["weights"]), True).tolist(), "used": lp["used"]}, "finite numbers"),
    (None, "needs a noise_prior"),
])
def test_a_bad_linear_prior_is_one_line(trained, tmp_path, edit, match):
    pred, _ = trained
    pred.save(tmp_path / "m")
    hand_made(tmp_path / "m")
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    if edit is None:
        cfg["noise_prior"] = None
    else:
        cfg["linear_prior"] = edit(cfg["linear_prior"])
    (tmp_path / "m" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match=match) as exc:
        CVAEPredictor.load(tmp_path / "m")
    assert "\n" not in str(exc.value) and "linear_prior" in str(exc.value)


def test_the_map_round_trips_through_its_dict():
    lp = LinearPrior(np.arange(2 * 2 * 22 * 10, dtype=float).reshape(2, 2, 22, 10) / 7.0, (False, True))
    back = LinearPrior.from_dict(json.loads(json.dumps(lp.as_dict())))
    np.testing.assert_array_equal(back.weights, lp.weights)
    assert back.used == lp.used
