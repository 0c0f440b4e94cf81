"""The set of reference paths of one roundabout, with the route prior and DTW temperature.

A :class:`RouteSet` is what inference needs from the map and the training recordings: one
:class:`~particlepred.geometry.refpath.ReferencePath` per route (entry -> exit), how often each
route was driven in training (the prior of the route posterior) and the fitted DTW temperature.
It is saved as a single ``.npz`` file (no pickle) so that inference never needs the map or the
recordings, with a JSON descriptor beside it (``<name>.json``: scenario, routes, tau, provenance
and the SHA-256 of the ``.npz``, checked before the ``.npz`` is read:
:mod:`particlepred._integrity`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from particlepred._atomic import atomic_path, writes_through
from particlepred._integrity import checked_digest, checked_object, sha256_file, verify_sha256
from particlepred._integrity import checked_fields, is_int, is_number, number_list
from particlepred.errors import DataError
from particlepred.geometry.refpath import ReferencePath

FORMAT = "particlepred-routeset-1"
DIGEST_KEY = "npz_sha256"  # the descriptor's record of the .npz's SHA-256

CONSISTENT_D_M = 3.0
"""A vehicle is consistent with a route when all its points lie within this lateral distance."""

END_MARGIN_M = 2.0
"""...and project no further than this beyond the path's ends."""


POINT_CACHE = 4096  # points a RouteSet keeps the projections of (a scene's recent points); cleared when full


