"""A CVAE model's ``config.json``: its schema, read and checked without torch.

The architecture (``cvae``), the prior's KFs (``kf``), the noise prior and the training record,
each field of its type and in range, checked before anything is allocated (a ``hidden`` of
100000 would ask for tens of GB). Kept free of torch so that the CLI can refuse a bad model in
milliseconds, before it imports torch (:func:`particlepred.cli.common.check_artifacts`).
"""

from __future__ import annotations

import json

from particlepred._integrity import KF_SCHEMA, checked_digest, checked_fields, is_int, is_number, number_list, str_list
from particlepred.errors import DataError
from particlepred.kinematics import KFConfig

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


def _checked_meta(cfg, n_future, cpath, step=STEP_S):
    """The training record: each known key of its type, the horizon that of ``n_future``."""
    for key, kind in META_TYPES.items():
        if key in cfg and not isinstance(cfg[key], kind):
            raise DataError(f"{cpath}: {key} must be a {kind.__name__}, got {cfg[key]!r}")
    for key in ("train_files", "val_files"):
        if key in cfg:
            str_list(cfg[key], f"{cpath}: {key}")
    if "horizon_s" in cfg:
        h = cfg["horizon_s"]
        if not (is_number(h) and abs(h - n_future * step) < 1e-6):
            raise DataError(f"{cpath}: horizon_s must be {n_future * step:g} "
                            f"(n_future {n_future} steps of {step:g} s), got {h!r}")
    for key in ("n_train_windows", "n_val_windows"):
        if key in cfg and not is_int(cfg[key], 0, 10**9):
            raise DataError(f"{cpath}: {key} must be an integer >= 0, got {cfg[key]!r}")
    if cfg.get("exclude_entrance") is not None and not is_int(cfg["exclude_entrance"], 0, 10**12):
        raise DataError(f"{cpath}: exclude_entrance must be a lanelet id or null, got {cfg['exclude_entrance']!r}")
    if "tracker_noise_m" in cfg and not is_number(cfg["tracker_noise_m"], 0.0, 100.0):
        raise DataError(f"{cpath}: tracker_noise_m must be a number in [0, 100], got {cfg['tracker_noise_m']!r}")


def read_config(cpath):
    """``config.json`` at ``cpath``, checked: (the whole object, the ``cvae`` fields, the two
    prior KFs, the noise prior's number of levels or None, the recorded weights SHA-256 or None).
    Every problem is one DataError line naming the file and the field."""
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
        cvae = _checked_fields(cfg["cvae"], CVAE_SCHEMA, f"{cpath}: cvae")
        if not (isinstance(cfg["kf"], list) and len(cfg["kf"]) == 2):
            raise DataError(f"{cpath}: kf must list two filters (pred, ego)")
        kf = tuple(KFConfig(**_checked_fields(k, KF_SCHEMA, f"{cpath}: kf")) for k in cfg["kf"])
        step = kf[0].dt  # the model's own step: every filter it holds steps the same
        if any(abs(k.dt - step) > 1e-9 for k in kf):
            raise DataError(f"{cpath}: kf dt must be one step for both filters, got {[k.dt for k in kf]}")
        n_levels = _checked_noise_prior(cfg["noise_prior"], f"{cpath}: noise_prior", step) \
            if cfg.get("noise_prior") is not None else None
        _checked_meta(cfg, cvae["n_future"], cpath, step)
        digest = checked_digest(cfg[DIGEST_KEY], DIGEST_KEY, cpath) if DIGEST_KEY in cfg else None
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"{cpath}: corrupt model config ({type(exc).__name__}: {exc})") from None
    return cfg, cvae, kf, n_levels, digest
