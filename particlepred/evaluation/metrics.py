"""Trajectory metrics: per-step RMSE, minADE/minFDE over K samples, footprint collision rate."""

from __future__ import annotations

import numpy as np

from particlepred.geometry.footprint import overlaps
from particlepred.geometry.heading import path_heading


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
    """Share of joint futures whose three-circle footprints overlap at any future step.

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
    return float(hit.mean())
