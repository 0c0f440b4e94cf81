"""The CVAE: shapes, seeding, a short training run on data/, model files and their errors."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from conftest import hand_made
from particlepred.errors import DataError
from particlepred.learning.cvae import CVAE, CVAEConfig
from particlepred.learning.predictor import CVAEPredictor
from particlepred.learning.train import TrainConfig, train_cvae
from particlepred.resources import models_dir
from particlepred.scenes.build import build_scenes

SHIPPED_1S = models_dir() / "cvae-ft-1s"
SHIPPED_3S = models_dir() / "cvae-ft-3s"


@pytest.fixture(scope="module")
def embedded(ft_files, ft_routes):
    return build_scenes(ft_files[:1], ft_routes), build_scenes(ft_files[1:], ft_routes)


@pytest.fixture(scope="module")
def tiny(embedded, ft_routes):
    tr, va = embedded
    cfg = TrainConfig(epochs=6, hidden=32, z_dim=4, patience=100, seed=3)
    return train_cvae(tr, va, ft_routes, cfg, progress=False)


def test_cvae_sample_shapes_and_seeding():
    model = CVAE(CVAEConfig(n_x=7, n_future=15)).eval()
    x, surr, mask = torch.randn(4, 7), torch.randn(4, 6, 10), torch.rand(4, 6) > 0.5
    a = model.sample(x, surr, mask, 5, torch.Generator().manual_seed(1))
    b = model.sample(x, surr, mask, 5, torch.Generator().manual_seed(1))
    c = model.sample(x, surr, mask, 5, torch.Generator().manual_seed(2))
    assert a.shape == (4, 5, 2, 15, 2)
    assert torch.equal(a, b) and not torch.equal(a, c)
    # the residual is bounded, whatever the input
    wild = model.sample(x * 1e6, surr, mask, 3, torch.Generator().manual_seed(0))
    assert torch.isfinite(wild).all() and wild.abs().max() <= CVAE.RES_BOUND


def test_surrounding_set_is_order_invariant():
    model = CVAE(CVAEConfig(n_x=7, n_future=5)).eval()
    x, surr = torch.randn(2, 7), torch.randn(2, 6, 10)
    mask = torch.tensor([[True] * 4 + [False] * 2, [True] * 6])
    perm = torch.tensor([3, 1, 0, 2, 5, 4])
    h1 = model.condition(x, surr, mask)
    h2 = model.condition(x, surr[:, perm], mask[:, perm])
    torch.testing.assert_close(h1, h2)


def test_short_training_lowers_the_loss_and_is_reproducible(tiny, embedded, ft_routes):
    pred, hist = tiny
    assert hist["train"][-1] < hist["train"][0]
    assert hist["val"][-1] < hist["val"][0]
    tr, va = embedded
    again, hist2 = train_cvae(tr, va, ft_routes, TrainConfig(epochs=6, hidden=32, z_dim=4, patience=100, seed=3),
                              progress=False)
    assert hist2["train"] == hist["train"]
    for k, v in pred.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k])


def test_predictor_outputs_frenet_and_cartesian(tiny, embedded, ft_routes):
    pred, _ = tiny
    _, va = embedded
    batch = pred.batch(va, ft_routes, "posterior")
    out = pred.sample(batch, ft_routes, 7, torch.Generator().manual_seed(0))
    W = va.n_windows
    assert out["sd"].shape == (W, 7, 2, 5, 2) and out["xy"].shape == (W, 7, 2, 5, 2)
    assert np.isfinite(out["xy"]).all()
    # Cartesian is the Frenet output mapped through the frame's paths
    w, j = 0, 1
    path = ft_routes.paths[out["routes"][w, j]]
    back, _ = path.to_cartesian(out["sd"][w, :, j, :, 0] + out["s0"][w, j], out["sd"][w, :, j, :, 1])
    np.testing.assert_allclose(back, out["xy"][w, :, j], atol=1e-9)


def test_save_load_round_trip(tiny, tmp_path, embedded, ft_routes):
    pred, _ = tiny
    pred.save(tmp_path / "m")
    hand_made(tmp_path / "m")
    back = CVAEPredictor.load(tmp_path / "m")
    _, va = embedded
    b = pred.batch(va, ft_routes, "posterior")
    x1 = pred.sample(b, ft_routes, 3, torch.Generator().manual_seed(5))["xy"]
    x2 = back.sample(b, ft_routes, 3, torch.Generator().manual_seed(5))["xy"]
    np.testing.assert_array_equal(x1, x2)


def test_corrupt_or_mismatched_model_files(tiny, tmp_path):
    pred, _ = tiny
    folder = tmp_path / "m"
    pred.save(folder)
    hand_made(folder)
    (folder / "weights.pt").write_bytes(b"not a torch file")
    with pytest.raises(DataError, match="weights.pt.*corrupt"):
        CVAEPredictor.load(folder)
    pred.save(folder)
    hand_made(folder)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["cvae"]["hidden"] = 64  # a config from another model
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match="do not match"):
        CVAEPredictor.load(folder)
    pred.save(folder)
    hand_made(folder)
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["frame_failures_dropped"]["train"] >= 0  # the training record says how many went
    cfg["frame_failures_dropped"] = {"train": -1}
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match="frame_failures_dropped"):
        CVAEPredictor.load(folder)
    (folder / "config.json").write_text("{ truncated")
    with pytest.raises(DataError, match="config.json"):
        CVAEPredictor.load(folder)
    shutil.rmtree(folder)
    with pytest.raises(DataError, match="not found"):
        CVAEPredictor.load(folder)


@pytest.mark.parametrize("folder, steps", [(SHIPPED_1S, 5), (SHIPPED_3S, 15), (models_dir() / "cvae-ft-1s-robust", 5)])
def test_shipped_models_load_and_sample(folder, steps, embedded, ft_routes):
    pred = CVAEPredictor.load(folder)
    assert pred.n_future == steps and pred.meta["train_files"][-1] == "vehicle_tracks_027"
    assert "vehicle_tracks_033" not in pred.meta["train_files"] + pred.meta["val_files"]
    _, va = embedded
    sub = va.take(np.arange(3))
    out = pred.sample(pred.batch(sub, ft_routes, "posterior"), ft_routes, 4, torch.Generator().manual_seed(0))
    assert out["xy"].shape == (3, 4, 2, steps, 2) and np.isfinite(out["xy"]).all()


def test_inference_never_reads_the_future(embedded, ft_routes):
    """Scramble every future-derived array of the windows: the samples must not change."""
    pred = CVAEPredictor.load(SHIPPED_1S)
    _, va = embedded
    sub = va.take(np.arange(6))
    arrays = {k: v.copy() for k, v in sub.arrays.items()}
    rng = np.random.default_rng(0)
    H = sub.n_hist
    for role in ("ego", "pred"):
        for key in (f"{role}_xy", f"{role}_v", f"{role}_psi", f"{role}_sd"):
            arrays[key][:, H:] = rng.normal(size=arrays[key][:, H:].shape) * 50
        arrays[f"{role}_route"] = rng.integers(0, len(ft_routes), len(sub.file))
        arrays[f"{role}_routes"] = rng.random(arrays[f"{role}_routes"].shape) > 0.5
    for key in ("t_ego", "t_pred", "s0_ego", "s0_pred"):
        arrays[key] = rng.normal(size=arrays[key].shape) * 10
    scrambled = type(sub)(arrays, sub.meta)
    a = pred.sample(pred.batch(sub, ft_routes, "posterior"), ft_routes, 5, torch.Generator().manual_seed(0))
    b = pred.sample(pred.batch(scrambled, ft_routes, "posterior"), ft_routes, 5, torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(a["xy"], b["xy"])


def test_calibration_scales_the_spread_about_the_mean_and_round_trips(tiny, tmp_path, embedded, ft_routes):
    """fit_calibration on windows the tiny model never fitted: afterwards its 90 % regions hold
    90 % of those windows' futures (the fit's own definition, so within sampling noise of the
    quantile), the mean is unchanged, and the file round-trips through save/load."""
    from particlepred.learning.calibration import Calibration, fit_calibration
    from particlepred.stats import CHI2_2_90, mahalanobis2

    pred, _ = tiny
    _, va = embedded
    cal = fit_calibration(pred, va, ft_routes, n_samples=60, seed=1)
    assert cal.scale.shape == (2, pred.n_future) and (cal.scale > 0).all() and (cal.kf_sigma > 0).all()
    b = pred.batch(va, ft_routes, "posterior", targets=False)
    raw = pred.sample(b, ft_routes, 60, torch.Generator().manual_seed(1), calibrated=False)
    pred.calibration = cal
    try:
        out = pred.sample(b, ft_routes, 60, torch.Generator().manual_seed(1))
    finally:
        pred.calibration = None
    np.testing.assert_allclose(out["sd"].mean(1), raw["sd"].mean(1), atol=1e-9)
    H, F = va.n_hist, pred.n_future
    for j, role in enumerate(("pred", "ego")):
        cov = (mahalanobis2(out["xy"][:, :, j], va.arrays[f"{role}_xy"][:, H : H + F]) <= CHI2_2_90).mean(0)
        assert np.all(np.abs(cov - 0.9) < 0.03), (role, cov)
    pred.save(tmp_path / "m")
    cal.save(tmp_path / "m")
    back = CVAEPredictor.load(tmp_path / "m")
    np.testing.assert_array_equal(back.calibration.scale, cal.scale)
    assert Calibration.load(tmp_path, pred.n_future) is None  # a folder without one


@pytest.mark.parametrize("text, match", [("{ truncated", "corrupt calibration"),
                                         ('{"format": "other"}', "corrupt calibration"),
                                         ("SCALE", "scale must hold")])
def test_a_corrupt_calibration_is_one_line(tiny, tmp_path, text, match):
    from particlepred.learning.calibration import Calibration

    pred, _ = tiny
    F = pred.n_future
    if text == "SCALE":  # well formed, but a negative factor
        text = json.dumps({"format": "particlepred-calibration-1", "scale": {"pred": [-1.0] * F, "ego": [1.0] * F},
                           "kf_sigma": {"pred": [0.1] * F, "ego": [0.1] * F}})
    (tmp_path / "calibration.json").write_text(text)
    with pytest.raises(DataError, match=match) as exc:
        Calibration.load(tmp_path, F)
    assert "\n" not in str(exc.value)


def test_a_noise_aware_model_tunes_a_prior_per_level_and_round_trips(embedded, ft_routes, tmp_path):
    """Trained on clean windows plus a tracked copy: one KF per reported uncertainty level (the
    clean level keeps a clean-track KF, the tracked ones trust positions less), residual scales
    per level, and a folder that loads back to the same samples."""
    from particlepred.learning.augment import tracked_histories
    from particlepred.scenes.dataset import SceneSet

    tr, va = embedded
    rng = np.random.default_rng(0)
    trt = SceneSet.concat([tr, tracked_histories(tr, 0.15, rng, levels=3)])
    vat = SceneSet.concat([va, tracked_histories(va, 0.15, rng, levels=3)])
    pred, _ = train_cvae(trt, vat, ft_routes, TrainConfig(epochs=3, hidden=32, z_dim=4, seed=2, noise_aware=True),
                         progress=False)
    noise = pred.noise_prior
    assert noise.pos_std[0] == 0.0 and len(noise.pos_std) == 3
    for role in noise.kf:
        assert role[-1].r > role[0].r  # the noisiest level trusts each position least
    assert pred.y_std.shape == (3, 2, pred.n_future, 2)
    b = pred.batch(vat, ft_routes, "posterior", targets=False)
    assert set(np.unique(b.levels)) == {0, 1, 2}
    pred.save(tmp_path / "m")
    hand_made(tmp_path / "m")
    back = CVAEPredictor.load(tmp_path / "m")
    x1 = pred.sample(b, ft_routes, 3, torch.Generator().manual_seed(5))["xy"]
    x2 = back.sample(back.batch(vat, ft_routes, "posterior", targets=False), ft_routes, 3,
                     torch.Generator().manual_seed(5))["xy"]
    np.testing.assert_array_equal(x1, x2)
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    cfg["noise_prior"] = {"pos_std": "oops"}
    (tmp_path / "m" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match="noise_prior"):
        CVAEPredictor.load(tmp_path / "m")


@pytest.mark.parametrize("where, key, value, match", [
    ("cvae", "hidden", "abc", "hidden must be int"), ("cvae", "hidden", 128.0, "hidden must be int"),
    ("cvae", "hidden", -5, "hidden must be int"), ("cvae", "hidden", 100000, "hidden must be int"),
    ("cvae", "n_future", "5", "n_future must be int"), ("cvae", "dropout", float("nan"), "dropout"),
    ("cvae", "bogus", 1, "unknown field 'bogus'"), ("kf", "dt", float("nan"), "dt must be"),
    ("kf", "q", "30", "q must be"), ("kf", "r", -0.1, "r must be"), ("kf", None, None, "two filters"),
    *[("top", "prior_max_curvature", v, "prior_max_curvature must be") for v in (-0.1, 0.0, "0.2", 11.0, float("nan"))],
    *[("top", "hist_velocity", v, "hist_velocity must be true or false") for v in (1, "yes", None)],
    ("top", "hist_velocity", True, "n_x is .* takes .* inputs"), ("cvae", "n_x", 67, "n_x is 67, but .* takes"),
])
def test_a_bad_model_config_is_one_line_before_anything_is_allocated(tiny, tmp_path, where, key, value, match):
    pred, _ = tiny
    folder = tmp_path / "m"
    pred.save(folder)
    hand_made(folder)
    cfg = json.loads((folder / "config.json").read_text())
    if where == "cvae":
        cfg["cvae"][key] = value
    elif where == "top":
        cfg[key] = value
    elif key is None:
        cfg["kf"] = cfg["kf"][:1]  # a one-entry KF list
    else:
        cfg["kf"][0][key] = value
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match=match) as exc:
        CVAEPredictor.load(folder)
    assert "\n" not in str(exc.value)


def rehash(folder):
    """Record the SHA-256 of a rewritten weights.pt, as a saver would: a bad model that passes
    the checksum must still be refused by the checks behind it."""
    from particlepred._integrity import sha256_file

    cfg = json.loads((folder / "config.json").read_text())
    cfg["weights_sha256"] = sha256_file(folder / "weights.pt")
    (folder / "config.json").write_text(json.dumps(cfg))


def test_non_finite_or_zero_scaled_weights_are_refused(tiny, tmp_path):
    pred, _ = tiny
    folder = tmp_path / "m"
    pred.save(folder)
    hand_made(folder)
    state = torch.load(folder / "weights.pt", weights_only=True)
    key = next(k for k in state if k.startswith("model."))
    state[key] = state[key] * float("nan")
    torch.save(state, folder / "weights.pt")
    rehash(folder)
    with pytest.raises(DataError, match="non-finite"):
        CVAEPredictor.load(folder)
    pred.save(folder)
    hand_made(folder)
    state = torch.load(folder / "weights.pt", weights_only=True)
    state["x_std"] = state["x_std"] * 0
    torch.save(state, folder / "weights.pt")
    rehash(folder)
    with pytest.raises(DataError, match="scales must be > 0"):
        CVAEPredictor.load(folder)


@pytest.mark.parametrize("dropout, use_surr", [(0.0, False), (0.1, False), (0.1, True)])
def test_the_torch_free_weight_shapes_mirror_the_cvae(dropout, use_surr):
    """learning/config.py lets the CLI check a weights file before torch is imported; its shapes
    must be the network's own."""
    from particlepred.learning.config import expected_shapes
    from particlepred.learning.cvae import CVAE, CVAEConfig

    cfg = CVAEConfig(n_x=20, n_future=5, hidden=16, surr_hidden=8, z_dim=4, dropout=dropout, use_surr=use_surr)
    assert expected_shapes(cfg.as_dict()) == {k: tuple(v.shape) for k, v in CVAE(cfg).state_dict().items()}


