"""Moments of sample sets: the one definition of a set's 90 % region, shared by the models'
calibration and the metrics."""

from __future__ import annotations

import numpy as np

CHI2_2_90 = 4.605170185988091  # the chi-square 90 % quantile, 2 degrees of freedom


def mahalanobis2(samples, truth):
    """Squared Mahalanobis distance of the truth (..., F, 2) from the sample set (..., N, F, 2)
    per step, in the set's own sample covariance: (..., F)."""
    x = np.asarray(samples, dtype=np.float64)
    mu = x.mean(-3)
    dev = x - mu[..., None, :, :]
    c = np.einsum("...nfi,...nfj->...fij", dev, dev) / max(x.shape[-3] - 1, 1) + 1e-8 * np.eye(2)
    r = np.asarray(truth, dtype=np.float64) - mu
    return np.einsum("...fi,...fij,...fj->...f", r, np.linalg.inv(c), r)
