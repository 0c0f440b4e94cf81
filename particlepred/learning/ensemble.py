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

# what a member's predictions depend on besides its weights: it must be the same in every member
SHARED_META = ("noise_prior", "prior_max_curvature", "hist_velocity", "linear_prior", "scenario", "horizon_s",
               "routeset", "tracker_noise_m")


def _same(a, b):
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def combine(predictors, names=None, command=None):
    """One :class:`~particlepred.learning.predictor.CVAEPredictor` whose network is the
    ensemble of ``predictors``' (two or more, of one recipe; ``names`` label them in errors and
    in the record, e.g. their folders).

    Examples
    --------
    >>> from particlepred.learning.predictor import CVAEPredictor
    >>> from particlepred.resources import models_dir
    >>> one = CVAEPredictor.load(models_dir() / "cvae-ft-1s-clean")
    >>> ens = combine([one, one])
    >>> len(ens.model.members), ens.meta["members"][0]["command"][:19]
    (2, 'particlepred train ')
    """
    from particlepred.learning.cvae import CVAE, CVAEEnsemble
    from particlepred.learning.predictor import CVAEPredictor

    preds = list(predictors)
    names = [str(n) for n in names] if names is not None else [f"member {k}" for k in range(len(preds))]
    if not 2 <= len(preds) <= MAX_MEMBERS:
        raise DataError(f"an ensemble takes 2 to {MAX_MEMBERS} models, got {len(preds)}")
    first = preds[0]
    for name, p in zip(names[1:], preds[1:]):
        if not isinstance(p.model, CVAE):
            raise DataError(f"{name}: is an ensemble already; combine its members")
        diff = next((what for what, same in (
            ("architecture", p.model.config == first.model.config), ("prior KFs", tuple(p.kf) == tuple(first.kf)),
            ("residual scales' levels", p.y_std.shape == first.y_std.shape),
            *((key, _same(p.meta.get(key), first.meta.get(key))) for key in SHARED_META)) if not same), None)
        if diff is not None:
            raise DataError(f"{name}: its {diff} do not match {names[0]}'s: members must share one prior "
                            f"(particlepred train --kf-from {names[0]})")
    if not isinstance(first.model, CVAE):
        raise DataError(f"{names[0]}: is an ensemble already; combine its members")
    record = [{"command": p.meta.get("command", ""), "folder": name, "train_config": p.meta.get("train_config", {}),
               "history": p.meta.get("history", {})} for name, p in zip(names, preds)]
    meta = {k: v for k, v in first.meta.items() if k not in ("history",)}
    meta.update(members=record)
    if command is not None:
        meta["command"] = command
    stack = lambda key: np.stack([getattr(p, key) for p in preds])  # noqa: E731
    return CVAEPredictor(CVAEEnsemble([p.model for p in preds]), stack("x_mean"), stack("x_std"), stack("y_std"),
                         first.kf, meta, calibration=None)