@dataclass(frozen=True, eq=False)
class RouteSet:
    """Reference paths of one scenario.

    Parameters
    ----------
    scenario : str
        Scenario name, for example ``"DR_USA_Roundabout_FT"``.
    paths : tuple of ReferencePath
    prior : ndarray, shape (R,)
        Route probabilities from the training recordings (sums to 1).
    tau : float
        DTW temperature of the route posterior, metres.
    extrapolate_steps : int
        Length of the kinematic extrapolation appended to a history before DTW
        (:func:`particlepred.geometry.route_posterior.query`).
    meta : dict
        Provenance: how the paths were built and from which recordings.

    Examples
    --------
    >>> line = ReferencePath(np.column_stack([np.linspace(0, 50, 101), np.zeros(101)]), name="a->b")
    >>> rs = RouteSet("toy", (line,))
    >>> rs.consistent(np.array([[[5.0, 1.0], [10.0, 1.2]]]))
    array([[ True]])
    """

    scenario: str
    paths: tuple
    prior: np.ndarray = None
    tau: float = 1.0
    meta: dict = field(default_factory=dict)
    extrapolate_steps: int = 0

    def __post_init__(self):
        n = len(self.paths)
        prior = np.full(n, 1.0 / max(n, 1)) if self.prior is None else np.asarray(self.prior, dtype=np.float64)
        if prior.shape != (n,) or not np.all(np.isfinite(prior)) or np.any(prior < 0) or prior.sum() <= 0:
            raise ValueError(f"route set {self.scenario!r}: prior must be {n} non-negative finite numbers")
        object.__setattr__(self, "prior", prior / prior.sum())

    def __len__(self):
        return len(self.paths)

    @property
    def names(self):
        """Route names, in order."""
        return [p.name for p in self.paths]

    def index(self, name):
        """Position of the route called ``name``."""
        return self.names.index(name)

    def with_(self, **changes):
        """A copy with some fields replaced (the set itself is immutable)."""
        return replace(self, **changes)

    @cached_property  # writes the instance __dict__ directly, so it works on the frozen dataclass
    def packed(self):
        """All paths' vertices, arc lengths and headings end to end, and the (R + 1,) offsets
        between them: what the one-call kernels of the route posterior read."""
        return (np.ascontiguousarray(np.concatenate([p.xy for p in self.paths]), dtype=np.float64),
                np.ascontiguousarray(np.concatenate([p.s for p in self.paths]), dtype=np.float64),
                np.ascontiguousarray(np.concatenate([p.heading for p in self.paths]), dtype=np.float64),
                np.concatenate([[0], np.cumsum([len(p.s) for p in self.paths])]).astype(np.int64))

    @cached_property
    def _frames(self):
        return {}  # (ego route, pred route) -> PairFrame, filled by pair_frame

    def pair_frame(self, ego_route, pred_route):
        """The :class:`~particlepred.geometry.pairframe.PairFrame` of two routes (None if they
        never meet), computed once per pair and kept: every window of a stream asks again."""
        from particlepred.geometry.pairframe import PairFrame

        key = (int(ego_route), int(pred_route))
        if key not in self._frames:
            self._frames[key] = PairFrame.from_paths(self.paths[key[0]], self.paths[key[1]])
        return self._frames[key]

    def project(self, xy):
        """s and d of points (..., 2) on every route: two arrays (R, ...)."""
        from particlepred.geometry import _kernels

        xy = np.asarray(xy, dtype=np.float64)
        s, d = _kernels.project_all(*self.packed, np.ascontiguousarray(xy.reshape(-1, 2)))
        return s.reshape((len(self.paths),) + xy.shape[:-1]), d.reshape((len(self.paths),) + xy.shape[:-1])

    @cached_property
    def _lengths(self):
        return np.array([p.length for p in self.paths])  # (R,), read by consistent() twice a filter step

    @cached_property
    def _point_cache(self):
        return {}  # a point's bytes -> its (s, d) on every route (R, 2), filled by project_points

    def __getstate__(self):
        # the caches are rebuilt on demand; a pickled set (a checkpoint, a worker's copy) need not carry them
        return {k: v for k, v in self.__dict__.items() if k not in ("_point_cache", "_frames", "packed", "_lengths")}

    def project_points(self, xy):
        """:meth:`project` of points (..., 2), each point's projections kept (up to
        :data:`POINT_CACHE` of them): a stream's histories share all but their newest point from
        one model step to the next, so each step projects one new point per vehicle on the R
        routes instead of six. The same numbers as :meth:`project`, which projects each point
        on its own."""
        from particlepred.geometry import _kernels

        xy = np.asarray(xy, dtype=np.float64)
        flat = np.ascontiguousarray(xy.reshape(-1, 2))
        cache = self._point_cache
        keys = [pt.tobytes() for pt in flat]
        rows = [cache.get(key) for key in keys]  # read before a full cache is cleared below
        new = [k for k, row in enumerate(rows) if row is None]
        if new:
            s, d = _kernels.project_all(*self.packed, flat[new])
            if len(cache) + len(new) > POINT_CACHE:
                cache.clear()  # a bounded memory: the next steps refill what they need
            for j, k in enumerate(new):
                rows[k] = cache[keys[k]] = np.stack([s[:, j], d[:, j]], -1)
        sd = np.stack(rows, 1) if rows else np.zeros((len(self.paths), 0, 2))  # (R, K, 2)
        shape = (len(self.paths),) + xy.shape[:-1]
        return sd[..., 0].reshape(shape), sd[..., 1].reshape(shape)

    def consistent(self, tracks_xy, max_d=CONSISTENT_D_M, margin=END_MARGIN_M):
        """Which routes each trajectory follows.

        Parameters
        ----------
        tracks_xy : ndarray, shape (K, T, 2)
            K trajectories; NaN rows (padding) are ignored.

        Returns
        -------
        ndarray of bool, shape (K, R)
            True where every point of trajectory k lies within ``max_d`` of route r and
            within ``margin`` of its ends.
        """
        xy = np.asarray(tracks_xy, dtype=np.float64)
        s, d = self.project_points(xy)
        valid = np.isfinite(d)
        L = self._lengths[:, None, None]
        ok = (np.abs(d) <= max_d) & (s >= -margin) & (s <= L + margin)
        return (ok | ~valid).all(axis=-1).T & valid.any(axis=-1).T

    def save(self, path):
        """Write the set to ``path`` (.npz) atomically (a temp file, then a rename), and its
        descriptor beside it (:func:`descriptor_path`) with the ``.npz``'s SHA-256.

        Returns
        -------
        dict
            The descriptor: ``scenario``, ``n_routes``, ``tau``, ``npz_sha256``, ``meta`` (what
            ``particlepred refpaths --json`` reports). Where ``path`` is written through rather
            than replaced (``/dev/null``, a pipe, ``/dev/stdout``) no descriptor is written:
            there is no file to check later.
        """
        path = os.fspath(path)
        arrays = {}
        for i, p in enumerate(self.paths):
            arrays[f"xy_{i}"] = p.xy
            arrays[f"lanelets_{i}"] = np.asarray(p.lanelets, dtype=np.int64)
            arrays[f"lanelet_s_{i}"] = p.lanelet_s
            arrays[f"ring_{i}"] = np.asarray(p.ring_lanelets, dtype=np.int64)
        header = {
            "format": FORMAT,
            "scenario": self.scenario,
            "names": self.names,
            "prior": self.prior.tolist(),
            "tau": float(self.tau),
            "extrapolate_steps": int(self.extrapolate_steps),
            "meta": self.meta,
        }
        arrays["header"] = np.array(json.dumps(header))
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez_compressed(tmp, **arrays)
            digest = sha256_file(tmp)  # of the bytes that land, before the rename
        report = {"scenario": self.scenario, "n_routes": len(self), "tau": float(self.tau), DIGEST_KEY: digest,
                  "meta": self.meta}
        side = descriptor_path(path)
        if side is not None and not writes_through(path):  # not /dev/null.json, /dev/stdout.json
            with atomic_path(side) as tmp:
                with open(tmp, "w") as fh:
                    json.dump(report, fh, indent=2)
                    fh.write("\n")
            from particlepred import _manifest

            _manifest.record(path, side)
        return report

    @classmethod
    def load(cls, path, allow_modified=None):
        """Read a set written by :meth:`save`; a missing or corrupt file raises DataError (a
        file modified since its folder's manifest too, unless ``allow_modified``)."""
        from particlepred import _manifest

        path = os.fspath(path)
        if not os.path.exists(path):
            raise DataError(f"{path}: route set file not found")
        side = descriptor_path(path)
        for p in (path, side):
            if p is not None and os.path.exists(p):
                _manifest.check(p, allow_modified)
        digest, side, desc = _recorded_digest(path)
        if digest is not None:  # before numpy parses a byte of it; no descriptor: an older or hand-made set
            verify_sha256(path, digest, side)
        try:
            with np.load(path, allow_pickle=False) as z:
                if "header" not in z.files:
                    raise DataError(f"{path}: corrupt route set (no header)")
                header = json.loads(str(z["header"]))
                _check_header(header, path)
                n = len(header["names"])
                expected = {"header"} | {f"{k}_{i}" for i in range(n) for k in ("xy", "lanelets", "lanelet_s", "ring")}
                odd = sorted(set(z.files) ^ expected)
                if odd:
                    raise DataError(f"{path}: corrupt route set ({'missing' if odd[0] in expected else 'unknown'} "
                                    f"array {odd[0]!r} for {n} routes)")
                paths = []
                for i, name in enumerate(header["names"]):
                    arr = {k: z[f"{k}_{i}"] for k in ("xy", "lanelets", "lanelet_s", "ring")}
                    kinds = {"xy": "f", "lanelet_s": "f", "lanelets": "iu", "ring": "iu"}
                    bad = [k for k, v in arr.items() if v.dtype.kind not in kinds[k] or v.ndim != (2 if k == "xy" else 1)]
                    if bad:
                        raise DataError(f"{path}: route {name!r}: {bad[0]} has dtype {arr[bad[0]].dtype} and "
                                        f"shape {arr[bad[0]].shape}")
                    ls = arr["lanelet_s"]
                    if len(ls) != len(arr["lanelets"]) or not np.isfinite(ls).all() or np.any(np.diff(ls) < 0):
                        raise DataError(f"{path}: route {name!r}: lanelet_s must be one finite, increasing arc "
                                        f"length per lanelet")
                    paths.append(ReferencePath(arr["xy"], name=name, lanelets=tuple(int(v) for v in arr["lanelets"]),
                                               lanelet_s=ls, ring_lanelets=tuple(int(v) for v in arr["ring"])))
            rs = cls(header["scenario"], tuple(paths), np.asarray(header["prior"], dtype=np.float64), float(header["tau"]),
                     header["meta"], int(header.get("extrapolate_steps", 0)))
        except DataError:
            raise
        except Exception as exc:  # zip, json, key and shape errors all mean a corrupt file
            raise DataError(f"{path}: corrupt route set ({type(exc).__name__}: {exc})") from None
        if desc is not None:  # the descriptor describes this set: the same scenario, routes and tau
            for key, have in (("scenario", rs.scenario), ("n_routes", len(rs)), ("tau", rs.tau)):
                if key in desc and not (desc[key] == have or (key == "tau" and abs(desc[key] - have) < 1e-9)):
                    raise DataError(f"{side}: {key} {desc[key]!r} does not match the route set's {have!r}")
        return rs