def test_the_torch_free_weights_check_refuses_what_the_loader_refuses(tiny, tmp_path):
    from particlepred.learning.config import check_weights, read_config

    pred, _ = tiny
    folder = tmp_path / "m"
    pred.save(folder)
    hand_made(folder)
    _, cvae, _, n_levels, _ = read_config(folder / "config.json")
    check_weights(folder / "weights.pt", folder / "config.json", cvae, n_levels)  # a good one passes
    state = torch.load(folder / "weights.pt", weights_only=True)
    for change, match in ((lambda s: s.update(x_std=s["x_std"] * 0), "scales must be > 0"),
                          (lambda s: s.update(x_mean=s["x_mean"] * float("nan")), "non-finite"),
                          (lambda s: s.update(note=torch.zeros(2)), "unknown entry"),
                          (lambda s: s.update(x_std=s["x_std"].long()), "not a floating-point tensor"),
                          (lambda s: s.pop(next(k for k in s if k.startswith("model."))), "do not match")):
        bad = dict(state)
        change(bad)
        torch.save(bad, folder / "weights.pt")
        rehash(folder)
        for check in (lambda: check_weights(folder / "weights.pt", folder / "config.json", cvae, n_levels),
                      lambda: CVAEPredictor.load(folder)):
            with pytest.raises(DataError, match=match):
                check()


