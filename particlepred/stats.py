"""Moments of sample sets and point predictors, shared by the models' calibration, the
filter's null hypothesis and the metrics: a set's 90 % region, a predictor's RMS per axis."""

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


def rms_per_axis(pred_xy, truth_xy):
    """A point predictor's RMS error per axis at each step (F,), from (W, F, 2) against the
    truth: the σ of a Gaussian of calibrated spread around it.

    Examples
    --------
    >>> rms_per_axis(np.zeros((2, 1, 2)), np.array([[[3.0, 0.0]], [[0.0, 1.0]]]))
    array([1.58113883])
    """
    r = np.asarray(pred_xy, dtype=np.float64) - np.asarray(truth_xy, dtype=np.float64)
    return np.sqrt((r**2).mean(axis=(0, 2)))