HEADER_KEYS = {"format", "scenario", "names", "prior", "tau", "extrapolate_steps", "meta"}
DESCRIPTOR = {"scenario": (str, None, None), "n_routes": (int, 1, 100_000), "tau": (float, 1e-6, 1e3),
              "npz_sha256": (str, None, None), "meta": (dict, None, None)}


def _check_header(h, path):
    checked_object(h, path, "route set", FORMAT, HEADER_KEYS)
    missing = sorted(HEADER_KEYS - {"extrapolate_steps"} - set(h))
    if missing:
        raise DataError(f"{path}: corrupt route set (missing header field {missing[0]!r})")
    names = h["names"]
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise DataError(f"{path}: corrupt route set (names must be a list of route names)")
    if not isinstance(h["scenario"], str):
        raise DataError(f"{path}: corrupt route set (scenario must be a string, got {h['scenario']!r})")
    number_list(h["prior"], len(names), f"{path}: route prior", 0.0, 1e12)
    if not is_number(h["tau"], 1e-6, 1e3):
        raise DataError(f"{path}: corrupt route set (tau must be a number in (0, 1000] m, got {h['tau']!r})")
    if not is_int(h.get("extrapolate_steps", 0), 0, 1000):
        raise DataError(f"{path}: corrupt route set (extrapolate_steps must be an integer in [0, 1000], "
                        f"got {h['extrapolate_steps']!r})")
    if not isinstance(h["meta"], dict):
        raise DataError(f"{path}: corrupt route set (meta must be an object)")


