"""A CVAE model's ``config.json``: its schema, read and checked without torch.

The architecture (``cvae``), the prior's KFs (``kf``), the noise prior and the training record,
each field of its type and in range, checked before anything is allocated (a ``hidden`` of
100000 would ask for tens of GB). Kept free of torch so that the CLI can refuse a bad model in
milliseconds, before it imports torch (:func:`particlepred.cli.common.check_artifacts`).
"""

from __future__ import annotations

import collections
import io
import json
import pickle
import zipfile

import numpy as np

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


# every top-level field a config may hold: the architecture, the priors and the training record
CONFIG_KEYS = frozenset({"format", DIGEST_KEY, "cvae", "kf", "noise_prior", "horizon_s", "n_train_windows",
                         "n_val_windows", "exclude_entrance", "tracker_noise_m", "prior_max_curvature", "hist_velocity",
                         "frame_failures_dropped", "linear_prior", "members", *META_TYPES})
MAX_MEMBERS = 16  # an ensemble's members: each costs a condition pass and its weights


def n_members(cfg):
    """How many CVAEs a (checked) config holds: its ``members`` list's length, 1 without one."""
    return len(cfg["members"]) if cfg.get("members") is not None else 1


def _checked_linear_prior(obj, where, levels, n_future, n_hist):
    """The ``linear_prior`` of a model: per level a use flag (true exactly at the tracked levels,
    std > 0), and finite weights of shape (2 roles, levels, design, 2 F), numbers only."""
    from particlepred.learning.linear_prior import n_design

    if levels is None:
        raise DataError(f"{where}: a linear prior maps tracked levels: the model needs a noise_prior")
    n_levels = len(levels)
    if not (isinstance(obj, dict) and set(obj) == {"weights", "used"}):
        raise DataError(f"{where}: expected an object with the fields 'weights' and 'used'")
    used = obj["used"]
    if not (isinstance(used, list) and len(used) == n_levels and all(isinstance(u, bool) for u in used)):
        raise DataError(f"{where}: used must list {n_levels} true/false flags, one per level")
    if used != [float(v) > 0 for v in levels]:
        raise DataError(f"{where}: used must be true at the tracked levels (std > 0) only: the clean level keeps its KF")
    want = (2, n_levels, n_design(n_hist), 2 * n_future)
    try:
        w = np.asarray(obj["weights"], dtype=object)
    except (TypeError, ValueError):
        w = None
    if w is None or w.shape != want:
        raise DataError(f"{where}: weights must be a nested list of shape {want} (roles, levels, design, 2 x steps)"
                        + ("" if w is None else f", got {w.shape}"))
    if not all(is_number(v, -1e6, 1e6) for v in w.ravel()):
        raise DataError(f"{where}: weights must be finite numbers within +-1e6")


