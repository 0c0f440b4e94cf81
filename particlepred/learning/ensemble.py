"""An ensemble of trained CVAEs of one recipe: :class:`~particlepred.learning.cvae.CVAEEnsemble`
behind the one :class:`~particlepred.learning.predictor.CVAEPredictor` interface.

Members must share the architecture, the prior (its KFs and noise prior, its settings) and the
scenario, so that one batch of inputs and one prior serve them all; each keeps its own weights
and its own input and residual scales. ``particlepred train --seed S --kf-from MODEL`` gives
such members, each trained on its own draws of the data (the tracked copies) on MODEL's prior;
members that differ are refused in one line naming the first difference. The ensemble is
uncalibrated: ``particlepred calibrate`` fits its spread as a whole.
"""

from __future__ import annotations

import json

import numpy as np

from particlepred.errors import DataError
from particlepred.learning.config import MAX_MEMBERS

# what a member's predictions depend on besides its weights, and what its card says of its data:
# the same in every member
SHARED_META = ("noise_prior", "prior_max_curvature", "hist_velocity", "linear_prior", "scenario", "horizon_s",
               "routeset", "tracker_noise_m", "train_files", "val_files", "exclude_entrance")
# the training settings that may differ between members (their random draws)
MEMBER_SEEDS = ("seed", "data_seed")


def _same(a, b):
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _recipe(p):
    """A member's training settings but its seeds, unset ones at their defaults (a model saved
    before a setting existed was trained at its default)."""
    from dataclasses import asdict

    from particlepred.learning.train import TrainConfig

    cfg = {**asdict(TrainConfig()), **p.meta.get("train_config", {})}
    return {k: v for k, v in cfg.items() if k not in MEMBER_SEEDS}


def _same_weights(a, b):
    sa, sb = a.model.state_dict(), b.model.state_dict()
    return sa.keys() == sb.keys() and all(bool((sa[k] == sb[k]).all()) for k in sa)


def combine(predictors, names=None, command=None):
    """One :class:`~particlepred.learning.predictor.CVAEPredictor` whose network is the
    ensemble of ``predictors``' (two or more, of one recipe; ``names`` label them in errors and
    in the record, e.g. their folders).

    Examples
    --------
    >>> from particlepred.learning.predictor import CVAEPredictor
    >>> from particlepred.resources import models_dir
    >>> import copy, torch
    >>> one = CVAEPredictor.load(models_dir() / "cvae-ft-1s-clean")
    >>> two = copy.deepcopy(one)  # a stand-in for a second seed of the recipe
    >>> with torch.no_grad():
    ...     _ = two.model.decoder[-1].bias.add_(0.01)
    >>> ens = combine([one, two])
    >>> len(ens.model.members), ens.meta["members"][0]["command"][:19]
    (2, 'particlepred train ')
    """
    from particlepred.learning.cvae import CVAEEnsemble
    from particlepred.learning.predictor import CVAEPredictor

    preds = list(predictors)
    names = [str(n) for n in names] if names is not None else [f"member {k}" for k in range(len(preds))]
    if not 2 <= len(preds) <= MAX_MEMBERS:
        raise DataError(f"an ensemble takes 2 to {MAX_MEMBERS} models, got {len(preds)}")
    for name, p in zip(names, preds):
        if p.n_members > 1:
            raise DataError(f"{name}: is an ensemble already; combine its members")
    first = preds[0]
    for k, (name, p) in enumerate(zip(names[1:], preds[1:]), 1):
        diff = next((what for what, same in (
            ("architecture", p.model.config == first.model.config), ("prior KFs", tuple(p.kf) == tuple(first.kf)),
            ("residual scales' levels", p.y_std.shape == first.y_std.shape),
            *((key, _same(p.meta.get(key), first.meta.get(key))) for key in SHARED_META),
            ("training settings (other than the seeds)", _recipe(p) == _recipe(first))) if not same), None)
        if diff is not None:
            raise DataError(f"{name}: differs from {names[0]} in its {diff}: members are one recipe on one prior "
                            f"(particlepred train --seed S --kf-from {names[0]})")
        twin = next((names[j] for j in range(k) if _same_weights(p, preds[j])), None)
        if twin is not None:
            raise DataError(f"{name}: has the same weights as {twin}: an ensemble's members are trained apart")
    record = [{"command": p.meta.get("command", ""), "folder": name, "train_config": p.meta.get("train_config", {}),
               "history": p.meta.get("history", {})} for name, p in zip(names, preds)]
    meta = {k: v for k, v in first.meta.items() if k not in ("history",)}
    meta.update(members=record)
    if command is not None:
        meta["command"] = command
    stack = lambda key: np.stack([getattr(p, key) for p in preds])  # noqa: E731
    return CVAEPredictor(CVAEEnsemble([p.model for p in preds]), stack("x_mean"), stack("x_std"), stack("y_std"),
                         first.kf, meta, calibration=None)