def descriptor_path(path):
    """The descriptor beside the route set ``path``: ``routes.npz`` -> ``routes.json`` (None for
    a set itself named ``.json``, which has no room for one)."""
    side = os.path.splitext(os.fspath(path))[0] + ".json"
    return None if side == os.fspath(path) else side


def _recorded_digest(path):
    """(SHA-256 the descriptor records for ``path``, descriptor path, descriptor), or (None, None,
    None) where there is no descriptor; a descriptor without a digest (a set saved before
    descriptors carried one) gives (None, path, descriptor). A descriptor that is there but
    broken (not JSON, not an object, a directory, a link loop, an unknown or mistyped field) is
    one DataError line."""
    side = descriptor_path(path)
    if side is None or not os.path.lexists(side):
        return None, None, None
    try:
        with open(side) as fh:
            obj = json.load(fh)
    except (OSError, ValueError) as exc:
        raise DataError(f"{side}: corrupt route set descriptor ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise DataError(f"{side}: corrupt route set descriptor (expected an object, got {type(obj).__name__})")
    unknown = sorted(set(obj) - set(DESCRIPTOR))
    if unknown:
        raise DataError(f"{side}: unknown field {unknown[0]!r}")
    if "meta" in obj and not isinstance(obj["meta"], dict):
        raise DataError(f"{side}: meta must be an object")
    checked_fields({k: v for k, v in obj.items() if k not in ("meta", DIGEST_KEY)},
                   {k: v for k, v in DESCRIPTOR.items() if k not in ("meta", DIGEST_KEY)}, side)
    if DIGEST_KEY not in obj:
        return None, side, obj
    return checked_digest(obj[DIGEST_KEY], DIGEST_KEY, side), side, obj
