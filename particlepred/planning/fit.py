"""``particlepred fit-irl``: θ from training demonstrations, with the two reference fits."""

from __future__ import annotations

import numpy as np
import torch

from particlepred.planning.demos import problems, speed_limit
from particlepred.planning.features import FEATURES, feature_sums
from particlepred.planning.irl import CostModel, derivatives, fit_theta, laplace_loglik


def _derivs(scenes, routeset, v_limit, stride, ego_xy=None, windows=None):
    idx = np.arange(0, scenes.n_windows, stride) if windows is None else windows
    P, U = problems(scenes, routeset, ego_xy=ego_xy, windows=idx)
    return P, U, derivatives(P, U, v_limit)


def fit_irl(train, heldout, routeset, stride=3, seed=0):
    """Fit θ on ``train`` windows (every ``stride``-th), score it on ``heldout`` (other recordings).

    References: θ set by hand (all ones after scaling) and θ fitted on the same training pairs
    with each ego swapped for the ego of another, random window (the interaction then carries
    no signal). Returns the :class:`CostModel` with all three held-out log-likelihoods in meta.
    """
    v_limit = speed_limit(train)
    P, U, (g, h) = _derivs(train, routeset, v_limit, stride)
    sums = np.array([feature_sums(torch.as_tensor(u), p, v_limit).numpy() for p, u in zip(P, U)])
    scales = np.maximum(sums.mean(0), 1e-6)
    theta, ll_train = fit_theta(g, h, scales)
    _, _, (gv, hv) = _derivs(heldout, routeset, v_limit, stride)
    rng = np.random.default_rng(seed)
    idx = np.arange(0, train.n_windows, stride)
    H = train.n_hist
    swapped = train.arrays["ego_xy"][rng.permutation(idx), H:]
    _, _, (gs, hs) = _derivs(train, routeset, v_limit, stride, ego_xy=swapped, windows=idx)
    theta_shuf, _ = fit_theta(gs, hs, scales)
    meta = {
        "train_loglik": ll_train,
        "heldout_loglik": float(laplace_loglik(theta, gv, hv, scales)),
        "heldout_loglik_handset": float(laplace_loglik(np.ones(len(FEATURES)), gv, hv, scales)),
        "heldout_loglik_shuffled": float(laplace_loglik(theta_shuf, gv, hv, scales)),
        "theta_shuffled": {k: float(v) for k, v in zip(FEATURES, theta_shuf)},
        "n_train_demos": len(P),
        "n_heldout_demos": int(gv.shape[0]),
    }
    return CostModel(theta, scales, v_limit, meta)
