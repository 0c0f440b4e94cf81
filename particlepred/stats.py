"""Moments and densities of sample sets and point predictors, shared by the models'
calibration, the filter's predictive densities and the metrics: a set's 90 % region, a
predictor's RMS per axis, the 2-D Gaussian and its kernel density."""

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


def gauss_logpdf(r, S):
    """log N(r; 0, S) for residuals (..., 2) and a covariance (2, 2) or (..., 2, 2).

    Examples
    --------
    >>> round(float(gauss_logpdf(np.zeros(2), np.eye(2))), 6) == round(-float(np.log(2 * np.pi)), 6)
    True
    """
    m = np.einsum("...i,...ij,...j->...", r, np.linalg.inv(S), r)
    return -0.5 * m - np.log(2 * np.pi) - 0.5 * np.log(np.linalg.det(S))


def kde_logpdf(points, centres, weights, S):
    """log Σ_k w_k N(p; c_k, S) of points (P, 2) under kernels at centres (K, 2) with weights
    (K,) summing to 1 and one covariance S (2, 2): (P,), shifted by the nearest kernel so that
    far points do not underflow.

    Examples
    --------
    >>> c = np.zeros((3, 2))
    >>> bool(np.isclose(kde_logpdf(np.zeros((1, 2)), c, np.full(3, 1 / 3), np.eye(2))[0], -np.log(2 * np.pi)))
    True
    """
    r = np.asarray(points, dtype=np.float64)[:, None, :] - np.asarray(centres, dtype=np.float64)[None]
    m = np.einsum("pki,ij,pkj->pk", r, np.linalg.inv(S), r)
    lo = m.min(axis=1, keepdims=True)
    return (np.log(np.exp(-0.5 * (m - lo)) @ weights) - 0.5 * lo[:, 0] - np.log(2 * np.pi)
            - 0.5 * np.log(np.linalg.det(S)))
