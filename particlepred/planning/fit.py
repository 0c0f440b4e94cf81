"""``particlepred fit-irl``: θ from training demonstrations, with the two reference fits."""

from __future__ import annotations

import numpy as np

from particlepred.kinematics import KFConfig
from particlepred.planning.costmodel import CostModel
from particlepred.planning.features import ALL_FEATURES
from particlepred.planning.cost import to_block
from particlepred.planning.irl import derivatives, fit_theta, laplace_loglik, position_loglik

DEFAULT_FEATURES = ALL_FEATURES
COLLISION_WEIGHT = 1000.0  # nats per m² of (smoothed) penetration: 10 cm in one circle pair costs 10


def _demos(model, scenes, routeset, stride, ego_xy=None, windows=None):
    idx = np.arange(0, scenes.n_windows, stride) if windows is None else np.asarray(windows)
    P, U = model.problems(scenes, routeset, ego_xy=ego_xy, windows=idx)
    return P, U, derivatives(P, U, model.names)


def score(model, derivs):
    """Mean log-likelihood per demonstration of the future positions (s, d) on the driven route,
    and of the controls, under ``model``, from the demonstrations' derivatives (``_demos``; see
    :func:`~particlepred.planning.irl.position_loglik`)."""
    g, hq, hi = derivs
    ll = float(laplace_loglik(model.theta, g, hq, hi, model.scales, model.names))
    return {"positions": position_loglik(ll, model.n_steps, model.dt), "controls": ll, "n": int(g.shape[0])}


def _with_references(model, derivs, theta_shuffled):
    """The positions' log-likelihood under ``model``, θ = 1 (hand-set) and the shuffled-ego θ."""
    out = {"fitted": score(model, derivs)["positions"],
           "handset": score(model.with_theta(np.ones(len(model.names))), derivs)["positions"]}
    if theta_shuffled is not None:
        out["shuffled"] = score(model.with_theta(theta_shuffled), derivs)["positions"]
    out["n_demos"] = int(derivs[0].shape[0])
    return out


def references(model, scenes, routeset):
    """:func:`_with_references` on every window of ``scenes``, the shuffled-ego θ from the model's meta."""
    shuf = model.meta.get("theta_shuffled")
    theta_shuf = [shuf[k] for k in model.names] if isinstance(shuf, dict) and set(shuf) == set(model.names) else None
    return _with_references(model, _demos(model, scenes, routeset, 1)[2], theta_shuf)


def fit_irl(train, heldout, routeset, names=DEFAULT_FEATURES, n_steps=5, nominal="kf", kf=KFConfig(q=30.0, r=0.005),
            v_des="hist_max", stride=3, seed=0, interaction_weight=None):
    """Fit θ on ``train`` windows (every ``stride``-th), score it on ``heldout`` (other recordings).

    ``interaction_weight``, if given, fixes the interaction's per-step weight w = θ / scale (the
    cost of one step at contact, in nats) instead of fitting it: at 1 s no recorded pair comes
    close enough for the data to identify it (the free fit drives it to 0), so the 1 s cost
    takes it from the 3 s fit, where they do.

    References: θ set by hand (all ones after scaling) and θ fitted on the same training pairs
    with each ego swapped for the ego of another, random window (the interaction then carries
    no signal). Returns the :class:`CostModel` with all three held-out log-likelihoods in meta.
    """
    model = CostModel(names, np.ones(len(names)), np.ones(len(names)), n_steps, nominal, kf, v_des)
    P, U, (g, hq, hi) = _demos(model, train, routeset, stride)
    unit = model.cost
    sums = np.array([unit.feature_sums(to_block(u), p) for p, u in zip(P, U)])
    model.scales = np.maximum(sums.mean(0), 1e-6)
    if "collision" in names:  # never seen in demonstrations: unit scale, weight fixed below
        model.scales[names.index("collision")] = 1.0
    fixed = {"collision": COLLISION_WEIGHT} if "collision" in names else {}
    if interaction_weight is not None and "interaction" in names:
        fixed["interaction"] = float(interaction_weight) * model.scales[names.index("interaction")]
    theta, ll_train = fit_theta(g, hq, hi, model.scales, model.names, fixed=fixed)
    model.theta = theta
    dh = _demos(model, heldout, routeset, stride)[2]
    rng = np.random.default_rng(seed)
    idx = np.arange(0, train.n_windows, stride)
    H = train.n_hist
    swapped = train.arrays["ego_xy"][rng.permutation(idx), H : H + n_steps]
    gs, hqs, his = _demos(model, train, routeset, stride, ego_xy=swapped, windows=idx)[2]
    # swapped egos overlap the preds by construction: the collision constraint is left out there
    theta_shuf, _ = fit_theta(gs, hqs, his, model.scales, model.names,
                              fixed={"collision": 0.0} if "collision" in names else None)
    held = _with_references(model, dh, theta_shuf)
    model.meta = {
        "train_loglik_controls": ll_train,
        "heldout_loglik": held["fitted"],
        "heldout_loglik_handset": held["handset"],
        "heldout_loglik_shuffled": held["shuffled"],
        "loglik_of": "future positions (s, d) on the driven route, per demonstration",
        "theta_shuffled": {k: float(v) for k, v in zip(names, theta_shuf)},
        "interaction_fixed_from": None if interaction_weight is None else f"w = {float(interaction_weight):.6g} per step",
        "collision_weight_fixed": COLLISION_WEIGHT if "collision" in names else None,
        "n_train_demos": len(P),
        "n_heldout_demos": held["n_demos"],
    }
    return model
