"""Does the ego's future say anything about the pred's, beyond the pred's own state?

The conditional predictor's premise, and the interaction term's, is that the ego's plan carries
information about what the pred does next. This measures it without any model of ours in the
way: the recorded future's deviation from the pred's own state-keeping nominal at the horizon
(along its path and across it, in the cost model's frame) is regressed by least squares on

- ``own``: the pred's state at t0 (speed, nominal acceleration, v²κ and κ of its path there,
  lateral offset);
- ``own + ego``: those and features of the ego's future relative to the pred's nominal (its
  closest distance, as exp(−d / 5 m) and exp(−d / 15 m); whether it is ahead on the pred's path
  within 30 m and 3 m of it, and how close; whether it is behind; its mean speed);
- ``own + shuffled ego``: the same features of another window's ego (a fixed permutation).

fitted on training recordings and scored by R² on held-out ones. Where ``own + ego`` does not
beat ``own + shuffled ego``, a cost's interaction term has nothing to learn from these pairs at
this horizon, and a fitted cost cannot beat the shuffled-ego reference of
:func:`~particlepred.planning.fit.fit_irl` except by chance. (Linear features: a signal no
linear read of them shows can still exist; this bounds what the cost's own smooth terms see.)
"""

from __future__ import annotations

import numpy as np

from particlepred.planning.features import rollout_matrices
from particlepred.planning.mpc import path_xy

OWN = ("v0", "a0", "v2kappa", "kappa", "d0")
EGO = ("near_5m", "near_15m", "ahead", "ahead_close", "behind", "ego_speed")
AHEAD_M, LANE_M = 30.0, 3.0


def _own(problems):
    rows = []
    for p in problems:
        i = int(np.clip(np.searchsorted(p.path_s, p.s0), 1, len(p.path_s) - 2))
        head = np.unwrap(p.path_heading[i - 1 : i + 2])
        kap = (head[2] - head[0]) / (p.path_s[i + 1] - p.path_s[i - 1])
        rows.append([p.v0, p.a_nom[0], p.v0**2 * kap, kap, p.d0])
    return np.array(rows, dtype=np.float64).reshape(-1, len(OWN))


def _ego(problems, ego_xy):
    """EGO features of each problem against the ego future ``ego_xy`` (W, F, 2) given for it."""
    rows = []
    for p, e in zip(problems, ego_xy):
        nom = path_xy(p, p.s_nom, p.d_nom)
        dmin = float(np.hypot(*(e - nom).T).min())
        k = np.argmin(((p.path_xy[None] - e[:, None]) ** 2).sum(-1), 1)  # nearest vertex per step
        th, rel = p.path_heading[k], e - p.path_xy[k]
        lat = np.abs(-np.sin(th) * rel[:, 0] + np.cos(th) * rel[:, 1])
        gap = p.path_s[k] - p.s_nom  # > 0: the ego is ahead of the pred's nominal on its path
        ahead = (lat < LANE_M) & (gap > 0) & (gap < AHEAD_M)
        behind = (lat < LANE_M) & (gap < 0) & (gap > -AHEAD_M)
        speed = float(np.hypot(*np.diff(e, axis=0).T).mean() / p.dt) if len(e) > 1 else 0.0
        rows.append([np.exp(-dmin / 5.0), np.exp(-dmin / 15.0), float(ahead.any()),
                     float((ahead * np.exp(-np.clip(gap, 0.0, None) / 10.0)).max()), float(behind.any()), speed])
    return np.array(rows, dtype=np.float64).reshape(-1, len(EGO))


def deviations(problems, controls):
    """The recorded futures' (s, d) deviation from the nominal at the horizon (W, 2)."""
    if not problems:
        return np.zeros((0, 2))
    F, dt = problems[0].n, problems[0].dt
    Bs, Bd = rollout_matrices(F, dt)
    return np.stack([controls[:, :, 0] @ Bs[-1], controls[:, :, 1] @ Bd[-1]], -1)


def heldout_r2(X_train, y_train, X_test, y_test):
    """R² on the test rows of the least-squares fit (with an intercept) on the training rows,
    per column of y; the baseline is the training mean.

    Examples
    --------
    >>> x = np.arange(10.0)[:, None]
    >>> heldout_r2(x, 2 * x + 1, x + 0.5, 2 * (x + 0.5) + 1).round(6).tolist()
    [1.0]
    """
    A = np.column_stack([np.ones(len(X_train)), X_train])
    B = np.column_stack([np.ones(len(X_test)), X_test])
    coef, *_ = np.linalg.lstsq(A, y_train, rcond=None)
    y_train, y_test = np.atleast_2d(y_train.T).T, np.atleast_2d(y_test.T).T
    res = y_test - (B @ coef).reshape(y_test.shape)
    base = y_test - y_train.mean(0)
    return 1.0 - (res**2).sum(0) / (base**2).sum(0)


def ego_signal(cost_model, train, heldout, routeset, seed=0):
    """The held-out R² table of the module docstring for one cost model's frame and horizon.

    Parameters
    ----------
    cost_model : CostModel
        Its nominal, KF and horizon define the deviations.
    train, heldout : SceneSet
        Windows of other recordings each.
    routeset : RouteSet
    seed : int
        The shuffled egos' permutation.

    Returns
    -------
    dict
        ``r2`` {"own", "own_ego", "own_shuffled_ego"} each {"s", "d"}; ``n_train``, ``n_heldout``,
        ``horizon_s``, ``features``.
    """
    rng = np.random.default_rng(seed)
    parts = {}
    for name, scenes in (("train", train), ("heldout", heldout)):
        P, U = cost_model.problems(scenes, routeset)
        ok = np.isfinite(U).all(axis=(1, 2))  # windows whose future the scenes hold
        P = [p for p, keep in zip(P, ok) if keep]
        ego = np.array([p.ego_xy for p in P]).reshape(len(P), cost_model.n_steps, 2)
        parts[name] = (_own(P), _ego(P, ego), _ego(P, ego[rng.permutation(len(P))]), deviations(P, U[ok]))
    (o_tr, e_tr, x_tr, y_tr), (o_te, e_te, x_te, y_te) = parts["train"], parts["heldout"]
    if len(y_tr) <= len(OWN) + len(EGO) + 1 or len(y_te) < 2:
        raise ValueError(f"too few windows for the regression: {len(y_tr)} training, {len(y_te)} held out")
    table = {"own": heldout_r2(o_tr, y_tr, o_te, y_te),
             "own_ego": heldout_r2(np.hstack([o_tr, e_tr]), y_tr, np.hstack([o_te, e_te]), y_te),
             "own_shuffled_ego": heldout_r2(np.hstack([o_tr, x_tr]), y_tr, np.hstack([o_te, x_te]), y_te)}
    return {"r2": {k: {"s": float(v[0]), "d": float(v[1])} for k, v in table.items()},
            "n_train": int(len(y_tr)), "n_heldout": int(len(y_te)), "horizon_s": round(cost_model.n_steps * cost_model.dt, 6),
            "features": {"own": list(OWN), "ego": list(EGO)}}