def _with_turn_bound(pred, folder):
    """``pred`` saved to ``folder`` with the prior's turn bound added to its config (as the
    shipped defaults got it), loaded back."""
    from particlepred.kinematics import MAX_CURVATURE

    pred.save(folder)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["prior_max_curvature"] = MAX_CURVATURE
    (folder / "config.json").write_text(json.dumps(cfg))
    hand_made(folder)
    return CVAEPredictor.load(folder)


def test_the_prior_turn_bound_round_trips_and_bounds_only_the_prior(tiny, tmp_path, embedded, ft_routes):
    from particlepred.kinematics import MAX_CURVATURE, bound_turn, kf_state
    from particlepred.learning.features import kf_prior

    pred, _ = tiny
    _, va = embedded
    assert pred.prior_max_curvature is None  # trained without one: its prior is the plain KF-CA
    np.testing.assert_array_equal(pred.prior(va, 1), kf_prior(va, 1, pred.n_future, pred.kf)[0])
    free = pred.batch(va, ft_routes, "truth", targets=False).prior_sd
    back = _with_turn_bound(pred, tmp_path / "m")
    assert back.prior_max_curvature == MAX_CURVATURE
    batch = back.batch(va, ft_routes, "truth", targets=False)
    a, H = va.arrays, va.n_hist
    n_moved = 0
    for j, role in enumerate(("pred", "ego")):
        x = kf_state(a[f"{role}_xy"][:, :H], a[f"{role}_v"][:, 0], back.kf[j])
        moved = np.any(bound_turn(x, MAX_CURVATURE) != x, axis=1)
        n_moved += int(moved.sum())
        plain, bounded = kf_prior(va, j, back.n_future, back.kf)[0], back.prior(va, j)
        np.testing.assert_array_equal(bounded[~moved], plain[~moved])  # bit for bit where the bound does not bind
        assert np.all(np.any(bounded[moved] != plain[moved], axis=(1, 2)))
        # the batch's prior (in the frame) is the model's prior: the same windows differ
        np.testing.assert_array_equal(batch.prior_sd[~moved, j], free[~moved, j])
        assert np.all(np.any(batch.prior_sd[moved, j] != free[moved, j], axis=(1, 2)))
    assert n_moved > 0  # the recording holds states the bound binds


