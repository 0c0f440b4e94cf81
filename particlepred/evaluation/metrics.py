"""Trajectory metrics: per-step RMSE, minADE/minFDE over K samples, footprint collision rate,
and the probabilistic ones: the coverage of a sample set's 90 % region and the energy score."""

from __future__ import annotations

import numpy as np

from particlepred.geometry.footprint import overlaps
from particlepred.geometry.heading import path_heading
from particlepred.stats import CHI2_2_90, mahalanobis2


def step_errors(pred_xy, gt_xy):
    """Euclidean error per window and step: (W, F, 2) x (W, F, 2) -> (W, F)."""
    return np.hypot(*(pred_xy - gt_xy).transpose(2, 0, 1))


def rmse_table(pred_xy, gt_xy):
    """(RMSE per step, std over windows of the per-step error), each a list of F floats."""
    e = step_errors(pred_xy, gt_xy)
    return np.sqrt((e**2).mean(0)).tolist(), e.std(0).tolist()


def min_ade_fde(samples_xy, gt_xy, k=6):
    """minADE and minFDE over the first ``k`` samples: (W, N, F, 2) x (W, F, 2) -> (float, float).

    Examples
    --------
    >>> gt = np.zeros((1, 3, 2))
    >>> s = np.stack([np.full((3, 2), 1.0), np.zeros((3, 2))])[None]
    >>> min_ade_fde(s, gt, k=2)
    (0.0, 0.0)
    """
    e = np.hypot(*(samples_xy[:, :k] - gt_xy[:, None]).transpose(3, 0, 1, 2))  # (W, k, F)
    return float(e.mean(-1).min(1).mean()), float(e[..., -1].min(1).mean())


def collision_rate(pred_xy, pred_psi0, pred_dims, ego_xy, ego_psi0, ego_dims):
    """Share of joint futures whose three-circle footprints overlap at any future step: the
    mean of :func:`collision_hits`."""
    return float(collision_hits(pred_xy, pred_psi0, pred_dims, ego_xy, ego_psi0, ego_dims).mean())


def collision_hits(pred_xy, pred_psi0, pred_dims, ego_xy, ego_psi0, ego_dims):
    """Whether each joint future's three-circle footprints overlap at any future step (W, N).

    Parameters
    ----------
    pred_xy, ego_xy : ndarray, shape (W, N, F + 1, 2)
        Current position then the future, N joint samples per window.
    pred_psi0, ego_psi0 : ndarray, shape (W,)
        Current headings (used while a vehicle stands still).
    pred_dims, ego_dims : ndarray, shape (W, 2)
    """
    hp = path_heading(pred_xy, np.broadcast_to(pred_psi0[:, None], pred_xy.shape[:2]))
    he = path_heading(ego_xy, np.broadcast_to(ego_psi0[:, None], ego_xy.shape[:2]))
    hit = overlaps(
        pred_xy[..., 1:, :], hp, pred_dims[:, None, 0], pred_dims[:, None, 1],
        ego_xy[..., 1:, :], he, ego_dims[:, None, 0], ego_dims[:, None, 1],
    )
    return np.asarray(hit, dtype=bool).reshape(pred_xy.shape[:2])


def coverage90(samples, truth):
    """Per step, whether the truth lies in the set's 90 % region: the sample-covariance ellipse
    of the set's positions at that step (the Gaussian 90 % region of its first two moments).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> s = rng.standard_normal((4000, 500, 1, 2))
    >>> t = rng.standard_normal((4000, 1, 2))
    >>> round(float(coverage90(s, t).mean()), 2)
    0.9
    """
    return mahalanobis2(samples, truth) <= CHI2_2_90


def energy_score(samples, truth, rng, m=200):
    """Energy score of trajectories (N, F, 2) against the truth (F, 2), on ``m`` of them (the
    whole trajectory as one vector; lower is better)."""
    x = samples[rng.choice(len(samples), min(m, len(samples)), replace=False)].reshape(-1, truth.size)
    return _energy(x, truth.reshape(-1))


def energy_score_steps(samples, truth, rng, m=200):
    """Energy score per step (F,) of positions (N, F, 2) against the truth (F, 2)."""
    x = samples[rng.choice(len(samples), min(m, len(samples)), replace=False)]
    return np.array([_energy(x[:, t], truth[t]) for t in range(truth.shape[0])])


def _energy(x, y):
    k = len(x)
    a = np.linalg.norm(x - y, axis=1).mean()
    b = np.linalg.norm(x[:, None] - x[None], axis=-1).sum() / max(k * (k - 1), 1)  # the unbiased pair term
    return float(a - 0.5 * b)
