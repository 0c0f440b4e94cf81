"""Headings along trajectories, from their own steps (the prediction filter's collision check
and the metrics both need them, so they live below both)."""

from __future__ import annotations

import numpy as np


MOVING_M_S = 0.5
"""m/s: at or below it a velocity's direction is noise, and :func:`velocity_heading` keeps the
given heading."""


def velocity_heading(v, psi, moving=MOVING_M_S):
    """The direction of velocities ``v`` (..., 2), ``psi`` (...) where the speed is at most
    ``moving`` m/s: the heading a tracker reports from its velocity, and the frame of a history's
    velocities (:func:`~particlepred.learning.features.velocity_history`).

    Examples
    --------
    >>> velocity_heading(np.array([[0.0, 2.0], [0.1, 0.0]]), np.array([0.0, 1.0])).round(4).tolist()
    [1.5708, 1.0]
    """
    v = np.asarray(v, dtype=np.float64)
    speed = np.hypot(v[..., 0], v[..., 1])
    return np.where(speed > moving, np.arctan2(v[..., 1], v[..., 0]), psi)


def path_heading(xy, psi_now):
    """Heading along trajectories (..., F, 2) from their steps; ``psi_now`` (...) where a step is ~0.

    The first step's direction comes from the displacement from the current position, so the
    current position must be the trajectory's element 0.
    """
    step = np.diff(xy, axis=-2)
    h = np.arctan2(step[..., 1], step[..., 0])
    moving = np.hypot(step[..., 0], step[..., 1]) > 0.05
    h = np.where(moving, h, np.asarray(psi_now)[..., None])
    return h
