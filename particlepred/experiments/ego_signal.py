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

fitted on training recordings and scored by R² on held-out ones. The shuffle is repeated
(``n_shuffles`` permutations of the egos within each split) and reported as a mean, spread and
maximum; the gain of ``own + ego`` over ``own`` carries a 95 % interval from a bootstrap over
the held-out windows' pairs (a pair's overlapping windows are not independent; the fitted
coefficients are held fixed, so it covers the held-out sampling only).

What it can and cannot say: it is a linear read of six summary features of the ego, scored on
the mean deviation at the horizon only. Where the ego's features add no more than a shuffled
ego's, the average response of these drivers to the ego that such features describe is absent
at this horizon; a cost's interaction term could still gain from the spread of the futures or
from the steps before the horizon, which this check does not score.
"""

from __future__ import annotations

import numpy as np

from particlepred.errors import DataError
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


def _fit(X_train, y_train, X_test):
    A = np.column_stack([np.ones(len(X_train)), X_train])
    B = np.column_stack([np.ones(len(X_test)), X_test])
    coef, *_ = np.linalg.lstsq(A, y_train, rcond=None)
    return B @ coef


def heldout_r2(X_train, y_train, X_test, y_test):
    """R² on the test rows (W, K) of the least-squares fit (with an intercept) on the training
    rows, per column of y (W, K); the baseline is the training mean.

    Examples
    --------
    >>> x = np.arange(10.0)[:, None]
    >>> heldout_r2(x, 2 * x + 1, x + 0.5, 2 * (x + 0.5) + 1).round(6).tolist()
    [1.0]
    """
    res = y_test - _fit(X_train, y_train, X_test)
    base = y_test - y_train.mean(0)
    return 1.0 - (res**2).sum(0) / (base**2).sum(0)


MIN_WINDOWS_PER_COEFFICIENT = 5


def gain_interval(base_tr, extra_tr, y_tr, base_te, extra_te, y_te, groups, rng, n_boot=1000):
    """95 % interval of the held-out R² gain of (base + extra) over base, per column of y: the
    test windows' squared residuals under both fits resampled by ``groups`` (W_test,) of
    0..G−1 (a pair's overlapping windows are not independent)."""
    sq_base = (y_te - _fit(base_tr, y_tr, base_te)) ** 2
    sq_full = (y_te - _fit(np.hstack([base_tr, extra_tr]), y_tr, np.hstack([base_te, extra_te]))) ** 2
    sq_mean = (y_te - y_tr.mean(0)) ** 2
    G = int(groups.max()) + 1
    members = [np.flatnonzero(groups == k) for k in range(G)]
    boot = []
    for _ in range(n_boot):
        idx = np.concatenate([members[k] for k in rng.integers(0, G, G)])
        boot.append((sq_base[idx].sum(0) - sq_full[idx].sum(0)) / sq_mean[idx].sum(0))
    return np.quantile(np.array(boot), [0.025, 0.975], axis=0)


def shuffled_r2(base_tr, y_tr, base_te, y_te, features_tr, features_te, rng, n_shuffles):
    """Held-out R² (n_shuffles, K) of base + ``features_*(perm)``, the features of permuted windows
    (a permutation within each split per shuffle)."""
    return np.array([heldout_r2(np.hstack([base_tr, features_tr(rng.permutation(len(base_tr)))]), y_tr,
                                np.hstack([base_te, features_te(rng.permutation(len(base_te)))]), y_te)
                     for _ in range(n_shuffles)])


def table(r_base, r_full, shuf, lo, hi, cols, name="ego"):
    """The result layout shared by the signal checks: ``r2`` {"own", "own_<name>",
    "own_shuffled_<name>" (mean, ``*_std``, ``*_max`` over the shuffles)} and ``gain_<name>``
    (mean and ``ci95``), each per column ``cols``."""
    return {"r2": {"own": dict(zip(cols, map(float, r_base))), f"own_{name}": dict(zip(cols, map(float, r_full))),
                   f"own_shuffled_{name}": {**dict(zip(cols, map(float, shuf.mean(0)))),
                                            **{f"{c}_std": float(v) for c, v in zip(cols, shuf.std(0))},
                                            **{f"{c}_max": float(v) for c, v in zip(cols, shuf.max(0))}}},
            f"gain_{name}": {c: {"mean": float(g), "ci95": [float(a), float(b)]}
                             for c, g, a, b in zip(cols, r_full - r_base, lo, hi)}}


def _windows(cost_model, scenes, routeset):
    P, U = cost_model.problems(scenes, routeset)
    ok = np.isfinite(U).all(axis=(1, 2)) if len(P) else np.zeros(0, bool)  # windows whose future the scenes hold
    P = [p for p, keep in zip(P, ok) if keep]
    ego = np.array([p.ego_xy for p in P]).reshape(len(P), cost_model.n_steps, 2)
    pairs = np.unique(scenes.pair_keys()[ok], axis=0, return_inverse=True)[1].ravel() if len(P) else np.zeros(0, int)
    return P, ego, U[ok], pairs


def ego_signal(cost_model, train, heldout, routeset, seed=0, n_shuffles=20, n_boot=1000):
    """The held-out R² table of the module docstring for one cost model's frame and horizon.

    Parameters
    ----------
    cost_model : CostModel
        Its nominal, KF and horizon define the deviations.
    train, heldout : SceneSet
        Windows of other recordings each.
    routeset : RouteSet
    seed : int
        The shuffles' permutations and the bootstrap's draws.
    n_shuffles, n_boot : int

    Returns
    -------
    dict
        ``r2``: ``own`` and ``own_ego`` {"s", "d"}; ``own_shuffled_ego`` {"s", "d"} of the
        mean over the shuffles, with ``*_std`` and ``*_max``; ``gain_ego``: ``own_ego`` minus
        ``own`` {"s", "d"} with ``ci95`` from the pair bootstrap; ``n_train``, ``n_heldout``,
        ``n_heldout_pairs``, ``n_shuffles``, ``horizon_s``, ``features``.
    """
    rng = np.random.default_rng(seed)
    P_tr, ego_tr, U_tr, _ = _windows(cost_model, train, routeset)
    P_te, ego_te, U_te, pairs = _windows(cost_model, heldout, routeset)
    n_coef = len(OWN) + len(EGO) + 1
    if len(P_tr) < MIN_WINDOWS_PER_COEFFICIENT * n_coef or len(P_te) < MIN_WINDOWS_PER_COEFFICIENT * n_coef:
        raise DataError(f"ego-signal: too few windows holding a {cost_model.n_steps}-step future for the regression "
                        f"({len(P_tr)} training, {len(P_te)} held out; at least {MIN_WINDOWS_PER_COEFFICIENT * n_coef} each)")
    o_tr, o_te, y_tr, y_te = _own(P_tr), _own(P_te), deviations(P_tr, U_tr), deviations(P_te, U_te)
    e_tr, e_te = _ego(P_tr, ego_tr), _ego(P_te, ego_te)
    r_own, r_ego = heldout_r2(o_tr, y_tr, o_te, y_te), heldout_r2(np.hstack([o_tr, e_tr]), y_tr, np.hstack([o_te, e_te]), y_te)
    shuf = shuffled_r2(o_tr, y_tr, o_te, y_te, lambda k: _ego(P_tr, ego_tr[k]), lambda k: _ego(P_te, ego_te[k]), rng,
                       n_shuffles)
    lo, hi = gain_interval(o_tr, e_tr, y_tr, o_te, e_te, y_te, pairs, rng, n_boot)
    n_pairs = int(pairs.max()) + 1
    return {**table(r_own, r_ego, shuf, lo, hi, ("s", "d")),
            "n_train": len(P_tr), "n_heldout": len(P_te), "n_heldout_pairs": n_pairs, "n_shuffles": int(n_shuffles),
            "horizon_s": round(cost_model.n_steps * cost_model.dt, 6), "features": {"own": list(OWN), "ego": list(EGO)}}