def test_the_shipped_defaults_bound_their_prior_turn_and_the_references_do_not():
    from particlepred.kinematics import MAX_CURVATURE

    for name in ("cvae-ft-1s", "cvae-ft-3s", "cvae-ft-1s-robust"):
        assert json.loads((models_dir() / name / "config.json").read_text())["prior_max_curvature"] == MAX_CURVATURE
    for name in ("cvae-ft-1s-clean", "cvae-ft-1s-tracked", "cvae-ft-3s-clean"):
        assert "prior_max_curvature" not in json.loads((models_dir() / name / "config.json").read_text())


def test_a_bounded_model_keeps_the_plain_kf_ca_baseline_and_its_null_uses_its_prior(tiny, tmp_path, embedded, ft_routes):
    """The turn bound is the model's prior only: the evaluation's KF-CA baseline stays the plain
    extrapolation, and the filter's null density is centred on the model's own (bounded) prior."""
    from particlepred.evaluation.evaluate import cvae_rows
    from particlepred.learning.features import kf_prior
    from particlepred.planning.irl import CostModel
    from particlepred.smc.model import PairModel

    pred, _ = tiny
    _, va = embedded
    bounded = _with_turn_bound(pred, tmp_path / "m")
    rows = cvae_rows(bounded, va, ft_routes, n_samples=4)
    for j in range(2):
        np.testing.assert_array_equal(rows["kf"][:, j], kf_prior(va, j, bounded.n_future, bounded.kf)[0])
    assert np.any(bounded.prior(va, 1) != rows["kf"][:, 1])  # the two differ on this recording
    cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
    model = PairModel(bounded, cost, ft_routes, n_particles=50, rational="null",
                      null_sigma_m=np.full(bounded.n_future, 0.1))
    one = va.take(np.array([0]))
    a, H = one.arrays, one.n_hist
    # the pred's last two positions swerve 0.15 and 0.6 m sideways: its filtered state turns
    # tighter than a car, so the bound binds
    side = np.array([-np.sin(a["pred_psi"][0, H - 1]), np.cos(a["pred_psi"][0, H - 1])])
    a["pred_xy"][0, H - 2] += 0.15 * side
    a["pred_xy"][0, H - 1] += 0.6 * side
    plain = kf_prior(one, 0, bounded.n_future, bounded.kf)[0][0]
    assert np.any(bounded.prior(one, 0)[0] != plain)
    plan = a["ego_xy"][0, H:H + bounded.n_future]
    rat = model.rational(one, plan, int(a["pred_route"][0]), np.ones(len(ft_routes)) / len(ft_routes))
    np.testing.assert_array_equal(rat.density.mean, bounded.prior(one, 0)[0])