def check_meta_keys(meta, where):
    """Refuse a training-record key a config cannot hold (DataError, one line): a saver checks
    it before writing, the loader on reading."""
    unknown = sorted(set(meta) - CONFIG_KEYS)
    if unknown:
        raise DataError(f"{where}: unknown field {unknown[0]!r} (a model config holds {', '.join(sorted(CONFIG_KEYS))})")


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
    if "hist_velocity" in cfg and not isinstance(cfg["hist_velocity"], bool):
        raise DataError(f"{cpath}: hist_velocity must be true or false, got {cfg['hist_velocity']!r}")
    ff = cfg.get("frame_failures_dropped")
    if ff is not None and not (isinstance(ff, dict) and set(ff) <= {"train", "val"}
                               and all(is_int(v, 0, 10**9) for v in ff.values())):
        raise DataError(f"{cpath}: frame_failures_dropped must be {{\"train\": n, \"val\": n}} (counts), got {ff!r}")
    mem = cfg.get("members")
    if mem is not None:
        if not (isinstance(mem, list) and 2 <= len(mem) <= MAX_MEMBERS):
            raise DataError(f"{cpath}: members must list 2 to {MAX_MEMBERS} ensemble members, got {mem!r:.80}")
        for i, m in enumerate(mem):
            if not (isinstance(m, dict) and set(m) <= {"command", "train_config", "history", "folder"}
                    and all(isinstance(m.get(k, {}), dict) for k in ("train_config", "history"))
                    and all(isinstance(m.get(k, ""), str) for k in ("command", "folder"))):
                raise DataError(f"{cpath}: members[{i}] must be an object of command, folder (strings), "
                                "train_config and history (objects)")
    k = cfg.get("prior_max_curvature")
    if k is not None and not (is_number(k, 0.0, 10.0) and k > 0):
        raise DataError(f"{cpath}: prior_max_curvature must be a curvature in (0, 10] 1/m or null, got {k!r}")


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
        check_meta_keys(cfg, cpath)
        cvae = _checked_fields(cfg["cvae"], CVAE_SCHEMA, f"{cpath}: cvae")
        if not (isinstance(cfg["kf"], list) and len(cfg["kf"]) == 2):
            raise DataError(f"{cpath}: kf must list two filters (pred, ego)")
        kf = tuple(KFConfig(**_checked_fields(k, KF_SCHEMA, f"{cpath}: kf")) for k in cfg["kf"])
        step = kf[0].dt  # the model's own step: every filter it holds steps the same
        if any(abs(k.dt - step) > 1e-9 for k in kf):
            raise DataError(f"{cpath}: kf dt must be one step for both filters, got {[k.dt for k in kf]}")
        n_levels = _checked_noise_prior(cfg["noise_prior"], f"{cpath}: noise_prior", step) \
            if cfg.get("noise_prior") is not None else None
        levels = cfg["noise_prior"]["pos_std"] if n_levels is not None else None
        _checked_meta(cfg, cvae["n_future"], cpath, step)
        if cfg.get("linear_prior") is not None:
            from particlepred.learning.features import N_HIST

            _checked_linear_prior(cfg["linear_prior"], f"{cpath}: linear_prior", levels, cvae["n_future"], N_HIST)
        from particlepred.learning.features import n_inputs

        hv = bool(cfg.get("hist_velocity", False))
        want = n_inputs(cvae["n_future"], n_levels is not None, hv)
        if cvae["n_x"] != want:
            raise DataError(f"{cpath}: cvae n_x is {cvae['n_x']}, but a model of {cvae['n_future']} steps"
                            f"{' with a noise prior' if n_levels is not None else ''}"
                            f"{' and hist_velocity' if hv else ''} takes {want} inputs")
        digest = checked_digest(cfg[DIGEST_KEY], DIGEST_KEY, cpath) if DIGEST_KEY in cfg else None
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"{cpath}: corrupt model config ({type(exc).__name__}: {exc})") from None
    return cfg, cvae, kf, n_levels, digest


# -- the weights, read without torch -----------------------------------------------------------
# torch.save writes a zip: a pickle of the state dict whose tensors refer to raw little-endian
# storages stored beside it. Reading both with zipfile, pickle and numpy lets the CLI check a
# weights file (its entries, dtypes, shapes against the config, finiteness) before importing
# torch; CVAEPredictor.load then repeats the checks with torch itself.

_DTYPES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
           "BFloat16Storage": None, "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
           "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_}


class _Storage:
    def __init__(self, name):
        self.name = name


def _rebuild(storage, offset, size, stride, *_):
    return ("tensor", storage, int(offset), tuple(size), tuple(stride))


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild
        if module == "torch" and name in _DTYPES:
            return _Storage(name)
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        raise pickle.UnpicklingError(f"{module}.{name} is not part of a state dict")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage" and isinstance(pid[1], _Storage)):
            raise pickle.UnpicklingError("not a tensor storage")
        return pid[1].name, str(pid[2])


def expected_shapes(cvae, members=1):
    """The state dict's entry shapes of :class:`~particlepred.learning.cvae.CVAE` for the
    ``cvae`` fields of a config (mirrors its layers; ``tests/test_learning.py`` checks that
    the two agree); with ``members`` > 1 those of a
    :class:`~particlepred.learning.cvae.CVAEEnsemble` (each member's under ``members.k.``)."""
    n_y = 2 * cvae["n_future"] * 2

    def mlp(name, sizes, dropout=0.0):
        step = 2 + (1 if dropout else 0)  # Linear, GELU[, Dropout] between layers
        out = {}
        for i in range(len(sizes) - 1):
            out[f"{name}.{i * step}.weight"] = (sizes[i + 1], sizes[i])
            out[f"{name}.{i * step}.bias"] = (sizes[i + 1],)
        return out

    h, z = cvae["hidden"], cvae["z_dim"]
    cond_in = cvae["n_x"] + (cvae["surr_hidden"] if cvae["use_surr"] else 0)
    one = {**mlp("surr_net", [cvae["n_surr_feat"], cvae["surr_hidden"], cvae["surr_hidden"]]),
           **mlp("cond", [cond_in, h, h], cvae["dropout"]),
           **mlp("posterior", [h + n_y, h, 2 * z]),
           **mlp("decoder", [h + z, h, h, n_y], cvae["dropout"])}
    if members == 1:
        return one
    return {f"members.{k}.{name}": shape for k in range(members) for name, shape in one.items()}


