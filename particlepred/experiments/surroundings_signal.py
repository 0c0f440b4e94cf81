"""Do the surrounding vehicles say anything about the pair's future, beyond the pair itself?

The 1 s CVAE leaves its surrounding-vehicle encoder off because on validation it made the model
worse. Whether there was anything for it to find is a question about the data. This asks it as
:mod:`~particlepred.experiments.ego_signal` asks it of the ego, for each vehicle of the pair:
the recorded future's deviation from the vehicle's own KF-CA prior (the CVAE's, the model's
``kf``) at the horizon, in its heading frame at t0 (along, across), regressed by least squares on

- ``own``: summary features of the pair at t0: the vehicle's speed and acceleration (along,
  across), its yaw rate now and over the history and the centripetal v·ψ̇ (where on the ring it
  is turning), the other pair member's position in its frame, their distance and the other's
  speed. The CVAE sees more (the whole histories, its prior, the frame's arc lengths); these are
  what a linear read can use;
- ``own + surroundings``: those and the surrounding vehicles at t0 in the same frame (how many
  within 15 m and 30 m, the nearest as exp(−d / 10 m), the nearest ahead in its lane (|across| <
  1.75 m) and its closing speed, the nearest on each side beyond 1.75 m). The scenes keep at most
  the 6 vehicles nearest the pair within 30 m (``surr_xy``), so the counts saturate at 6; a
  vehicle not seen at t0 − 0.2 s has no closing speed (0, as for nobody ahead);
- ``own + shuffled surroundings``: those features of other windows (20 permutations).

fitted on training recordings and scored by R² on held-out ones, the gain's 95 % interval from
a bootstrap over the held-out pairs (with the fits held fixed: it covers the held-out sampling
only). It is a linear read of summary features of the present
surroundings scored on the mean deviation at the horizon: where it finds nothing, a network may
still find something nonlinear, but it has a weak case for its extra inputs.
"""

from __future__ import annotations

import numpy as np

from particlepred.errors import DataError
from particlepred.experiments.ego_signal import MIN_WINDOWS_PER_COEFFICIENT, gain_interval, heldout_r2, shuffled_r2, table
from particlepred.learning.features import ROLES
from particlepred.learning.features import _rot as _to_frame  # vectors into a heading's frame
OWN = ("speed", "accel_along", "accel_across", "yaw_rate", "yaw_rate_hist", "centripetal", "other_along",
       "other_across", "other_dist", "other_speed")
SURR = ("n_15m", "n_30m", "near", "ahead_near", "ahead_closing", "left_near", "right_near")
LANE_M = 3.5


def targets(scenes, j, n_future, predictor):
    """The deviation of role ``j``'s recorded future from its prior at the horizon, (W, 2) in its
    heading frame at t0 (NaN where the scenes hold no future that long)."""
    a, H, role = scenes.arrays, scenes.n_hist, ROLES[j]
    prior = predictor.prior(scenes, j, n_future)
    if a[f"{role}_xy"].shape[1] < H + n_future:
        return np.full((scenes.n_windows, 2), np.nan)
    dev = a[f"{role}_xy"][:, H + n_future - 1] - prior[:, -1]
    return _to_frame(dev, a[f"{role}_psi"][:, H - 1])


def own_features(scenes, j, dt=0.2):
    """OWN per window (W, 10) of role ``j``."""
    a, H = scenes.arrays, scenes.n_hist
    me, other = ROLES[j], ROLES[1 - j]
    psi = a[f"{me}_psi"][:, H - 1]
    v = a[f"{me}_v"]
    acc = _to_frame((v[:, H - 1] - v[:, H - 2]) / dt, psi)
    rel = _to_frame(a[f"{other}_xy"][:, H - 1] - a[f"{me}_xy"][:, H - 1], psi)
    wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    yaw = wrap(psi - a[f"{me}_psi"][:, H - 2]) / dt
    yaw_hist = wrap(psi - a[f"{me}_psi"][:, 0]) / ((H - 1) * dt)
    speed = np.hypot(*v[:, H - 1].T)
    return np.column_stack([speed, acc, yaw, yaw_hist, speed * yaw, rel, np.hypot(*rel.T),
                            np.hypot(*a[f"{other}_v"][:, H - 1].T)])