def test_the_noise_aware_prior_bounds_each_level_s_filter():
    from particlepred.kinematics import MAX_CURVATURE, KFConfig, bound_turn, kf_ca, kf_state
    from particlepred.learning.features import NoisePrior, kf_prior
    from particlepred.scenes.dataset import SceneSet
    from particlepred.resources import embedded_scenes

    from particlepred.learning.augment import tracked_histories

    _, clean = embedded_scenes()
    sc = SceneSet.concat([clean, tracked_histories(clean, 0.05, np.random.default_rng(0), exact=True)])
    levels = (0.0, 0.05)
    noise = NoisePrior(levels, ((KFConfig(q=30.0, r=0.005), KFConfig(q=0.3, r=0.2)),
                                (KFConfig(q=100.0, r=0.005), KFConfig(q=0.3, r=0.2))))
    a, H, F = sc.arrays, sc.n_hist, 5
    for j, role in enumerate(("pred", "ego")):
        plain, lv = kf_prior(sc, j, F, None, noise)
        got, _ = kf_prior(sc, j, F, None, noise, MAX_CURVATURE)
        assert len(np.unique(lv)) == 2  # both levels' filters are exercised
        for level in np.unique(lv):
            m = lv == level
            cfg = noise.kf[j][level]
            np.testing.assert_array_equal(got[m], kf_ca(a[f"{role}_xy"][m, :H], a[f"{role}_v"][m, 0], F, cfg, MAX_CURVATURE))
            x = kf_state(a[f"{role}_xy"][m, :H], a[f"{role}_v"][m, 0], cfg)
            same = np.all(bound_turn(x, MAX_CURVATURE) == x, axis=1)
            np.testing.assert_array_equal(got[m][same], plain[m][same])


