"""A learned linear prior: the least-squares predictor of the future from the whole history.

The KF-CA prior reads a history through a constant-acceleration model and a velocity at the
first point only. A recording (or a tracker) reports a velocity at every point too, and the
two readings together say more than six positions do: on the validation recordings 028–031, at
1 s, a linear map from the history's positions and velocities to the future misses the pred by
0.055 m (ego 0.089 m), where the tuned KF-CA misses it by 0.247 m (0.244 m) and the same map on
the positions alone by 0.111 m (0.146 m). :class:`LinearPrior` is that map, fitted by
least squares on the training windows, one per role and per tracker uncertainty level (a tracked
history's errors are correlated in time; a map fitted on histories of its level weights them as
that level's tracker made them). The CVAE decodes its residuals on it in place of the KF's.

Inputs, per window and role, in the frame of the last reported velocity
(:func:`~particlepred.geometry.heading.velocity_heading`): the history's positions relative to
the current one, every reported velocity, and a constant. Outputs: the future positions
relative to the current one, in that frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from particlepred.geometry.heading import velocity_heading

MIN_WINDOWS = 50  # a level with fewer training windows for a role takes the nearest fitted level


def n_design(n_hist):
    """Width of the design row: (H - 1) relative positions and H velocities, each 2-D, and 1."""
    return 2 * (n_hist - 1) + 2 * n_hist + 1


def design(scenes, role):
    """Design rows (W, D) of ``role``'s histories, with the rotation world → local (W, 2, 2) and
    the current positions (W, 2) that map a prediction back.

    Examples
    --------
    >>> from particlepred.resources import embedded_scenes
    >>> _, sc = embedded_scenes()
    >>> X, R, now = design(sc, "pred")
    >>> X.shape[1] == n_design(sc.n_hist), bool(np.allclose(X[:, -1], 1.0))
    (True, True)
    """
    a, H = scenes.arrays, scenes.n_hist
    xy, v, psi = a[f"{role}_xy"][:, :H], a[f"{role}_v"][:, :H], a[f"{role}_psi"][:, :H]
    h = velocity_heading(v[:, -1], psi[:, -1])
    c, s = np.cos(h), np.sin(h)
    R = np.empty((len(xy), 2, 2))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, s, -s, c
    now = xy[:, -1]
    rel = np.einsum("wij,wtj->wti", R, xy[:, :-1] - now[:, None])
    vel = np.einsum("wij,wtj->wti", R, v)
    X = np.concatenate([rel.reshape(len(xy), -1), vel.reshape(len(xy), -1), np.ones((len(xy), 1))], 1)
    return X, R, now


@dataclass(frozen=True)
class LinearPrior:
    """Least-squares maps from a history's design row to its future, per role and uncertainty level.

    Attributes
    ----------
    weights : ndarray, shape (2, L, D, 2F)
        Roles (pred, ego), L levels (1 without a noise prior; else the
        :class:`~particlepred.learning.features.NoisePrior`'s), D :func:`n_design`, F steps
        (x, y interleaved in the local frame).

    Examples
    --------
    >>> import numpy as np
    >>> from particlepred.resources import embedded_scenes
    >>> _, sc = embedded_scenes()
    >>> lp = fit_linear_prior(sc, None, 5)
    >>> lp.predict(sc, 0, 5, np.zeros(sc.n_windows, int)).shape == (sc.n_windows, 5, 2)
    True
    >>> LinearPrior.from_dict(lp.as_dict()).weights.tolist() == lp.weights.tolist()
    True
    """

    weights: np.ndarray

    @property
    def n_future(self):
        return self.weights.shape[-1] // 2

    def predict(self, scenes, j, n_future, level):
        """Role ``j``'s (0 pred, 1 ego) prior in x, y (W, n_future, 2), each window by its
        ``level`` (W,) map; a shorter ``n_future`` than the fit's takes its first steps."""
        if n_future > self.n_future:
            raise ValueError(f"the linear prior was fitted for {self.n_future} steps, asked for {n_future}")
        X, R, now = design(scenes, ("pred", "ego")[j])
        W = self.weights[j][np.asarray(level, dtype=np.int64)]  # (W, D, 2F)
        local = np.einsum("wd,wdk->wk", X, W).reshape(len(X), -1, 2)[:, :n_future]
        return np.einsum("wji,wtj->wti", R, local) + now[:, None]

    def as_dict(self):
        return {"weights": self.weights.tolist()}

    @classmethod
    def from_dict(cls, obj):
        return cls(np.asarray(obj["weights"], dtype=np.float64))


def fit_linear_prior(scenes, noise, n_future):
    """Fit a :class:`LinearPrior` on the training windows ``scenes`` (their first ``n_future``
    future steps), per role and per ``noise`` level (a NoisePrior, or None for one map).

    Windows with a missing value are left out; a level a role has fewer than
    :data:`MIN_WINDOWS` windows of takes the nearest level fitted. The fit is the minimum-norm
    least-squares solution (``numpy.linalg.lstsq``), so a design column that carries nothing
    (a history whose velocities are its positions' differences) costs no tuning constant.
    """
    from particlepred.scenes.dataset import pos_std

    a, H = scenes.arrays, scenes.n_hist
    D = n_design(H)
    n_levels = 1 if noise is None else len(noise.pos_std)
    out = np.zeros((2, n_levels, D, 2 * n_future))
    for j, role in enumerate(("pred", "ego")):
        X, R, now = design(scenes, role)
        Y = np.einsum("wij,wtj->wti", R, a[f"{role}_xy"][:, H : H + n_future] - now[:, None]).reshape(len(X), -1)
        ok = np.isfinite(X).all(1) & np.isfinite(Y).all(1)
        level = np.zeros(len(X), np.int64) if noise is None else noise.index(pos_std(scenes, role))
        fitted = []
        for k in range(n_levels):
            m = ok & (level == k)
            if m.sum() < MIN_WINDOWS:
                continue
            out[j, k] = np.linalg.lstsq(X[m], Y[m], rcond=None)[0]
            fitted.append(k)
        if not fitted:
            raise ValueError(f"the linear prior needs at least {MIN_WINDOWS} complete {role} windows, got {int(ok.sum())}")
        for k in set(range(n_levels)) - set(fitted):
            out[j, k] = out[j, min(fitted, key=lambda f: abs(f - k))]
    return LinearPrior(out)
