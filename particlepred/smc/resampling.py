"""Resampling schemes: ``(log_weights (N,), generator) -> indices (N,)``.

Systematic resampling is the default: one uniform draw, lowest variance of the simple schemes,
O(N) with ``searchsorted``. filterpy's functions are accepted too through
:func:`from_filterpy`; they draw from numpy's global generator, so the adapter seeds that from
the caller's generator first (the filter's output stays reproducible, the global state is
changed, which the docstring says). filterpy's ``residual_resample`` is biased (filterpy issue
290); :func:`residual` here is not.
"""

from __future__ import annotations

import numpy as np


def normalized(log_weights):
    """Weights from log-weights, stable when all of them underflow (then uniform).

    Examples
    --------
    >>> normalized(np.array([-1e6, -1e6])).tolist()
    [0.5, 0.5]
    """
    lw = np.asarray(log_weights, dtype=np.float64)
    finite = np.isfinite(lw)
    if not finite.any():
        return np.full(len(lw), 1.0 / len(lw))
    lw = np.where(finite, lw, -np.inf)
    w = np.exp(lw - lw.max())
    return w / w.sum()


def ess(log_weights):
    """Effective sample size 1 / Σ w²."""
    w = normalized(log_weights)
    return float(1.0 / np.sum(w**2))


def systematic(log_weights, generator, n=None):
    """Systematic resampling with one uniform from ``generator``.

    Examples
    --------
    >>> systematic(np.log([0.5, 0.25, 0.25]), np.random.default_rng(0), n=4).tolist()
    [0, 0, 1, 2]
    """
    w = normalized(log_weights)
    n = len(w) if n is None else n
    u = (generator.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(np.cumsum(w), u, side="right"), len(w) - 1)


def multinomial(log_weights, generator, n=None):
    """Independent draws."""
    w = normalized(log_weights)
    n = len(w) if n is None else n
    return np.minimum(np.searchsorted(np.cumsum(w), generator.random(n), side="right"), len(w) - 1)


def residual(log_weights, generator, n=None):
    """Residual resampling: floor(n w) copies, the remainder drawn multinomially."""
    w = normalized(log_weights)
    n = len(w) if n is None else n
    counts = np.floor(n * w).astype(int)
    rest = n - counts.sum()
    if rest:
        r = n * w - counts
        counts += np.bincount(multinomial(np.log(np.maximum(r, 1e-300)), generator, rest), minlength=len(w))
    return np.repeat(np.arange(len(w)), counts)


def from_filterpy(fn):
    """Wrap a filterpy resampler (``fn(weights) -> indices``) into this module's signature."""

    def resample(log_weights, generator, n=None):
        np.random.seed(int(generator.integers(2**32)))
        return np.asarray(fn(normalized(log_weights)), dtype=int)

    resample.__name__ = f"filterpy_{fn.__name__}"
    return resample