@pytest.mark.parametrize("k", [0.0, -1.0, float("nan"), 11.0])
def test_training_refuses_a_turn_bound_out_of_range_before_it_trains(embedded, ft_routes, k):
    tr, va = embedded
    with pytest.raises(ValueError, match="max_curvature must be a curvature in"):
        train_cvae(tr, va, ft_routes, TrainConfig(epochs=1, prior_max_curvature=k), progress=False)


def test_history_velocities_are_inputs_only_when_asked_and_round_trip(embedded, ft_routes, tmp_path):
    """``hist_velocity`` adds each vehicle's reported velocity at every history point, in the
    frame of its last velocity, as 2 × H × 2 inputs after the others' of its role; a model trained with them
    records it and samples the same after a round trip; a model without it keeps its inputs."""
    from particlepred.learning.features import build_batch, velocity_history
    from particlepred.learning.predictor import CVAEPredictor

    tr, va = embedded
    H = tr.n_hist
    plain = build_batch(va, ft_routes, routes="posterior", targets=False)
    more = build_batch(va, ft_routes, routes="posterior", targets=False, hist_velocity=True)
    per_role = (plain.x.shape[1] - 4) // 2  # the pair's relative position and velocity close the row
    assert more.x.shape[1] == plain.x.shape[1] + 2 * H * 2
    a = va.arrays
    for j, role in enumerate(("pred", "ego")):
        start = j * (per_role + 2 * H)
        np.testing.assert_array_equal(more.x[:, start : start + per_role], plain.x[:, j * per_role : (j + 1) * per_role])
        want = velocity_history(a[f"{role}_v"][:, :H], a[f"{role}_psi"][:, H - 1]).reshape(len(more.x), -1)
        np.testing.assert_array_equal(more.x[:, start + per_role : start + per_role + 2 * H], want)
    np.testing.assert_array_equal(more.x[:, -4:], plain.x[:, -4:])
    pred, _ = train_cvae(tr, va, ft_routes, TrainConfig(epochs=2, hidden=32, z_dim=4, seed=1, hist_velocity=True),
                         progress=False)
    assert pred.hist_velocity and pred.model.config.n_x == more.x.shape[1]
    pred.save(tmp_path / "m")
    hand_made(tmp_path / "m")
    back = CVAEPredictor.load(tmp_path / "m")
    assert back.hist_velocity
    b1, b2 = pred.batch(va, ft_routes, targets=False), back.batch(va, ft_routes, targets=False)
    np.testing.assert_array_equal(b1.x, b2.x)
    np.testing.assert_array_equal(pred.sample(b1, ft_routes, 3, torch.Generator().manual_seed(4))["xy"],
                                  back.sample(b2, ft_routes, 3, torch.Generator().manual_seed(4))["xy"])
    assert CVAEPredictor.load(SHIPPED_1S).hist_velocity  # the 1 s default takes them; the others do not
    robust = CVAEPredictor.load(models_dir() / "cvae-ft-1s-robust")  # (and the 1 s default's jittered twin)
    assert robust.hist_velocity and robust.meta["train_config"]["velocity_jitter"] == 0.1
    for name in ("cvae-ft-3s", "cvae-ft-1s-clean", "cvae-ft-1s-tracked", "cvae-ft-3s-clean"):
        assert not CVAEPredictor.load(models_dir() / name).hist_velocity


