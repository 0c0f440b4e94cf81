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
from particlepred._integrity import checked_digest, sha256_file, verify_sha256
from particlepred._integrity import KF_SCHEMA, checked_fields, is_int, is_number, number_list, str_list
from particlepred.errors import DataError
from particlepred.kinematics import KFConfig
from particlepred.learning.calibration import Calibration
from particlepred.learning.cvae import CVAE, CVAEConfig
from particlepred.learning.features import ROLES, NoisePrior, build_batch

FORMAT = "particlepred-cvae-1"
DIGEST_KEY = "weights_sha256"  # config.json: the SHA-256 of weights.pt

# field -> (type, low, high): checked before anything is allocated (a "hidden" of 100000 would
# ask for tens of GB), so a bad config is one line, not a crash in the first step
CVAE_SCHEMA = {"n_x": (int, 1, 4096), "n_future": (int, 1, 50), "n_surr_feat": (int, 1, 256), "z_dim": (int, 1, 256),
               "hidden": (int, 1, 2048), "surr_hidden": (int, 1, 1024), "dropout": (float, 0.0, 0.99),
               "beta": (float, 0.0, 1e3), "use_surr": (bool, None, None)}
STEP_S = 0.2  # the recordings' model step (5 Hz); a model's own is its prior KF's dt, one for all its filters
# the training record beside the architecture (config.json's other keys), each of its type
META_TYPES = {"scenario": str, "routeset": str, "command": str, "train_files": list, "val_files": list,
              "train_config": dict, "history": dict}


def _checked_fields(obj, schema, where):
    """``obj`` (a dict) against ``schema``: known keys only, every one present, each of its type and in range."""
    return checked_fields(obj, schema, where, required=True)


def _checked_noise_prior(obj, where, step=STEP_S):
    """The ``noise_prior`` of a noise-aware model: levels and one complete KF per role and level."""
    if not isinstance(obj, dict):
        raise DataError(f"{where}: expected an object, got {type(obj).__name__}")
    extra, missing = sorted(set(obj) - {"pos_std", "kf"}), sorted({"pos_std", "kf"} - set(obj))
    if extra or missing:
        raise DataError(f"{where}: " + (f"unknown field {extra[0]!r}" if extra else f"missing field {missing[0]!r}"))
    levels = number_list(obj["pos_std"], None, f"{where}: pos_std", 0.0, 100.0)
    if levels != sorted(set(levels)):
        raise DataError(f"{where}: pos_std must be distinct levels in increasing order")
    kf = obj["kf"]
    if not (isinstance(kf, list) and len(kf) == 2 and all(isinstance(r, list) and len(r) == len(levels) for r in kf)):
        raise DataError(f"{where}: kf must list {len(levels)} filters per role (pred, ego)")
    for role in kf:
        for k in role:
            _checked_fields(k, KF_SCHEMA, f"{where}: kf")
            if abs(k["dt"] - step) > 1e-9:
                raise DataError(f"{where}: kf dt must be the model's step {step:g} s, got {k['dt']!r}")
    return len(levels)


