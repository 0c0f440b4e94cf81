"""The CVAE's spread, calibrated on validation recordings.

A CVAE trained on the ELBO is not calibrated by construction: on the validation recordings the
90 % region of the 1 s model's samples holds 76–84 % of the recorded futures. The region is the
sample-covariance ellipse of the set's positions at each step
(:func:`~particlepred.stats.mahalanobis2`).

:func:`fit_calibration` fits one factor per role and step that scales the samples' deviation
from their mean so that the validation windows' coverage is 90 %: for a scale c the
ellipse's squared Mahalanobis distances shrink by c², so c² is the 90 % quantile of those
distances over the χ²₂ 90 % quantile. The samples are scaled in the pair frame (s, d), where
the network decodes them, and re-mapped to x, y; because the map is not linear, the fit is
repeated once on the scaled samples. The mean, and with it every RMSE, is unchanged.

It also calibrates the reference every probabilistic claim is measured against: a KF-CA
Gaussian, N(KF-CA_t, σ_t² I), σ_t the KF-CA prior's RMS error per axis on the same windows.

The result lives beside the weights as ``calibration.json`` and :meth:`CVAEPredictor.load
<particlepred.learning.predictor.CVAEPredictor.load>` applies it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from particlepred._atomic import atomic_path
from particlepred._integrity import is_int, number_list
from particlepred.errors import DataError
from particlepred.stats import CHI2_2_90, mahalanobis2, rms_per_axis
from particlepred.learning.features import ROLES

FORMAT = "particlepred-calibration-1"
FILE = "calibration.json"
# a spread factor of 1e308 (or a KF sigma of 1e308 m) is no calibration: both stay in these bounds
BOUNDS = {"scale": (1e-6, 1e6), "kf_sigma": (1e-6, 1e6)}  # wide: a small or early model may need large scales; finite and > 0 is the point
META = {"n_windows": lambda v: is_int(v, 1, 10**9), "n_samples": lambda v: is_int(v, 1, 10**9),
        "seed": lambda v: is_int(v, 0, 2**64), "files": lambda v: isinstance(v, list) and all(isinstance(f, str) for f in v),
        "scenario": lambda v: isinstance(v, str), "command": lambda v: isinstance(v, str)}
KEYS = {"format", "scale", "kf_sigma", *META}


@dataclass
class Calibration:
    """Spread factors of a model's samples and the KF-CA Gaussian's σ, per role and step.

    Attributes
    ----------
    scale : ndarray (2, F)
        Roles (pred, ego): the factor on each sample's deviation from the set's mean.
    kf_sigma : ndarray (2, F)
        The calibrated KF-CA Gaussian's σ per axis, m.
    meta : dict
        Where it was fitted (recordings, sample count, command).
    """

    scale: np.ndarray
    kf_sigma: np.ndarray
    meta: dict = field(default_factory=dict)

    def apply(self, sd):
        """Scale samples (W, N, 2, F, 2) about their per-window mean, per role and step."""
        mu = sd.mean(1, keepdims=True)
        return mu + self.scale[None, None, :, :, None] * (sd - mu)

    def save(self, folder):
        obj = {"format": FORMAT, "scale": dict(zip(ROLES, self.scale.tolist())),
               "kf_sigma": dict(zip(ROLES, self.kf_sigma.tolist())), **self.meta}
        with atomic_path(os.path.join(folder, FILE)) as tmp:
            with open(tmp, "w") as fh:
                json.dump(obj, fh, indent=2)
                fh.write("\n")
        from particlepred import _manifest

        _manifest.record(os.path.join(folder, FILE))

    @classmethod
    def load(cls, folder, n_future, allow_modified=None):
        """The folder's calibration, or None where it has none; a corrupt one is one DataError
        line (a modified one too, unless ``allow_modified``: :mod:`particlepred._manifest`)."""
        from particlepred import _manifest

        path = os.path.join(folder, FILE)
        if not os.path.lexists(path):  # a dangling link or a loop is a broken calibration, not none
            return None
        if os.path.exists(path):
            _manifest.check(path, allow_modified)
        try:
            with open(path) as fh:
                obj = json.load(fh)
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: corrupt calibration ({type(exc).__name__}: {exc})") from None
        if not isinstance(obj, dict) or obj.get("format") != FORMAT:
            raise DataError(f"{path}: corrupt calibration (not a {FORMAT} file)")
        unknown = sorted(set(obj) - KEYS)
        if unknown:
            raise DataError(f"{path}: unknown field {unknown[0]!r}")
        arrs = []
        for key in ("scale", "kf_sigma"):
            block = obj.get(key)
            if not (isinstance(block, dict) and set(block) == set(ROLES)):
                raise DataError(f"{path}: corrupt calibration ({key} must map exactly the roles {', '.join(ROLES)})")
            lo, hi = BOUNDS[key]
            try:
                arrs.append(np.array([number_list(block[r], n_future, f"{key} {r}", lo, hi) for r in ROLES]))
            except DataError as exc:
                raise DataError(f"{path}: {key} must hold {n_future} finite values > 0 per role ({exc})") from None
        for key, kind in META.items():
            if key in obj and not kind(obj[key]):
                raise DataError(f"{path}: {key} has the wrong type or range, got {obj[key]!r}")
        meta = {k: v for k, v in obj.items() if k not in ("format", "scale", "kf_sigma")}
        return cls(arrs[0], arrs[1], meta)


def _scale_for(xy, truth):
    """The factor per step that puts 90 % of the truths inside the set's ellipse: (F,)."""
    m2 = mahalanobis2(xy, truth)
    return np.sqrt(np.quantile(m2, 0.9, axis=0) / CHI2_2_90)


def fit_calibration(predictor, scenes, routeset, n_samples=100, seed=0):
    """Fit a :class:`Calibration` of ``predictor`` on ``scenes`` (validation recordings).

    Parameters
    ----------
    predictor : CVAEPredictor
    scenes : SceneSet
        Windows holding the model's whole future.
    routeset : RouteSet
    n_samples : int
    seed : int
    """
    import torch

    from particlepred.learning.features import kf_prior

    a, H, F = scenes.arrays, scenes.n_hist, predictor.n_future
    if scenes.n_windows == 0 or a["pred_xy"].shape[1] - H < F:
        raise DataError(f"calibration needs windows with {F} future steps")
    batch = predictor.batch(scenes, routeset, "posterior", targets=False)
    out = predictor.sample(batch, routeset, n_samples, torch.Generator().manual_seed(seed), calibrated=False)
    truth = np.stack([a[f"{r}_xy"][:, H : H + F] for r in ROLES], 1)  # (W, 2, F, 2)
    scale = np.ones((2, F))
    for _ in range(2):  # once on the raw samples, once more on the scaled ones (the frame is curved)
        cal = Calibration(scale, np.ones((2, F)))
        xy = predictor.to_xy(cal.apply(out["sd"]), batch, routeset)
        scale = scale * np.stack([_scale_for(xy[:, :, j], truth[:, j]) for j in range(2)])
    sigma = np.stack([rms_per_axis(kf_prior(scenes, j, F, predictor.kf, predictor.noise_prior)[0], truth[:, j])
                      for j in range(len(ROLES))])
    meta = {"n_windows": int(scenes.n_windows), "n_samples": int(n_samples), "seed": int(seed),
            "files": [os.path.basename(str(f)) for f in scenes.meta.get("files", [])]}
    if not (np.isfinite(scale).all() and math.isfinite(float(sigma.sum()))):
        raise DataError("calibration produced non-finite factors (too few windows?)")
    return Calibration(scale, np.maximum(sigma, 1e-4), meta)
