"""A trained CVAE with everything it needs at inference: normalisation, prior KF, route set.

A model folder holds ``weights.pt`` (tensors only, loaded with ``weights_only=True``),
``config.json`` (architecture, horizon, KF noise, scenario, training record, and the SHA-256
of ``weights.pt``, checked before the weights are read: :mod:`particlepred._integrity`), a
model card and,
once ``particlepred calibrate`` has run, ``calibration.json`` (the samples' spread, fitted on
validation: :mod:`~particlepred.learning.calibration`).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict

import numpy as np
import torch

from particlepred._atomic import atomic_path
from particlepred._integrity import sha256_file, verify_sha256
from particlepred.errors import DataError
from particlepred.learning.calibration import Calibration
from particlepred.learning.config import DIGEST_KEY, FORMAT, check_meta_keys, check_state, n_members, read_config
from particlepred.learning.cvae import CVAE, CVAEConfig, CVAEEnsemble, member_samples
from particlepred.learning.features import ROLES, NoisePrior, build_batch, kf_prior


class CVAEPredictor:
    """Sample joint (pred, ego) futures for scene windows.

    Parameters
    ----------
    model : CVAE
    x_mean, x_std : ndarray (n_x,)
        Input normalisation (training windows).
    y_std : ndarray (2, F, 2) or (L, 2, F, 2)
        Residual scale per role, step and coordinate (per uncertainty level of the model's
        :class:`~particlepred.learning.features.NoisePrior`, where it has one).
        With an ensemble (:class:`~particlepred.learning.cvae.CVAEEnsemble`) of K members, each
        of the three has a leading K axis: member k's own.
    kf : (KFConfig, KFConfig)
        Prior / baseline KF of (pred, ego), tuned on training windows.
    meta : dict
        Scenario, horizon, training record.
    """

    def __init__(self, model, x_mean, x_std, y_std, kf, meta, calibration=None):
        self.model = model.eval()
        K = self.n_members
        if K > 1 and not (len(x_mean) == len(x_std) == len(y_std) == K and np.ndim(x_mean) == 2):
            raise ValueError(f"an ensemble of {K} needs x_mean, x_std and y_std with a leading axis of {K}")
        self.x_mean, self.x_std, self.y_std = x_mean, x_std, y_std
        self.kf = tuple(kf)
        self.meta = dict(meta)
        self.calibration = calibration  # learning.calibration.Calibration, or None

    @property
    def n_future(self):
        return self.model.config.n_future

    X_CLIP = 5.0
    """Normalised inputs are clipped here: a window unlike any in training (a rare route, a
    heading flipped at standstill) must not send the decoder into extrapolation."""

    @property
    def n_members(self):
        """1 for a CVAE, K for an ensemble of K."""
        return len(self.model.members) if isinstance(self.model, CVAEEnsemble) else 1

    def tensors(self, batch):
        """The network's inputs: (x normalised, (B, n_x), or each member's side by side, (B, K n_x);
        surroundings; their mask)."""
        if self.n_members == 1:
            z = np.clip((batch.x - self.x_mean) / self.x_std, -self.X_CLIP, self.X_CLIP)
        else:
            z = np.clip((batch.x[:, None] - self.x_mean) / self.x_std, -self.X_CLIP, self.X_CLIP).reshape(len(batch.x), -1)
        x = torch.as_tensor(z, dtype=torch.float32)
        return x, torch.as_tensor(batch.surr, dtype=torch.float32), torch.as_tensor(batch.surr_mask)

    def batch(self, scenes, routeset, routes="posterior", targets=True):
        """Model inputs for ``scenes`` (see :func:`particlepred.learning.features.build_batch`);
        scenes sampled at another step than the model's are refused in one line."""
        dt = scenes.meta.get("criteria", {}).get("dt") if isinstance(scenes.meta, dict) else None
        if dt is not None and abs(float(dt) - self.kf[0].dt) > 1e-9:
            raise DataError(f"the scenes step {float(dt):g} s, the model {self.kf[0].dt:g} s: resample them or use a model of their step")
        return build_batch(scenes, routeset, self.kf, routes, self.n_future, targets,
                           surroundings=self.model.config.use_surr, noise=self.noise_prior,
                           max_curvature=self.prior_max_curvature, hist_velocity=self.hist_velocity,
                           linear=self.linear_prior)

    @property
    def hist_velocity(self):
        """Whether the model takes each vehicle's reported velocity at every history point as
        inputs (:func:`~particlepred.learning.features.build_batch`); False for a model saved
        without the key."""
        return bool(self.meta.get("hist_velocity", False))

    @property
    def prior_max_curvature(self):
        """The bound (1/m) on the turn of the prior's filtered states
        (:func:`~particlepred.kinematics.bound_turn`), or None (a model saved without one: its
        prior is the plain KF-CA extrapolation)."""
        return self.meta.get("prior_max_curvature")

    def prior(self, scenes, j, n_future=None):
        """This model's prior of role ``j`` (0 pred, 1 ego) for every window of ``scenes``,
        in x, y (W, F, 2), F = ``n_future`` (default: the model's horizon): its KF (of each
        window's uncertainty level, with a noise prior), its turn bounded, or its learned linear
        map (:attr:`linear_prior`). The KF-CA baseline is
        :func:`~particlepred.learning.features.kf_prior` without the bound."""
        return kf_prior(scenes, j, n_future or self.n_future, self.kf, self.noise_prior, self.prior_max_curvature,
                        self.linear_prior)[0]

    def y_scale(self, batch, y_std=None):
        """The residual scale of each window (W, 2, F, 2) (of a single CVAE, or of the
        ensemble member whose ``y_std`` is given: an ensemble has one per member)."""
        if y_std is None:
            if self.n_members > 1:
                raise ValueError("an ensemble's residual scale is its members': pass y_std=predictor.y_std[k]")
            y_std = self.y_std
        W = len(batch.x)
        if y_std.ndim == 3:
            return np.broadcast_to(y_std, (W,) + y_std.shape)
        return np.stack([y_std[batch.levels[:, j], j] for j in range(len(ROLES))], 1)

    def _residuals(self, batch, raw):
        """The network's normalised residuals (W, n, 2, F, 2) in metres: an ensemble's member
        by member (:func:`~particlepred.learning.cvae.member_samples`), each in its own units."""
        K = self.n_members
        if K == 1:
            return raw.double().numpy() * self.y_scale(batch)[:, None]
        raw = raw.double().numpy().copy()  # scaled in place below: never the caller's tensor
        for k in range(K):
            raw[:, member_samples(k, K)] *= self.y_scale(batch, self.y_std[k])[:, None]
        return raw

    def __copy__(self):
        """A shallow copy with its own parsed-config cache (:meth:`_parsed`): a copy whose
        ``meta`` is then given other settings must not share the original's parsed ones."""
        new = type(self).__new__(type(self))
        new.__dict__.update({k: v for k, v in self.__dict__.items() if k != "_parsed_cache"})
        return new

    def _parsed(self, key, parse):
        """``meta[key]`` parsed by ``parse``, once per config object, not once per step; None
        where the model has no such key."""
        obj = self.meta.get(key)
        if obj is None:
            return None
        cache = self.__dict__.setdefault("_parsed_cache", {})
        if key not in cache or cache[key][0] is not obj:
            cache[key] = (obj, parse(obj))
        return cache[key][1]

    @property
    def linear_prior(self):
        """The model's :class:`~particlepred.learning.linear_prior.LinearPrior`, or None (a model
        whose prior is its KF)."""
        from particlepred.learning.linear_prior import LinearPrior

        return self._parsed("linear_prior", LinearPrior.from_dict)

    @property
    def noise_prior(self):
        """The model's :class:`~particlepred.learning.features.NoisePrior`, or None (a model of
        clean tracks, its prior the one KF in ``kf``)."""
        return self._parsed("noise_prior", NoisePrior.from_dict)

    def sample(self, batch, routeset, n, generator, calibrated=True):
        """``n`` joint futures per window.

        ``calibrated``: scale the samples' spread by the model's calibration
        (:mod:`~particlepred.learning.calibration`) where it has one.

        Returns
        -------
        dict
            ``sd`` (W, n, 2, F, 2): Frenet (s, d) in the pair frame, roles (pred, ego);
            ``xy`` (W, n, 2, F, 2): Cartesian; ``routes`` (W, 2) and ``s0`` (W, 2) of the frame.
        """
        x, surr, mask = self.tensors(batch)
        return self.futures(batch, routeset, self.model.sample(x, surr, mask, n, generator), calibrated)

    def futures(self, batch, routeset, raw, calibrated=True):
        """What :meth:`sample` returns, from the network's normalised residuals ``raw``
        (W, n, 2, F, 2), a torch tensor: for a caller that draws each window's latents itself
        and decodes them in one pass (:mod:`particlepred.smc.multipair`)."""
        res = self._residuals(batch, raw)
        sd = batch.prior_sd[:, None] + res
        if calibrated and self.calibration is not None:
            sd = self.calibration.apply(sd)
        return {"sd": sd, "xy": self.to_xy(sd, batch, routeset), "routes": batch.routes, "s0": batch.s0}

    @staticmethod
    def to_xy(sd, batch, routeset):
        """Pair-frame samples (W, N, 2, F, 2) to x, y on the batch's frame routes."""
        xy = np.empty(sd.shape)
        for j in range(len(ROLES)):
            for r in np.unique(batch.routes[:, j]):
                m = batch.routes[:, j] == r
                s = sd[m, :, j, :, 0] + batch.s0[m, j, None, None]
                xy[m, :, j] = routeset.paths[r].to_cartesian(s, sd[m, :, j, :, 1])[0]
        return xy

    # -- persistence ----------------------------------------------------------------------
    def save(self, folder):
        """Write ``weights.pt`` and ``config.json`` (and ``calibration.json`` where the model has
        one) atomically into ``folder``."""
        check_meta_keys(self.meta, f"{folder}: the model's meta")  # before writing anything
        os.makedirs(folder, exist_ok=True)
        state = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        state.update(x_mean=torch.tensor(self.x_mean), x_std=torch.tensor(self.x_std), y_std=torch.tensor(self.y_std))
        with atomic_path(os.path.join(folder, "weights.pt")) as tmp:
            torch.save(state, tmp)
            digest = sha256_file(tmp)  # of the bytes that land, before the rename
        cfg = {"format": FORMAT, DIGEST_KEY: digest, "cvae": self.model.config.as_dict(),
               "kf": [asdict(k) for k in self.kf], **self.meta}
        with atomic_path(os.path.join(folder, "config.json")) as tmp:
            with open(tmp, "w") as fh:
                json.dump(cfg, fh, indent=2)
        if self.calibration is not None:  # a calibrated model stays calibrated where it is saved
            self.calibration.save(folder)
        from particlepred import _manifest

        _manifest.record(os.path.join(folder, "weights.pt"), os.path.join(folder, "config.json"))

    @classmethod
    def load(cls, folder, allow_modified=None):
        """Load a model folder; a missing, corrupt or mismatched one raises DataError.

        A file whose SHA-256 differs from the folder's manifest is refused unless
        ``allow_modified`` (or ``$PARTICLEPRED_ALLOW_MODIFIED``; :mod:`particlepred._manifest`)."""
        from particlepred import _manifest

        cpath, wpath = os.path.join(folder, "config.json"), os.path.join(folder, "weights.pt")
        for p in (cpath, wpath):
            if not os.path.exists(p):
                raise DataError(f"{p}: model file not found")
        for p in (cpath, wpath):  # before a byte of either is parsed
            _manifest.check(p, allow_modified)
        cfg, cvae, kf, n_levels, digest = read_config(cpath)  # torch-free: the CLI checks it before importing torch
        config = CVAEConfig(**cvae)
        if digest is not None:  # before torch parses a byte of it; a config without one predates the key
            verify_sha256(wpath, digest, cpath)
        try:
            state = torch.load(wpath, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise DataError(f"{wpath}: corrupt model weights ({type(exc).__name__})") from None
        if not isinstance(state, dict):
            raise DataError(f"{wpath}: corrupt model weights (not a dict of tensors)")
        odd = [k for k, v in state.items() if not (isinstance(v, torch.Tensor) and v.is_floating_point())]
        if odd:
            raise DataError(f"{wpath}: {odd[0]!r} is not a floating-point tensor")
        members = n_members(cfg)
        check_state({k: v.double().numpy() for k, v in state.items()}, wpath, cpath, cvae, n_levels, members)
        model = CVAE(config) if members == 1 else CVAEEnsemble([CVAE(config) for _ in range(members)])
        model.load_state_dict({k[6:]: v for k, v in state.items() if k.startswith("model.")})  # shapes checked above
        x_mean, x_std, y_std = (state[k].double().numpy() for k in ("x_mean", "x_std", "y_std"))
        meta = {k: v for k, v in cfg.items() if k not in ("format", DIGEST_KEY, "cvae", "kf")}
        return cls(model, x_mean, x_std, y_std, kf, meta, Calibration.load(folder, config.n_future, allow_modified))