def _checked_meta(cfg, config, cpath, step=STEP_S):
    """The training record: each known key of its type, the horizon that of ``n_future``."""
    for key, kind in META_TYPES.items():
        if key in cfg and not isinstance(cfg[key], kind):
            raise DataError(f"{cpath}: {key} must be a {kind.__name__}, got {cfg[key]!r}")
    for key in ("train_files", "val_files"):
        if key in cfg:
            str_list(cfg[key], f"{cpath}: {key}")
    if "horizon_s" in cfg:
        h = cfg["horizon_s"]
        if not (is_number(h) and abs(h - config.n_future * step) < 1e-6):
            raise DataError(f"{cpath}: horizon_s must be {config.n_future * step:g} "
                            f"(n_future {config.n_future} steps of {step:g} s), got {h!r}")
    for key in ("n_train_windows", "n_val_windows"):
        if key in cfg and not is_int(cfg[key], 0, 10**9):
            raise DataError(f"{cpath}: {key} must be an integer >= 0, got {cfg[key]!r}")
    if cfg.get("exclude_entrance") is not None and not is_int(cfg["exclude_entrance"], 0, 10**12):
        raise DataError(f"{cpath}: exclude_entrance must be a lanelet id or null, got {cfg['exclude_entrance']!r}")
    if "tracker_noise_m" in cfg and not is_number(cfg["tracker_noise_m"], 0.0, 100.0):
        raise DataError(f"{cpath}: tracker_noise_m must be a number in [0, 100], got {cfg['tracker_noise_m']!r}")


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
    kf : (KFConfig, KFConfig)
        Prior / baseline KF of (pred, ego), tuned on training windows.
    meta : dict
        Scenario, horizon, training record.
    """

    def __init__(self, model, x_mean, x_std, y_std, kf, meta, calibration=None):
        self.model = model.eval()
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

    def tensors(self, batch):
        z = np.clip((batch.x - self.x_mean) / self.x_std, -self.X_CLIP, self.X_CLIP)
        x = torch.as_tensor(z, dtype=torch.float32)
        return x, torch.as_tensor(batch.surr, dtype=torch.float32), torch.as_tensor(batch.surr_mask)

    def batch(self, scenes, routeset, routes="posterior", targets=True):
        """Model inputs for ``scenes`` (see :func:`particlepred.learning.features.build_batch`);
        scenes sampled at another step than the model's are refused in one line."""
        dt = scenes.meta.get("criteria", {}).get("dt") if isinstance(scenes.meta, dict) else None
        if dt is not None and abs(float(dt) - self.kf[0].dt) > 1e-9:
            raise DataError(f"the scenes step {float(dt):g} s, the model {self.kf[0].dt:g} s: resample them or use a model of their step")
        return build_batch(scenes, routeset, self.kf, routes, self.n_future, targets,
                           surroundings=self.model.config.use_surr, noise=self.noise_prior)

    def y_scale(self, batch):
        """The residual scale of each window (W, 2, F, 2)."""
        W = len(batch.x)
        if self.y_std.ndim == 3:
            return np.broadcast_to(self.y_std, (W,) + self.y_std.shape)
        return np.stack([self.y_std[batch.levels[:, j], j] for j in range(len(ROLES))], 1)

    @property
    def noise_prior(self):
        """The model's :class:`~particlepred.learning.features.NoisePrior`, or None (a model of
        clean tracks, its prior the one KF in ``kf``)."""
        obj = self.meta.get("noise_prior")
        if obj is None:
            return None
        cached = getattr(self, "_noise_cache", None)
        if cached is None or cached[0] is not obj:  # parsed once per config, not once per step
            self._noise_cache = cached = (obj, NoisePrior.from_dict(obj))
        return cached[1]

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
        res = raw.double().numpy() * self.y_scale(batch)[:, None]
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
        try:
            with open(cpath) as fh:
                cfg = json.load(fh)
            if not isinstance(cfg, dict):
                raise DataError(f"{cpath}: expected a JSON object, got {type(cfg).__name__}")
            if cfg.get("format") != FORMAT:
                raise DataError(f"{cpath}: not a particlepred CVAE config (format {cfg.get('format')!r})")
            for key in ("cvae", "kf"):
                if key not in cfg:
                    raise DataError(f"{cpath}: missing field {key!r}")
            config = CVAEConfig(**_checked_fields(cfg["cvae"], CVAE_SCHEMA, f"{cpath}: cvae"))
            if not (isinstance(cfg["kf"], list) and len(cfg["kf"]) == 2):
                raise DataError(f"{cpath}: kf must list two filters (pred, ego)")
            kf = tuple(KFConfig(**_checked_fields(k, KF_SCHEMA, f"{cpath}: kf")) for k in cfg["kf"])
            step = kf[0].dt  # the model's own step: every filter it holds steps the same
            if any(abs(k.dt - step) > 1e-9 for k in kf):
                raise DataError(f"{cpath}: kf dt must be one step for both filters, got {[k.dt for k in kf]}")
            n_levels = _checked_noise_prior(cfg["noise_prior"], f"{cpath}: noise_prior", step) \
                if cfg.get("noise_prior") is not None else None
            _checked_meta(cfg, config, cpath, step)
            digest = checked_digest(cfg[DIGEST_KEY], DIGEST_KEY, cpath) if DIGEST_KEY in cfg else None
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"{cpath}: corrupt model config ({type(exc).__name__}: {exc})") from None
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
        model = CVAE(config)
        try:
            model.load_state_dict({k[6:]: v for k, v in state.items() if k.startswith("model.")})
            x_mean, x_std, y_std = (state[k].double().numpy() for k in ("x_mean", "x_std", "y_std"))
        except (RuntimeError, KeyError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DataError(f"{wpath}: weights do not match {cpath} ({first})") from None
        extra = sorted(k for k in state if not k.startswith("model.") and k not in ("x_mean", "x_std", "y_std"))
        if extra:
            raise DataError(f"{wpath}: unknown entry {extra[0]!r}")
        bad = [k for k, v in state.items() if not torch.isfinite(v).all()]
        if bad:
            raise DataError(f"{wpath}: non-finite values in {bad[0]}")
        if not ((x_std > 0).all() and (y_std > 0).all()):
            raise DataError(f"{wpath}: the normalisation scales must be > 0")
        if x_mean.shape != (config.n_x,) or x_std.shape != (config.n_x,) or y_std.shape[-3:] != (2, config.n_future, 2) or \
                y_std.shape[:-3] != (() if n_levels is None else (n_levels,)):
            raise DataError(f"{wpath}: normalisation does not match {cpath}")
        meta = {k: v for k, v in cfg.items() if k not in ("format", DIGEST_KEY, "cvae", "kf")}
        return cls(model, x_mean, x_std, y_std, kf, meta, Calibration.load(folder, config.n_future, allow_modified))