def check_weights(wpath, cpath, cvae, n_levels, members=1):
    """``weights.pt`` against its config, without torch: the same checks and the same one-line
    messages as :meth:`~particlepred.learning.predictor.CVAEPredictor.load`."""
    try:
        with zipfile.ZipFile(wpath) as zf:
            names = zf.namelist()
            pkl = next((n for n in names if n.endswith("/data.pkl")), None)
            if pkl is None:
                raise ValueError("no data.pkl")
            root = pkl[: -len("data.pkl")]
            state = _Unpickler(io.BytesIO(zf.read(pkl))).load()
            if not isinstance(state, dict):
                raise DataError(f"{wpath}: corrupt model weights (not a dict of tensors)")
            arrays = {}
            for k, v in state.items():
                if not (isinstance(v, tuple) and v[:1] == ("tensor",)):
                    raise DataError(f"{wpath}: {k!r} is not a floating-point tensor")
                (kind, key), offset, size, stride = v[1], v[2], v[3], v[4]
                dtype = _DTYPES[kind]
                if dtype is None or not np.issubdtype(dtype, np.floating):
                    raise DataError(f"{wpath}: {k!r} is not a floating-point tensor")
                buf = np.frombuffer(zf.read(f"{root}data/{key}"), dtype=np.dtype(dtype).newbyteorder("<"))
                item = buf.itemsize
                arrays[k] = np.lib.stride_tricks.as_strided(buf[offset:], size, tuple(s * item for s in stride)) \
                    if size else buf[offset:offset + 1].reshape(())
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"{wpath}: corrupt model weights ({type(exc).__name__})") from None
    check_state(arrays, wpath, cpath, cvae, n_levels, members)


def check_state(arrays, wpath, cpath, cvae, n_levels, members=1):
    """A model's state (entry name -> numpy array) against its config: the entries, their shapes,
    finiteness and the normalisation, each problem one DataError line naming ``wpath``. Both
    the torch-free :func:`check_weights` and :meth:`CVAEPredictor.load` run it."""
    want = expected_shapes(cvae, members)
    got = {k[6:]: a.shape for k, a in arrays.items() if k.startswith("model.")}
    if got != want or any(k not in arrays for k in ("x_mean", "x_std", "y_std")):
        diff = sorted(set(want) ^ set(got)) or sorted(k for k in want if want[k] != got.get(k)) or ["x_mean/x_std/y_std"]
        raise DataError(f"{wpath}: weights do not match {cpath} ({diff[0]})")
    extra = sorted(k for k in arrays if not k.startswith("model.") and k not in ("x_mean", "x_std", "y_std"))
    if extra:
        raise DataError(f"{wpath}: unknown entry {extra[0]!r}")
    bad = [k for k, a in arrays.items() if not np.isfinite(a).all()]
    if bad:
        raise DataError(f"{wpath}: non-finite values in {bad[0]}")
    x_mean, x_std, y_std = arrays["x_mean"], arrays["x_std"], arrays["y_std"]
    if not ((x_std > 0).all() and (y_std > 0).all()):
        raise DataError(f"{wpath}: the normalisation scales must be > 0")
    lead = () if members == 1 else (members,)  # an ensemble's: one per member
    if x_mean.shape != lead + (cvae["n_x"],) or x_std.shape != lead + (cvae["n_x"],) or \
            y_std.shape[-3:] != (2, cvae["n_future"], 2) or y_std.shape[:-3] != lead + (() if n_levels is None else (n_levels,)):
        raise DataError(f"{wpath}: normalisation does not match {cpath}")
