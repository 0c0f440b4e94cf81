"""Headings along trajectories, from their own steps (the prediction filter's collision check
and the metrics both need them, so they live below both)."""

from __future__ import annotations

import numpy as np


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