def test_the_velocity_inputs_do_not_depend_on_the_reported_heading_of_a_moving_vehicle():
    """The history's velocities are read in the frame of the last velocity: turning every
    reported heading leaves them as they were for a vehicle faster than 0.5 m/s, and moves them
    with the heading at or below that."""
    from particlepred.geometry.heading import MOVING_M_S
    from particlepred.learning.features import velocity_history

    rng = np.random.default_rng(0)
    v = rng.normal(0.0, 4.0, (200, 6, 2))
    v[:20, -1] *= 0.01  # crawling: the heading gives the frame
    psi = rng.uniform(-np.pi, np.pi, 200)
    a, b = velocity_history(v, psi), velocity_history(v, psi + np.deg2rad(3.0))
    moving = np.hypot(*v[:, -1].T) > MOVING_M_S
    assert moving.sum() > 150 and (~moving).sum() >= 20
    np.testing.assert_allclose(a[moving], b[moving], atol=1e-12)
    np.testing.assert_allclose(a[moving, -1, 1], 0.0, atol=1e-12)  # the last velocity is the x axis
    assert np.all(np.abs(a[~moving] - b[~moving]).max(axis=(1, 2)) > 0)
    np.testing.assert_allclose(np.hypot(*a.transpose(2, 0, 1)), np.hypot(*v.transpose(2, 0, 1)))  # a rotation