def surroundings_features(scenes, j, dt=0.2):
    """SURR per window (W, 7) of role ``j``: the surrounding vehicles at t0 in its heading frame
    (missing ones, NaN in the scenes, count as absent)."""
    a, H = scenes.arrays, scenes.n_hist
    me = ROLES[j]
    psi, pos = a[f"{me}_psi"][:, H - 1], a[f"{me}_xy"][:, H - 1]
    rel = _to_frame(a["surr_xy"][:, :, H - 1] - pos[:, None], psi[:, None])  # (W, S, 2)
    vel = _to_frame((a["surr_xy"][:, :, H - 1] - a["surr_xy"][:, :, H - 2]) / dt, psi[:, None])
    dist = np.where(np.isfinite(rel).all(-1), np.hypot(rel[..., 0], rel[..., 1]), np.inf)
    speed = np.hypot(*a[f"{me}_v"][:, H - 1].T)

    def nearest(mask):
        d = np.where(mask, dist, np.inf)
        k = np.argmin(d, 1)
        dk = d[np.arange(len(d)), k]
        return np.where(np.isfinite(dk), np.exp(-dk / 10.0), 0.0), k, np.isfinite(dk)

    with np.errstate(invalid="ignore"):
        ahead = (rel[..., 0] > 0) & (np.abs(rel[..., 1]) < LANE_M / 2)
        left, right = rel[..., 1] > LANE_M / 2, rel[..., 1] < -LANE_M / 2
    near, _, _ = nearest(np.isfinite(dist))
    ahead_near, k, has = nearest(ahead)
    along = vel[np.arange(len(vel)), k, 0]
    closing = np.where(has & np.isfinite(along), speed - np.where(np.isfinite(along), along, 0.0), 0.0)
    return np.column_stack([(dist < 15).sum(1), (dist < 30).sum(1), near, ahead_near, closing,
                            nearest(left)[0], nearest(right)[0]]).astype(np.float64)


def surroundings_signal(predictor, train, heldout, seed=0, n_shuffles=20, n_boot=1000):
    """The held-out R² table of the module docstring, one per vehicle of the pair.

    Parameters
    ----------
    predictor : CVAEPredictor
        Its horizon and KF define the deviations.
    train, heldout : SceneSet
        Windows of other recordings each.
    seed, n_shuffles, n_boot : int

    Returns
    -------
    dict
        Per role (``pred``, ``ego``): ``r2`` with ``own``, ``own_surroundings`` and
        ``own_shuffled_surroundings``, ``gain_surroundings`` (the layout of
        :func:`~particlepred.experiments.ego_signal.table`), along and across, and its
        ``n_train``, ``n_heldout``, ``n_heldout_pairs``; ``horizon_s``, ``features``, ``n_shuffles``.
    """
    rng = np.random.default_rng(seed)
    F = predictor.n_future
    out = {"horizon_s": round(F * predictor.kf[0].dt, 6), "features": {"own": list(OWN), "surroundings": list(SURR)}}
    n_coef = len(OWN) + len(SURR) + 1
    pairs = np.unique(heldout.pair_keys(), axis=0, return_inverse=True)[1].ravel() if heldout.n_windows else None
    for j, role in enumerate(ROLES):
        parts = []
        for sc in (train, heldout):
            y = targets(sc, j, F, predictor)
            o, sx = own_features(sc, j), surroundings_features(sc, j)
            ok = np.isfinite(y).all(1) & np.isfinite(o).all(1)
            parts.append((o[ok], sx[ok], y[ok], ok))
        (o_tr, s_tr, y_tr, _), (o_te, s_te, y_te, ok_te) = parts
        if len(y_tr) < MIN_WINDOWS_PER_COEFFICIENT * n_coef or len(y_te) < MIN_WINDOWS_PER_COEFFICIENT * n_coef:
            raise DataError(f"surroundings-signal: too few {role} windows holding a {F}-step future ({len(y_tr)} "
                            f"training, {len(y_te)} held out; at least {MIN_WINDOWS_PER_COEFFICIENT * n_coef} each)")
        r_own = heldout_r2(o_tr, y_tr, o_te, y_te)
        r_full = heldout_r2(np.hstack([o_tr, s_tr]), y_tr, np.hstack([o_te, s_te]), y_te)
        shuf = shuffled_r2(o_tr, y_tr, o_te, y_te, lambda k: s_tr[k], lambda k: s_te[k], rng, n_shuffles)
        groups = np.unique(pairs[ok_te], return_inverse=True)[1].ravel()
        lo, hi = gain_interval(o_tr, s_tr, y_tr, o_te, s_te, y_te, groups, rng, n_boot)
        out[role] = {**table(r_own, r_full, shuf, lo, hi, ("along", "across"), "surroundings"),
                     "n_train": int(len(y_tr)), "n_heldout": int(len(y_te)), "n_heldout_pairs": int(groups.max()) + 1}
    out["n_shuffles"] = int(n_shuffles)
    return out
