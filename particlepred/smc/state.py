"""A filter's stream state as plain values: :meth:`PredictionFilter.state_dict` and back.

The state is a flat ``dict`` of string keys to numpy arrays (numbers) and JSON values (str, int,
float; structured parts such as the numpy generator's state are JSON text), so that it saves
with ``numpy.savez`` (loaded back with ``allow_pickle=False``) or as JSON (arrays as lists), and
restores without pickle. What it holds is everything that carries over from one step to the
next: the pair, the observation buffer's raw observations, the regime posterior's grid, both
generators, the warm start, the last prediction's two predictive densities (the next
observation is scored under them) and the last result. Not held: the models (a filter built
with the same ones takes the state), the flags, the last status and the timings (logs).

Examples
--------
>>> import json
>>> import numpy as np
>>> from particlepred.smc.filter import PredictionFilter
>>> f = PredictionFilter.from_pretrained(n_particles=50, seed=3).track(60, 63)
>>> sd = f.state_dict()
>>> text = json.dumps({k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in sd.items()})
>>> g = PredictionFilter.from_pretrained(n_particles=50, seed=0)
>>> g.load_state_dict(json.loads(text)).pair
(60, 63)
>>> bool(g.rng.random() == f.rng.random())
True
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from particlepred.errors import DataError

FORMAT = "particlepred-filter-state-1"
_OBS_FIELDS = ("t", "x", "y", "vx", "vy", "heading", "length", "width")
_INT_FIELDS = ("n_s", "n_kept", "n_opt")
_BOOL_FIELDS = ("widened", "ratio_updated", "mpc_fallback")
_ARRAY_FIELDS = ("pred_xy", "pred_sd", "weights", "route_probs")
_PAIR_FIELDS = ("rho_ci90", "log_l")


class _Reader:
    """Typed, checked access to a state dict: every problem is a one-line DataError naming the key."""

    def __init__(self, sd):
        if not isinstance(sd, dict):
            raise DataError(f"state_dict: expected a dict, got {type(sd).__name__}")
        self.sd, self.used = sd, set()

    def raw(self, key):
        if key not in self.sd:
            raise DataError(f"state_dict: missing key {key!r}")
        self.used.add(key)
        v = self.sd[key]
        return v.item() if isinstance(v, np.ndarray) and v.ndim == 0 and v.dtype.kind in "biufUS" else v

    def array(self, key, dtype, shape=None):
        v = self.raw(key)
        try:
            a = np.array(v, dtype=dtype)
        except (TypeError, ValueError):
            raise DataError(f"state_dict: {key!r} is not an array of {np.dtype(dtype).name}") from None
        if shape is not None and a.size == 0 and 0 in [0 if n is None else n for n in shape]:
            a = a.reshape([0 if n is None else n for n in shape])  # JSON writes an empty (0, 8) as []
        if shape is not None and (a.ndim != len(shape)
                                  or any(s is not None and s != n for s, n in zip(shape, a.shape))):
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise DataError(f"state_dict: {key!r} has shape {a.shape}, expected {want}")
        return a

    def number(self, key, kind=float):
        v = self.raw(key)
        if isinstance(v, bool) and kind is not bool:
            raise DataError(f"state_dict: {key!r} must be a number, got {v!r}")
        try:
            return kind(v) if kind is not bool else bool(int(v))
        except (TypeError, ValueError):
            raise DataError(f"state_dict: {key!r} must be a number, got {type(v).__name__}") from None

    def text(self, key):
        v = self.raw(key)
        if not isinstance(v, str):
            raise DataError(f"state_dict: {key!r} must be a str, got {type(v).__name__}")
        return v

    def json(self, key):
        try:
            return json.loads(self.text(key))
        except json.JSONDecodeError as exc:
            raise DataError(f"state_dict: {key!r} is not JSON ({exc.msg})") from None

    def unused(self):
        extra = sorted(set(self.sd) - self.used)
        if extra:
            more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
            raise DataError(f"state_dict: unknown key {extra[0]!r}{more}")


def _id_json(tid):
    """A track id as JSON: an int or a str (what a tracker's ids usually are)."""
    if isinstance(tid, (bool, np.bool_)) or not isinstance(tid, (int, np.integer, str)):
        raise DataError(f"state_dict: track id {tid!r} is neither an int nor a str; it does not serialise")
    return int(tid) if isinstance(tid, (int, np.integer)) else tid


def _nan_if_none(v):
    return float("nan") if v is None else float(v)


# -- the pieces ---------------------------------------------------------------------------------
def _ratio_config(ratio):
    from particlepred.smc.ratio import FixedRatio, RatioPosterior
    from particlepred.smc.regime import RegimePosterior

    if isinstance(ratio, RegimePosterior):
        # rho0 too: each grid cell's rho is the prior's mean within it (stop 26), so a state's
        # joint p means what it says only on the grid of the prior it was saved under
        return "RegimePosterior", {"rho0": float(ratio.rho0), "switch_rate": ratio.switch_rate, "dt": ratio.dt,
                                   "concentration": float(ratio.concentration),
                                   "forgetting": float(ratio.forgetting), "r_max": float(ratio.r_max),
                                   "min_share": float(ratio.min_share), "n_grid": len(ratio.rho)}
    if isinstance(ratio, RatioPosterior):
        return "RatioPosterior", {"forgetting": float(ratio.forgetting), "r_max": float(ratio.r_max),
                                  "n_grid": len(ratio.rho)}
    if isinstance(ratio, FixedRatio):
        return "FixedRatio", {"r": ratio.r}
    raise DataError(f"state_dict: a {type(ratio).__name__} ratio does not serialise (RegimePosterior, RatioPosterior "
                    "or FixedRatio do)")


def _ratio_state(ratio):
    kind, config = _ratio_config(ratio)
    out = {"ratio.kind": kind, "ratio.config": json.dumps(config, sort_keys=True)}
    if kind != "FixedRatio":  # a fixed r has no state
        out["ratio.p"] = np.array(ratio.p, dtype=np.float64)
        out["ratio.log_evidence"] = float(ratio.log_evidence)
    return out


def _read_ratio(rd, ratio):
    kind, config = _ratio_config(ratio)
    if rd.text("ratio.kind") != kind:
        raise DataError(f"state_dict: the state's ratio is a {rd.text('ratio.kind')}, this filter's a {kind}")
    if rd.json("ratio.config") != json.loads(json.dumps(config, sort_keys=True)):
        raise DataError(f"state_dict: the state's {kind} settings {rd.text('ratio.config')} are not this filter's")
    if kind == "FixedRatio":
        return {}
    p = rd.array("ratio.p", np.float64, np.shape(ratio.p))
    if not (np.isfinite(p).all() and (p >= 0).all()):
        raise DataError("state_dict: 'ratio.p' must be finite and non-negative")
    return {"p": p, "log_evidence": rd.number("ratio.log_evidence")}


def _dataclass_state(prefix, obj):
    out = {}
    for fld in dataclasses.fields(obj):
        if not fld.init:
            continue
        v = getattr(obj, fld.name)
        if v is None:
            continue
        out[f"{prefix}.{fld.name}"] = np.array(v, dtype=np.float64) if isinstance(v, np.ndarray) else float(v)
    return out


def _read_dataclass(rd, prefix, cls):
    kw = {}
    for fld in dataclasses.fields(cls):
        key = f"{prefix}.{fld.name}"
        if not fld.init or key not in rd.sd:
            continue  # absent: None, or the field's default
        v = rd.raw(key)
        kw[fld.name] = rd.array(key, np.float64) if isinstance(v, (list, np.ndarray)) else rd.number(key)
    try:
        return cls(**kw)
    except TypeError as exc:
        raise DataError(f"state_dict: {prefix}: {exc}") from None


def _previous_state(prev, routeset):
    from particlepred.planning.density import RationalMixture
    from particlepred.smc.densities import NullDensity

    if prev is None:
        return {"previous.kind": "none"}
    rat, lrn = prev
    out = {"previous.learned.xy": np.array(lrn.xy, dtype=np.float64), "previous.learned.weights": np.array(lrn.weights),
           "previous.learned.bandwidth_m": float(lrn.bandwidth_m)}
    if isinstance(rat, NullDensity):
        out.update({"previous.kind": "null", "previous.null.mean": np.array(rat.mean),
                    "previous.null.sigma": np.array(rat.sigma)})
        return out
    if not isinstance(rat, RationalMixture):
        raise DataError(f"state_dict: a {type(rat).__name__} rational density does not serialise")
    index = {id(p): i for i, p in enumerate(routeset.paths)}
    try:
        routes = [index[id(p)] for p in rat.paths]
    except KeyError:
        raise DataError("state_dict: the rational density's paths are not the filter's route set's") from None
    out.update({"previous.kind": "mixture", "previous.rational.weights": np.array(rat.weights, dtype=np.float64),
                "previous.rational.routes": np.array(routes, dtype=np.int64)})
    for k, d in enumerate(rat.densities):
        for name in ("x_opt", "cov_x", "mean_sd", "cov_sd", "scale"):
            v = getattr(d, name)
            if v is not None:
                out[f"previous.rational.{k}.{name}"] = np.array(v, dtype=np.float64)
        out.update(_dataclass_state(f"previous.rational.{k}.problem", d.problem))
    return out


def _read_previous(rd, routeset):
    from particlepred.planning.density import RationalDensity, RationalMixture
    from particlepred.planning.features import PlanProblem
    from particlepred.smc.densities import LearnedDensity, NullDensity

    kind = rd.text("previous.kind")
    if kind == "none":
        return None
    if kind not in ("null", "mixture"):
        raise DataError(f"state_dict: 'previous.kind' must be 'none', 'null' or 'mixture', got {kind!r}")
    xy = rd.array("previous.learned.xy", np.float64, (None, None, 2))
    lrn = LearnedDensity(xy, rd.array("previous.learned.weights", np.float64, (len(xy),)),
                         rd.number("previous.learned.bandwidth_m"))
    if kind == "null":
        mean = rd.array("previous.null.mean", np.float64, (None, 2))
        return NullDensity(mean, rd.array("previous.null.sigma", np.float64, (len(mean),))), lrn
    w = rd.array("previous.rational.weights", np.float64, (None,))
    routes = rd.array("previous.rational.routes", np.int64, (len(w),))
    if len(routes) and not (0 <= routes.min() and routes.max() < len(routeset.paths)):
        raise DataError(f"state_dict: 'previous.rational.routes' {routes.tolist()} outside the route set's "
                        f"{len(routeset.paths)}")
    dens = []
    for k in range(len(w)):
        p = f"previous.rational.{k}"
        scale = rd.array(f"{p}.scale", np.float64, (None, 2)) if f"{p}.scale" in rd.sd else None
        dens.append(RationalDensity(_read_dataclass(rd, f"{p}.problem", PlanProblem),
                                    rd.array(f"{p}.x_opt", np.float64, (None,)),
                                    rd.array(f"{p}.cov_x", np.float64, (None, None)),
                                    rd.array(f"{p}.mean_sd", np.float64, (None, 2)),
                                    rd.array(f"{p}.cov_sd", np.float64, (None, 2, 2)), scale))
    return RationalMixture(w, dens, [routeset.paths[int(r)] for r in routes]), lrn


def _last_state(res):
    from particlepred.smc.filter import StepResult

    if res is None:
        return {"last.present": 0}
    out = {"last.present": 1}
    for fld in dataclasses.fields(StepResult):
        v = getattr(res, fld.name)
        key = f"last.{fld.name}"
        if fld.name in _ARRAY_FIELDS or fld.name in _PAIR_FIELDS:
            out[key] = np.array(v, dtype=np.float64)
        elif fld.name in ("rho_posterior", "from_rational"):
            if v is not None:
                out[key] = np.array(v, dtype=np.float64)
        elif fld.name in _INT_FIELDS or fld.name in _BOOL_FIELDS:
            out[key] = int(v)
        else:
            out[key] = float(v)
    return out


def _read_last(rd):
    from particlepred.smc.filter import StepResult

    if not rd.number("last.present", bool):
        return None
    kw = {}
    for fld in dataclasses.fields(StepResult):
        key = f"last.{fld.name}"
        if fld.name in _ARRAY_FIELDS:
            kw[fld.name] = rd.array(key, np.float64)
        elif fld.name in _PAIR_FIELDS:
            kw[fld.name] = tuple(float(x) for x in rd.array(key, np.float64, (2,)))
        elif fld.name == "rho_posterior":
            kw[fld.name] = rd.array(key, np.float64, (None,)) if key in rd.sd else None
        elif fld.name == "from_rational":  # absent from a checkpoint made before the field
            kw[fld.name] = rd.array(key, np.float64, (None,)).astype(bool) if key in rd.sd else None
        elif fld.name in _INT_FIELDS:
            kw[fld.name] = rd.number(key, int)
        elif fld.name in _BOOL_FIELDS:
            kw[fld.name] = rd.number(key, bool)
        else:
            kw[fld.name] = rd.number(key)
    return StepResult(**kw)


def _buffer_state(buf):
    if buf is None:
        return {"buffer.present": 0}
    ids = list(buf.tracks)
    obs = [o for tid in ids for o in buf.tracks[tid]]
    cov = np.full((len(obs), 2, 2), np.nan)
    has = np.zeros(len(obs), bool)
    for k, o in enumerate(obs):
        if o.covariance is not None:
            cov[k], has[k] = np.asarray(o.covariance, dtype=np.float64), True
    config = {"n_hist": buf.n_hist, "n_surr": buf.n_surr, "surr_radius_m": float(buf.surr_radius_m),
              "forget_s": float(buf.forget_s), "dt": float(buf.dt), "meta": buf.meta}
    return {"buffer.present": 1, "buffer.config": json.dumps(config),
            "buffer.ids": json.dumps([_id_json(i) for i in ids]),
            "buffer.counts": np.array([len(buf.tracks[i]) for i in ids], dtype=np.int64),
            "buffer.obs": np.array([[float(getattr(o, f)) for f in _OBS_FIELDS] for o in obs],
                                   dtype=np.float64).reshape(-1, len(_OBS_FIELDS)),
            "buffer.cov": cov, "buffer.has_cov": has, "buffer.latest": float(buf.latest),
            "buffer.jump": _nan_if_none(buf._jump),
            "buffer.yaw_ids": json.dumps([_id_json(i) for i in buf.yaw_counts]),
            "buffer.yaw_counts": np.array(list(buf.yaw_counts.values()), dtype=np.int64).reshape(-1, 2)}


def _track_ids(rd, key):
    """The JSON list of int or str track ids at ``key``."""
    ids = rd.json(key)
    if not isinstance(ids, list) or not all(isinstance(i, (int, str)) and not isinstance(i, bool) for i in ids):
        raise DataError(f"state_dict: {key!r} must be a list of int or str track ids")
    return ids


def _read_buffer(rd):
    from collections import deque

    from particlepred.smc.observation import Observation
    from particlepred.smc.stream import DT, ObservationBuffer

    if not rd.number("buffer.present", bool):
        return None
    c = rd.json("buffer.config")
    try:
        buf = ObservationBuffer(int(c["n_hist"]), int(c["n_surr"]), float(c["surr_radius_m"]),
                                forget_s=float(c["forget_s"]), dt=float(c.get("dt", DT)))
        buf.meta = dict(c["meta"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"state_dict: 'buffer.config' is malformed ({type(exc).__name__}: {exc})") from None
    ids = _track_ids(rd, "buffer.ids")
    counts = rd.array("buffer.counts", np.int64, (len(ids),))
    m = int(counts.sum()) if len(counts) else 0
    if (counts < 1).any():
        raise DataError("state_dict: 'buffer.counts' must be >= 1 per track")
    obs = rd.array("buffer.obs", np.float64, (m, 8))
    cov = rd.array("buffer.cov", np.float64, (m, 2, 2))
    has = rd.array("buffer.has_cov", bool, (m,))
    start = np.concatenate([[0], np.cumsum(counts)])
    for k, tid in enumerate(ids):
        buf.tracks[tid] = deque(Observation(float(obs[j, 0]), tid, *(float(x) for x in obs[j, 1:]),
                                            covariance=cov[j].copy() if has[j] else None)
                                for j in range(start[k], start[k + 1]))
    buf.latest = rd.number("buffer.latest")
    jump = rd.number("buffer.jump")
    buf._jump = None if math.isnan(jump) else jump
    if "buffer.yaw_ids" in rd.sd:  # absent in a state saved before headings were checked
        yaw_ids = _track_ids(rd, "buffer.yaw_ids")
        yc = rd.array("buffer.yaw_counts", np.int64, (len(yaw_ids), 2))
        if (yc < 0).any() or (yc[:, 1] > yc[:, 0]).any():
            raise DataError("state_dict: 'buffer.yaw_counts' must be 0 <= backwards <= moving per track")
        buf.yaw_counts = {tid: [int(a), int(b)] for tid, (a, b) in zip(yaw_ids, yc)}
    return buf


# -- the filter ---------------------------------------------------------------------------------
def state_dict(f):
    """See :meth:`~particlepred.smc.filter.PredictionFilter.state_dict`."""
    pair = getattr(f, "pair", None)
    out = {"format": FORMAT, "n_particles": int(f.n), "n_future": int(f.predictor.n_future),
           "n_routes": len(f.routeset.paths), "pair": json.dumps(None if pair is None else [_id_json(i) for i in pair]),
           "stepped": _nan_if_none(f._stepped), "restarting": int(bool(getattr(f, "_restarting", False))),
           "rng": json.dumps(f.rng.bit_generator.state),
           "torch_rng": f.torch_generator.get_state().numpy().copy(),
           "last_u.present": int(f._last_u is not None)}
    warm = f._last_u or {}
    routes = sorted(warm)
    out["last_u.routes"] = np.array(routes, dtype=np.int64)
    for r in routes:
        out[f"last_u.{r}"] = np.array(warm[r], dtype=np.float64)
    out.update(_ratio_state(f.ratio))
    out.update(_buffer_state(getattr(f, "buffer", None)))
    out.update(_previous_state(f._previous, f.routeset))
    out.update(_last_state(f.last))
    return out


def read_state(f, sd):
    """Parse and check ``sd`` against filter ``f`` without touching it: the attributes to set."""
    import torch

    rd = _Reader(sd)
    if rd.raw("format") != FORMAT:
        raise DataError(f"state_dict: format {rd.raw('format')!r} is not {FORMAT!r}")
    for key, want in (("n_particles", f.n), ("n_future", f.predictor.n_future), ("n_routes", len(f.routeset.paths))):
        got = rd.number(key, int)
        if got != want:
            raise DataError(f"state_dict: {key} is {got}, this filter's is {want}")
    new = {}
    pair = rd.json("pair")
    if pair is not None and not (isinstance(pair, list) and len(pair) == 2
                                 and all(isinstance(i, (int, str)) and not isinstance(i, bool) for i in pair)):
        raise DataError("state_dict: 'pair' must be null or two int or str track ids")
    new["pair"] = None if pair is None else tuple(pair)
    stepped = rd.number("stepped")
    new["_stepped"] = None if math.isnan(stepped) else stepped
    new["_restarting"] = rd.number("restarting", bool)
    rng_state = rd.json("rng")
    try:  # tried on a fresh generator of the same kind: the filter's own is set only once all is read
        if rng_state.get("bit_generator") != type(f.rng.bit_generator).__name__:
            raise ValueError(f"{rng_state.get('bit_generator')!r}, not {type(f.rng.bit_generator).__name__!r}")
        type(f.rng.bit_generator)().state = rng_state
    except (AttributeError, TypeError, ValueError, KeyError) as exc:
        raise DataError(f"state_dict: 'rng' is not a numpy generator state ({exc})") from None
    new["rng"] = rng_state
    torch_state = torch.from_numpy(rd.array("torch_rng", np.uint8, (None,)))
    try:
        torch.Generator().set_state(torch_state)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DataError(f"state_dict: 'torch_rng' is not a torch generator state ({first})") from None
    new["torch_generator"] = torch_state
    routes = rd.array("last_u.routes", np.int64, (None,))
    warm = {int(r): rd.array(f"last_u.{int(r)}", np.float64, (None, 2)) for r in routes}
    new["_last_u"] = warm if rd.number("last_u.present", bool) else None
    new["ratio"] = _read_ratio(rd, f.ratio)
    new["buffer"] = _read_buffer(rd)
    new["_previous"] = _read_previous(rd, f.routeset)
    new["last"] = _read_last(rd)
    rd.unused()
    if new["pair"] is not None and new["buffer"] is None:
        raise DataError("state_dict: a pair without a buffer")
    return new


def apply_state(f, new):
    """Set what :func:`read_state` parsed (nothing here can fail)."""
    ratio = new.pop("ratio")
    if "p" in ratio:
        f.ratio.p, f.ratio.log_evidence = ratio["p"], ratio["log_evidence"]
    f.rng.bit_generator.state = new.pop("rng")  # in place: whoever holds the generators keeps them
    f.torch_generator.set_state(new.pop("torch_generator"))
    for k, v in new.items():
        setattr(f, k, v)
    f.status, f._raised = None, None
