"""Windows of interacting pairs as arrays, saved as one ``.npz`` (no pickle).

A :class:`SceneSet` holds, for W windows with H history points (t0 included) and F future
points at 5 Hz:

==================  ===============  ==================================================
key                 shape            meaning
==================  ===============  ==================================================
file                (W,)             index into ``meta["files"]`` (recording names)
ego_id, pred_id     (W,)             track ids
t0                  (W,)             current frame id (10 Hz numbering of the CSV)
ego_xy, pred_xy     (W, H+F, 2)      positions, history then future
ego_psi, pred_psi   (W, H+F)         heading (psi_rad)
ego_v, pred_v       (W, H+F, 2)      velocity
ego_dims, pred_dims (W, 2)           length, width
ego_route, pred_route (W,)           representative route (index into ``meta["routes"]``)
ego_routes, pred_routes (W, R)       every route consistent with the whole recorded track
ego_sd, pred_sd     (W, H+F, 2)      Frenet (s, d) on that route, s = 0 at the cross point
s0_ego, s0_pred     (W,)             arc length of the cross point on each route
cross_xy            (W, 2)           the cross point
t_ego, t_pred       (W,)             time from t0 until each reaches it, s
surr_xy             (W, K, H, 2)     surrounding vehicles' histories, NaN where absent
surr_psi            (W, K, H)
surr_dims           (W, K, 2)        NaN where absent
ego_pos_std,        (W,)             optional: the histories' position uncertainty, m (a
pred_pos_std                         tracker's reported std; absent or 0 for the smoothed
                                     recordings)
==================  ===============  ==================================================

Split by recording with :meth:`SceneSet.subset_files`, never by window.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from particlepred._atomic import atomic_path
from particlepred.errors import DataError

FORMAT = "particlepred-scenes-1"
KEYS = (
    "file ego_id pred_id t0 ego_xy pred_xy ego_psi pred_psi ego_v pred_v ego_dims pred_dims ego_route "
    "pred_route ego_routes pred_routes ego_sd pred_sd s0_ego s0_pred cross_xy t_ego t_pred surr_xy "
    "surr_psi surr_dims"
).split()
OPTIONAL = ("ego_pos_std", "pred_pos_std")  # (W,) each; a set without them is clean (0)


def pos_std(scenes, role):
    """The ``role``'s history position uncertainty per window (W,), m: 0 where the set has none."""
    a = scenes.arrays
    return np.asarray(a[f"{role}_pos_std"], dtype=np.float64) if f"{role}_pos_std" in a else np.zeros(scenes.n_windows)


@dataclass(frozen=True, eq=False)
class SceneSet:
    """Arrays of selected windows plus ``meta`` (scenario, files, routes, criteria).

    Examples
    --------
    >>> import numpy as np
    >>> z = {k: np.zeros((0,)) for k in KEYS}
    >>> SceneSet(z, {"files": []}).n_windows
    0
    """

    arrays: dict
    meta: dict

    def __getattr__(self, name):
        try:
            return self.__dict__["arrays"][name]
        except KeyError:
            raise AttributeError(name) from None

    @property
    def n_windows(self):
        return len(self.arrays["file"])

    @property
    def n_hist(self):
        return int(self.meta.get("criteria", {}).get("n_hist", 6))

    def pair_keys(self):
        """(file, ego_id, pred_id) of every window, (W, 3) int64."""
        a = self.arrays
        return np.column_stack([a["file"], a["ego_id"], a["pred_id"]]).astype(np.int64)

    def pair_windows(self, key):
        """The windows of one pair ``(file, ego_id, pred_id)`` in time order: its stream."""
        ws = np.flatnonzero((self.pair_keys() == np.asarray(key)).all(1))
        return ws[np.argsort(self.arrays["t0"][ws], kind="stable")]

    def n_pairs(self):
        return len(np.unique(self.pair_keys(), axis=0)) if self.n_windows else 0

    def take(self, index):
        """A new set with the windows selected by ``index`` (bool mask or integers)."""
        return SceneSet({k: v[index] for k, v in self.arrays.items()}, self.meta)

    @classmethod
    def concat(cls, sets):
        """The windows of several sets of the same recordings and meta, one after another."""
        sets = list(sets)
        if any(s.meta["files"] != sets[0].meta["files"] for s in sets):
            raise ValueError("concat: the sets come from different recordings")
        out = {k: np.concatenate([s.arrays[k] for s in sets]) for k in KEYS}
        for k in OPTIONAL:  # a clean set concatenated with a tracked one: its uncertainty is 0
            if any(k in s.arrays for s in sets):
                out[k] = np.concatenate([pos_std(s, k.split("_")[0]) for s in sets])
        return cls(out, sets[0].meta)

    def subset_files(self, names):
        """The windows of the recordings called ``names`` (a split by recording file)."""
        files = self.meta["files"]
        missing = sorted(set(names) - set(files))
        if missing:
            raise DataError(f"scene set has no recording {missing[0]!r}")
        idx = [files.index(n) for n in names]
        return self.take(np.isin(self.arrays["file"], idx))

    def save(self, path):
        """Write atomically (temp file, then rename)."""
        # "file" would clash with savez's own first argument, hence the prefix.
        arrays = {f"a_{k}": v for k, v in self.arrays.items()}
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez_compressed(tmp, header=np.array(json.dumps({"format": FORMAT, **self.meta})), **arrays)

    @classmethod
    def load(cls, path):
        """Read a file written by :meth:`save`; missing or corrupt files raise DataError."""
        path = os.fspath(path)
        if not os.path.exists(path):
            raise DataError(f"{path}: scene file not found")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["header"]))
                arrays = {k: z[f"a_{k}"] for k in KEYS}
                arrays.update({k: z[f"a_{k}"] for k in OPTIONAL if f"a_{k}" in z.files})
        except Exception as exc:
            raise DataError(f"{path}: corrupt scene file ({type(exc).__name__}: {exc})") from None
        if meta.pop("format", None) != FORMAT:
            raise DataError(f"{path}: not a particlepred scene file")
        n = {len(v) for v in arrays.values()}
        if len(n) != 1:
            raise DataError(f"{path}: corrupt scene file (arrays of different lengths)")
        return cls(arrays, meta)
