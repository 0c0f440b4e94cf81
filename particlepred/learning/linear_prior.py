"""A learned linear prior for tracked histories: the least-squares predictor of the future from
the tracker's positions and velocities.

A tracker's successive estimates are filtered, so their errors are correlated in time, and it
reports a velocity at every point. The noise-aware KF prior
(:class:`~particlepred.learning.features.NoisePrior`) copes by trusting each position less,
with (q, r) tuned per level; it still reads the velocity at the first point only.
:class:`LinearPrior` instead fits, per role and per tracked uncertainty level, the linear map from
a history's positions and velocities to its future that is best on that level's training windows:
it weights each estimate by how its errors are correlated with the others', as the training
tracker made them. On the validation recordings 028–031 at 10 cm of tracker noise the map misses
the pred at 1 s by 0.82 m where the level's tuned KF misses by 1.03 m, and it stays ahead with a
tracker of four times less or more process noise than the one it was fitted behind (0.92 /
0.89 m against 0.99 / 1.08 m) and with 0.1 m/s of extra velocity noise (0.86 against 1.03 m).

The clean level (the recordings' own smoothed tracks, reported std 0) keeps its KF. There, a
free linear map learns the recordings' post-processing rather than the motion: the same fit
misses the pred by 0.055 m at 1 s on the recordings, and by 3.7 m once their velocities carry
5 cm/s of noise, where the KF misses by 0.247 m (``benchmarks/linear_prior_sensitivity.py``).

Inputs, per window and role, in the frame of the last reported velocity
(:func:`~particlepred.geometry.heading.velocity_heading`): the history's positions relative to
the current one and every reported velocity; no constant, so a vehicle at rest is predicted at
rest. Outputs: the future positions relative to the current one, in that frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from particlepred.errors import ParticlepredError
from particlepred.geometry.heading import velocity_heading
from particlepred.learning.features import _rot

MIN_WINDOWS = 500  # a tracked level with fewer training windows for a role takes the nearest fitted level


def n_design(n_hist):
    """Width of a design row: (H - 1) relative positions and H velocities, each 2-D.

    Examples
    --------
    >>> n_design(6)
    22
    """
    return 2 * (n_hist - 1) + 2 * n_hist


def design(scenes, role):
    """Design rows of ``role``'s histories.

    Parameters
    ----------
    scenes : SceneSet
    role : {"pred", "ego"}

    Returns
    -------
    X : ndarray, shape (W, D)
        :func:`n_design` columns per window.
    heading : ndarray, shape (W,)
        Each window's local frame: the direction of its last reported velocity.
    now : ndarray, shape (W, 2)
        The current positions, which map a prediction back.

    Examples
    --------
    >>> from particlepred.resources import embedded_scenes
    >>> _, sc = embedded_scenes()
    >>> X, heading, now = design(sc, "pred")
    >>> X.shape[1] == n_design(sc.n_hist)
    True
    """
    a, H = scenes.arrays, scenes.n_hist
    xy, v, psi = a[f"{role}_xy"][:, :H], a[f"{role}_v"][:, :H], a[f"{role}_psi"][:, :H]
    h = velocity_heading(v[:, -1], psi[:, -1])
    now = xy[:, -1]
    rel = _rot(xy[:, :-1] - now[:, None], h[:, None])
    vel = _rot(v, h[:, None])  # = features.velocity_history(v, psi[:, -1]), its heading computed once
    return np.concatenate([rel.reshape(len(xy), -1), vel.reshape(len(xy), -1)], 1), h, now


@dataclass(frozen=True)
class LinearPrior:
    """Least-squares maps from a history's design row to its future, per role and level.

    Attributes
    ----------
    weights : ndarray, shape (2, L, D, 2F)
        Roles (pred, ego), the L levels of the model's
        :class:`~particlepred.learning.features.NoisePrior`, D :func:`n_design`, F steps (x, y
        interleaved, in the local frame).
    used : tuple of bool
        Per level, whether its windows take the map (False: the level's KF; the clean level).

    Examples
    --------
    >>> import numpy as np
    >>> lp = LinearPrior(np.zeros((2, 2, n_design(6), 10)), (False, True))
    >>> lp.n_future, LinearPrior.from_dict(lp.as_dict()).used
    (5, (False, True))
    """

    weights: np.ndarray
    used: tuple

    @property
    def n_future(self):
        """Steps the maps were fitted for (F)."""
        return self.weights.shape[-1] // 2

    def predict(self, scenes, j, n_future, level):
        """Role ``j``'s (0 pred, 1 ego) map in x, y.

        Parameters
        ----------
        scenes : SceneSet
        j : int
        n_future : int
            At most the fit's steps; a shorter horizon takes the first ones.
        level : ndarray of int, shape (W,)
            Each window's level.

        Returns
        -------
        ndarray, shape (W, n_future, 2)
            NaN for the windows of a level the map is not used at.

        Raises
        ------
        ParticlepredError
            For more steps than the fit's, or histories of another length.

        Examples
        --------
        >>> import numpy as np
        >>> from particlepred.resources import embedded_scenes
        >>> _, sc = embedded_scenes()
        >>> lp = LinearPrior(np.zeros((2, 2, n_design(sc.n_hist), 10)), (False, True))
        >>> out = lp.predict(sc, 0, 5, np.ones(sc.n_windows, int))  # a zero map: every window stays put
        >>> bool(np.allclose(out, sc.pred_xy[:, sc.n_hist - 1 : sc.n_hist]))
        True
        """
        if n_future > self.n_future:
            raise ParticlepredError(f"the linear prior was fitted for {self.n_future} steps, asked for {n_future}")
        X, h, now = design(scenes, ("pred", "ego")[j])
        if X.shape[1] != self.weights.shape[2]:
            raise ParticlepredError(f"the linear prior reads histories of {(self.weights.shape[2] + 2) // 4} points, "
                                    f"got {scenes.n_hist}")
        level = np.asarray(level, dtype=np.int64)
        local = np.full((len(X), 2 * self.n_future), np.nan)
        for lv in np.unique(level):  # one weight matrix per level, never one per window
            if self.used[lv]:
                m = level == lv
                local[m] = X[m] @ self.weights[j, lv]
        local = local.reshape(len(X), -1, 2)[:, :n_future]
        return _rot(local, -h[:, None]) + now[:, None]  # back to x, y

    def as_dict(self):
        """The JSON form a model's ``config.json`` holds (``linear_prior``)."""
        return {"weights": self.weights.tolist(), "used": list(self.used)}

    @classmethod
    def from_dict(cls, obj):
        """The inverse of :meth:`as_dict` (the loader checks the object first:
        :mod:`particlepred.learning.config`)."""
        return cls(np.asarray(obj["weights"], dtype=np.float64), tuple(bool(u) for u in obj["used"]))


def fit_linear_prior(scenes, noise, n_future):
    """Fit a :class:`LinearPrior` on training windows, per role and per tracked level.

    Parameters
    ----------
    scenes : SceneSet
        Training windows with at least ``n_future`` future steps, clean and tracked.
    noise : NoisePrior
        The levels (the model's own); its clean level is never mapped.
    n_future : int

    Returns
    -------
    LinearPrior

    Windows with a missing value are left out. A tracked level a role has fewer than
    :data:`MIN_WINDOWS` windows of takes the nearest fitted tracked level. The fit is the
    least-squares solution (``numpy.linalg.lstsq``): tracked histories' noise keeps the design
    well conditioned, so no regularising constant is needed.

    Raises
    ------
    ParticlepredError
        Without a noise prior, or where no tracked level has enough windows for a role.

    Examples
    --------
    >>> import numpy as np
    >>> from particlepred.kinematics import KFConfig
    >>> from particlepred.learning.augment import tracked_histories
    >>> from particlepred.learning.features import NoisePrior
    >>> from particlepred.resources import embedded_scenes
    >>> _, sc = embedded_scenes()
    >>> many = sc.take(np.tile(np.arange(sc.n_windows), 3))
    >>> tracked = tracked_histories(many, 0.1, np.random.default_rng(0), exact=True)
    >>> noise = NoisePrior((0.0, 0.09), ((KFConfig(),) * 2, (KFConfig(),) * 2))
    >>> fit_linear_prior(tracked, noise, 5).used
    (False, True)
    """
    from particlepred.scenes.dataset import pos_std

    if noise is None:
        raise ParticlepredError("a linear prior is fitted on tracked histories: train with a noise prior "
                                "(--noise-aware --tracker-noise)")
    a, H = scenes.arrays, scenes.n_hist
    D, L = n_design(H), len(noise.pos_std)
    used = tuple(float(s) > 0 for s in noise.pos_std)
    out = np.zeros((2, L, D, 2 * n_future))
    for j, role in enumerate(("pred", "ego")):
        X, h, now = design(scenes, role)
        Y = _rot(a[f"{role}_xy"][:, H : H + n_future] - now[:, None], h[:, None]).reshape(len(X), -1)
        ok = np.isfinite(X).all(1) & np.isfinite(Y).all(1)
        level = noise.index(pos_std(scenes, role))
        fitted = []
        for k in range(L):
            m = ok & (level == k)
            if used[k] and m.sum() >= MIN_WINDOWS:
                out[j, k] = np.linalg.lstsq(X[m], Y[m], rcond=None)[0]
                fitted.append(k)
        if not fitted:
            raise ParticlepredError(f"the linear prior needs {MIN_WINDOWS} complete tracked {role} windows at one "
                                    f"level at least; the training set has none that many")
        for k in range(L):
            if used[k] and k not in fitted:
                out[j, k] = out[j, min(fitted, key=lambda f: abs(f - k))]
    return LinearPrior(out, used)
