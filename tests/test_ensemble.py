"""CVAE ensembles: the mixture's samples are its members', blocks in order; a folder round-trips
and is checked like a single model's; members of another recipe are refused in one line."""

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest
import torch

from particlepred.errors import DataError
from particlepred.learning.config import check_weights, n_members, read_config
from particlepred.learning.cvae import CVAE, CVAEConfig, CVAEEnsemble
from particlepred.learning.ensemble import combine
from particlepred.learning.predictor import CVAEPredictor
from particlepred.resources import embedded_scenes, models_dir

from conftest import hand_made


def _inputs(n_x=20, b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn((b, n_x), generator=g), torch.zeros(b, 6, 10), torch.zeros(b, 6, dtype=torch.bool)


@pytest.mark.parametrize("n", [1, 2, 5, 7])
def test_member_k_decodes_every_kth_sample_from_its_kth(n):
    torch.manual_seed(0)
    cfg = CVAEConfig(n_x=20, n_future=5)
    members = [CVAE(cfg).eval() for _ in range(3)]
    ens = CVAEEnsemble(members).eval()
    xs = [_inputs(seed=k)[0] for k in range(3)]  # each member's own inputs
    _, s, m = _inputs()
    out = ens.sample(torch.cat(xs, -1), s, m, n, torch.Generator().manual_seed(0))
    z = torch.randn((3, n, cfg.z_dim), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for k, mem in enumerate(members):
            mine = list(range(k, n, 3))
            h = mem.condition(xs[k], s, m)[:, None].expand(-1, len(mine), -1)
            assert torch.equal(out[:, mine], mem.decode(h, z[:, mine]))
    assert out.shape == (3, n, 2, 5, 2)


def test_an_ensemble_needs_members_of_one_config():
    with pytest.raises(ValueError, match="two or more"):
        CVAEEnsemble([CVAE(CVAEConfig(n_x=20, n_future=5))])
    with pytest.raises(ValueError, match="one config"):
        CVAEEnsemble([CVAE(CVAEConfig(n_x=20, n_future=5)), CVAE(CVAEConfig(n_x=20, n_future=5, hidden=64))])


def _perturbed(pred, seed):
    """The model with other weights (a stand-in for another seed's member: same normalisation)."""
    other = CVAEPredictor.load(models_dir() / "cvae-ft-1s-clean")
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in other.model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return other


def test_a_folder_round_trips_and_samples_as_the_mixture(tmp_path):
    a = CVAEPredictor.load(models_dir() / "cvae-ft-1s-clean")
    b = _perturbed(a, 3)
    b.x_mean, b.x_std, b.y_std = b.x_mean + 0.1, b.x_std * 1.2, b.y_std * 0.9  # its own scales
    ens = combine([a, b], names=["a", "b"], command="particlepred ensemble --members a b --out x")
    ens.save(tmp_path / "e")
    back = CVAEPredictor.load(tmp_path / "e")
    assert isinstance(back.model, CVAEEnsemble) and len(back.model.members) == 2
    cfg, cvae, _, n_levels, _ = read_config(tmp_path / "e" / "config.json")
    assert n_members(cfg) == 2 and [m["folder"] for m in cfg["members"]] == ["a", "b"]
    check_weights(tmp_path / "e" / "weights.pt", tmp_path / "e" / "config.json", cvae, n_levels, 2)
    rs, sc = embedded_scenes()
    batch = back.batch(sc.take(np.arange(4)), rs, "posterior", targets=False)
    out = back.sample(batch, rs, 10, torch.Generator().manual_seed(0), calibrated=False)
    # the even samples are a's, decoded from the even latents; the odd ones b's
    z = torch.randn((4, 10, cvae["z_dim"]), generator=torch.Generator().manual_seed(0))
    for k, mem in enumerate((a, b)):
        x, surr, mask = mem.tensors(batch)  # each member's own normalisation
        with torch.no_grad():
            raw = mem.model.decode(mem.model.condition(x, surr, mask)[:, None].expand(-1, 5, -1), z[:, k::2])
        want = mem.futures(batch, rs, raw, calibrated=False)
        np.testing.assert_array_equal(out["xy"][:, k::2], want["xy"])
    with pytest.raises(ValueError, match="members'"):  # an ensemble has no one residual scale
        back.y_scale(batch)


def test_members_of_another_recipe_are_refused_in_one_line():
    a = CVAEPredictor.load(models_dir() / "cvae-ft-1s-clean")
    with pytest.raises(DataError, match=r"robust: differs from cvae-ft-1s-clean in its architecture.*--kf-from cvae-ft-1s-clean"):
        combine([a, CVAEPredictor.load(models_dir() / "cvae-ft-1s-robust")], names=["cvae-ft-1s-clean", "robust"])
    with pytest.raises(DataError, match="cvae-ft-1s: is an ensemble already"):  # the shipped default is one
        combine([a, CVAEPredictor.load(models_dir() / "cvae-ft-1s")], names=["cvae-ft-1s-clean", "cvae-ft-1s"])
    b = _perturbed(a, 1)
    b.kf = (b.kf[0], dataclasses.replace(b.kf[1], q=b.kf[1].q * 2))
    with pytest.raises(DataError, match=r"prior KFs"):
        combine([a, b])
    b = _perturbed(a, 1)
    b.meta = dict(b.meta, prior_max_curvature=0.1)
    with pytest.raises(DataError, match=r"prior_max_curvature"):
        combine([a, b])
    with pytest.raises(DataError, match="2 to 16"):
        combine([a])
    with pytest.raises(DataError, match="ensemble already"):
        combine([a, combine([a, _perturbed(a, 2)])])
    with pytest.raises(DataError, match="^e: is an ensemble already"):  # the first member too
        combine([combine([a, _perturbed(a, 2)]), a], names=["e", "a"])
    with pytest.raises(DataError, match="b: has the same weights as a"):
        combine([a, _perturbed(a, 5), a], names=["a", "c", "b"])
    b = _perturbed(a, 1)
    b.meta = dict(b.meta, train_files=b.meta["train_files"] + ["vehicle_tracks_032"])
    with pytest.raises(DataError, match="train_files"):
        combine([a, b])
    b = _perturbed(a, 1)
    b.meta = dict(b.meta, train_config=dict(b.meta["train_config"], velocity_jitter=0.1))
    with pytest.raises(DataError, match="training settings"):
        combine([a, b])
    b.meta = dict(b.meta, train_config=dict(a.meta["train_config"], seed=7, data_seed=7))  # seeds may differ
    assert combine([a, b]).n_members == 2


def test_a_damaged_ensemble_folder_is_refused(tmp_path):
    a = CVAEPredictor.load(models_dir() / "cvae-ft-1s-clean")
    combine([a, _perturbed(a, 4)]).save(tmp_path / "e")
    hand_made(tmp_path / "e")
    cpath = tmp_path / "e" / "config.json"
    cfg = json.loads(cpath.read_text())
    # a members list one short of the weights: the shapes no longer match
    shutil.copytree(tmp_path / "e", tmp_path / "short")
    short = dict(cfg, members=cfg["members"] * 2)
    (tmp_path / "short" / "config.json").write_text(json.dumps(short))
    with pytest.raises(DataError, match=r"weights do not match .*members\.2\."):
        CVAEPredictor.load(tmp_path / "short")
    for bad in ([cfg["members"][0]], "two", [1, 2], [dict(cfg["members"][0], command=3)] * 2):
        (tmp_path / "e" / "config.json").write_text(json.dumps(dict(cfg, members=bad)))
        with pytest.raises(DataError, match="members"):
            CVAEPredictor.load(tmp_path / "e")
    assert not os.path.exists(tmp_path / "e" / "calibration.json")


@pytest.fixture(scope="module")
def embedded(ft_files, ft_routes):
    from particlepred.scenes.build import build_scenes

    return build_scenes(ft_files[:1], ft_routes), build_scenes(ft_files[1:], ft_routes)


def test_a_member_trained_on_another_prior_takes_it_and_combines(embedded, ft_routes):
    """``prior_from`` (``train --kf-from``): the member decodes on the given model's KFs, not on
    ones tuned on its own windows, and combines with that model; without it the KFs are tuned."""
    from particlepred.learning.train import TrainConfig, train_cvae

    tr, va = embedded
    cfg = TrainConfig(epochs=1, hidden=16, z_dim=2, seed=4)
    first, _ = train_cvae(tr, va, ft_routes, cfg, progress=False)
    first.kf = tuple(dataclasses.replace(k, q=k.q * 3) for k in first.kf)  # a prior its data would not tune
    member, _ = train_cvae(tr, va, ft_routes, dataclasses.replace(cfg, seed=5), progress=False, prior_from=first)
    assert member.kf == first.kf
    tuned, _ = train_cvae(tr, va, ft_routes, dataclasses.replace(cfg, seed=5), progress=False)
    assert tuned.kf != first.kf
    ens = combine([first, member])
    assert ens.n_members == 2 and ens.x_mean.shape == (2,) + first.x_mean.shape
    with pytest.raises(ValueError, match="noise prior exactly when noise_aware"):
        train_cvae(tr, va, ft_routes, dataclasses.replace(cfg, noise_aware=True), progress=False, prior_from=first)
