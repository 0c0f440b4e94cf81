"""The learned linear prior: exact on motion it can represent, per level, saved and checked."""

import json

import numpy as np
import pytest
import torch

from conftest import hand_made
from particlepred.errors import DataError
from particlepred.learning.features import kf_prior
from particlepred.learning.linear_prior import LinearPrior, design, fit_linear_prior, n_design
from particlepred.learning.predictor import CVAEPredictor
from particlepred.learning.train import TrainConfig, train_cvae
from particlepred.scenes.build import build_scenes
from particlepred.scenes.dataset import SceneSet


@pytest.fixture(scope="module")
def embedded(ft_files, ft_routes):
    return build_scenes(ft_files[:1], ft_routes), build_scenes(ft_files[1:], ft_routes)


def constant_acceleration(scenes, seed):
    """``scenes`` with every pred and ego track replaced by constant-acceleration motion of a random
    start, heading, speed and acceleration (velocities reported exactly)."""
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
    return SceneSet(a, scenes.meta)


def test_the_fit_is_exact_on_motion_linear_in_the_history(embedded):
    """Constant-acceleration motion is a linear function of the history in the last velocity's
    frame, so the map fitted on one set predicts another's future to rounding; the KF-CA, which
    starts from a zero acceleration, does not."""
    tr, va = constant_acceleration(embedded[0], 0), constant_acceleration(embedded[1], 1)
    lp = fit_linear_prior(tr, None, 5)
    assert lp.weights.shape == (2, 1, n_design(tr.n_hist), 10)
    H = va.n_hist
    for j, role in enumerate(("pred", "ego")):
        truth = va.arrays[f"{role}_xy"][:, H : H + 5]
        got, level = kf_prior(va, j, 5, None, linear=lp)
        assert level is None
        np.testing.assert_allclose(got, truth, atol=1e-6)
        np.testing.assert_allclose(lp.predict(va, j, 3, np.zeros(va.n_windows, int)), truth[:, :3], atol=1e-6)
    with pytest.raises(ValueError, match="fitted for 5 steps"):
        lp.predict(va, 0, 6, np.zeros(va.n_windows, int))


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


def test_each_level_gets_its_own_map_and_a_rare_level_the_nearest(embedded):
    from particlepred.learning.augment import tracked_histories
    from particlepred.learning.features import NoisePrior
    from particlepred.kinematics import KFConfig

    tr = embedded[0]
    trt = SceneSet.concat([tr, tracked_histories(tr, 0.15, np.random.default_rng(0), exact=True)])
    noise = NoisePrior((0.0, 0.05, 0.131), ((KFConfig(),) * 3, (KFConfig(),) * 3))  # no window at 0.05 m
    lp = fit_linear_prior(trt, noise, 5)
    assert lp.weights.shape[1] == 3
    assert not np.array_equal(lp.weights[:, 0], lp.weights[:, 2])  # a tracked history is read otherwise
    np.testing.assert_array_equal(lp.weights[:, 1], lp.weights[:, 0])  # nearest fitted level (ties: the lower)


def test_a_linear_prior_model_trains_saves_and_loads_to_the_same_samples(embedded, ft_routes, tmp_path):
    """The map is fitted on the training windows, decoded on, and saved in config.json; the
    KF-CA baseline stays the KF's."""
    tr, va = embedded
    pred, _ = train_cvae(tr, va, ft_routes, TrainConfig(epochs=2, hidden=32, z_dim=4, seed=1, linear_prior=True),
                         progress=False)
    assert pred.linear_prior is not None
    ours = pred.prior(va, 0)
    baseline = kf_prior(va, 0, pred.n_future, pred.kf, pred.noise_prior)[0]
    assert not np.allclose(ours, baseline)
    np.testing.assert_array_equal(ours, fit_linear_prior(tr, None, pred.n_future).predict(va, 0, pred.n_future,
                                                                                         np.zeros(va.n_windows, int)))
    pred.save(tmp_path / "m")
    hand_made(tmp_path / "m")
    back = CVAEPredictor.load(tmp_path / "m")
    np.testing.assert_array_equal(back.prior(va, 0), ours)
    b1, b2 = pred.batch(va, ft_routes, targets=False), back.batch(va, ft_routes, targets=False)
    x1 = pred.sample(b1, ft_routes, 3, torch.Generator().manual_seed(5))["xy"]
    x2 = back.sample(b2, ft_routes, 3, torch.Generator().manual_seed(5))["xy"]
    np.testing.assert_array_equal(x1, x2)
    assert np.isfinite(x1).all()


def test_a_linear_prior_and_a_turn_bound_are_refused_together(embedded, ft_routes):
    tr, va = embedded
    with pytest.raises(ValueError, match="a linear prior has none"):
        train_cvae(tr, va, ft_routes, TrainConfig(epochs=1, linear_prior=True, prior_max_curvature=0.2), progress=False)


@pytest.mark.parametrize("edit, match", [
    (lambda lp: {"weights": "oops"}, "nested list of numbers"),
    (lambda lp: {"weights": lp["weights"][:1]}, "must have shape"),
    (lambda lp: {"weights": lp["weights"], "ridge": 1}, "one field 'weights'"),
    (lambda lp: {"weights": np.where(np.eye(1, dtype=bool), np.nan, np.asarray(lp["weights"])).tolist()},
     "must be finite"),
    (None, "prior_max_curvature bounds a KF prior"),
])
def test_a_bad_linear_prior_is_one_line(embedded, ft_routes, tmp_path, edit, match):
    tr, va = embedded
    pred, _ = train_cvae(tr, va, ft_routes, TrainConfig(epochs=1, hidden=16, z_dim=2, linear_prior=True),
                         progress=False)
    pred.save(tmp_path / "m")
    hand_made(tmp_path / "m")
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    if edit is None:
        cfg["prior_max_curvature"] = 0.2
    else:
        cfg["linear_prior"] = edit(cfg["linear_prior"])
    (tmp_path / "m" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match=match) as exc:
        CVAEPredictor.load(tmp_path / "m")
    assert "\n" not in str(exc.value)


def test_the_map_round_trips_through_its_dict():
    lp = LinearPrior(np.arange(2 * 1 * 23 * 10, dtype=float).reshape(2, 1, 23, 10) / 7.0)
    back = LinearPrior.from_dict(json.loads(json.dumps(lp.as_dict())))
    np.testing.assert_array_equal(back.weights, lp.weights)
