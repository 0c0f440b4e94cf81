"""Point-prediction baselines: constant velocity, and filterpy's constant-acceleration KF.

The KF baseline is :func:`particlepred.kinematics.kf_ca`, the same filter the learned model's
prior and the planning model's nominal trajectory use (re-exported here).
"""

from __future__ import annotations

import numpy as np

from particlepred.kinematics import KFConfig, kf_ca, kf_gains, kf_state, tune_kf  # noqa: F401  (re-exported)


def constant_velocity(xy_now, v_now, n_future, dt=0.2):
    """(W, 2) positions and velocities -> (W, F, 2) constant-velocity futures."""
    t = dt * np.arange(1, n_future + 1)
    return xy_now[:, None, :] + v_now[:, None, :] * t[None, :, None]