def _batch(targets, levels):
    from particlepred.learning.features import Batch

    W = len(targets)
    return Batch(np.zeros((W, 3)), np.zeros((W, 1, 10)), np.zeros((W, 1), bool), np.zeros_like(targets), targets,
                 np.zeros((W, 2), np.int64), np.zeros((W, 2)), None, np.zeros((W, 2)), levels)


def test_a_frame_failure_is_dropped_before_it_sets_a_level_s_scale():
    """One residual of -96.9 m among thousands of decimetres made a noise level's scale 21x its
    neighbours' in the stop-22 defaults; it is dropped, and nothing else is."""
    from particlepred.learning.train import frame_failures_dropped

    rng = np.random.default_rng(0)
    levels = np.repeat(np.arange(3), 1000)[:, None].repeat(2, 1)
    target = rng.normal(0.0, 0.1 * (1 + levels[:, :1, None, None]), (3000, 2, 5, 2))
    target[1500, 1, 0, 0] = -96.9  # the ego of one level-1 window read on another branch of its route
    b, n = frame_failures_dropped(_batch(target, levels))
    assert n == 1 and len(b.x) == 2999 and not (b.target == -96.9).any()
    m = b.levels[:, 1] == 1
    assert abs(b.target[m, 1, 0, 0].std() - 0.2) < 0.02  # the level's scale is its drivers' again
    # validation is judged by the training scales; a batch without targets is left as it is
    va, n_va = frame_failures_dropped(_batch(target[:10] * 50.0, levels[:10]), like=b)
    assert n_va == 10 and len(va.x) == 0
    same, n0 = frame_failures_dropped(dataclasses.replace(_batch(target, levels), target=None))
    assert n0 == 0 and len(same.x) == 3000


def test_velocity_jitter_moves_the_training_inputs_only_and_keeps_the_kfs_tuned_as_recorded(embedded, ft_routes):
    """``velocity_jitter`` jitters the clean training windows' history velocities after the prior
    KFs are tuned on them as recorded, so the KF-CA baseline is the same as without it."""
    tr, va = embedded
    cfg = TrainConfig(epochs=1, hidden=16, z_dim=2, seed=4, hist_velocity=True)
    plain, _ = train_cvae(tr, va, ft_routes, cfg, progress=False)
    jit, _ = train_cvae(tr, va, ft_routes, dataclasses.replace(cfg, velocity_jitter=0.1), progress=False)
    assert jit.kf == plain.kf
    assert not np.allclose(jit.x_mean, plain.x_mean) and not np.allclose(jit.x_std, plain.x_std)
    assert jit.meta["train_config"]["velocity_jitter"] == 0.1
    with pytest.raises(ValueError, match="velocity_jitter"):
        train_cvae(tr, va, ft_routes, dataclasses.replace(cfg, velocity_jitter=-1.0), progress=False)


def test_a_shallow_copy_has_its_own_parsed_config_cache():
    """copy.copy of a predictor used to share the cache of its parsed noise prior, so a copy
    given another noise prior and the original thrashed one cache between them."""
    import copy

    a = CVAEPredictor.load(models_dir() / "cvae-ft-1s")
    np_a = a.noise_prior
    b = copy.copy(a)
    assert b.noise_prior == np_a and b.noise_prior is not np_a  # parsed again, in b's own cache
    b.meta = dict(a.meta, noise_prior=dict(a.meta["noise_prior"], pos_std=[0.0, 0.05, 0.1, 0.15, 0.2, 0.25]))
    assert b.noise_prior.pos_std[1] == 0.05 and a.noise_prior is np_a
    assert "_parsed_cache" in a.__dict__ and a.__dict__["_parsed_cache"] is not b.__dict__["_parsed_cache"]
