"""One (ego, pred) pair's last second on the model's grid: what a prediction needs, and no more.

A :class:`~particlepred.scenes.dataset.SceneSet` is the training and evaluation container: its
windows carry recorded futures, true routes, cross points and arrival times. A prediction
reads none of those. :class:`PairHistory` holds only what it does read (the two histories,
their sizes and reported uncertainty, the surrounding vehicles) and is what the stream buffer
builds (:meth:`~particlepred.smc.stream.ObservationBuffer.history`) and what
:meth:`~particlepred.smc.filter.PredictionFilter.step_history` takes, so a user with histories
from their own tracker never fills a SceneSet's other fields. :meth:`PairHistory.to_scenes`
is the one place those fields are set to neutral values for the models, which work on scene
sets; ``tests/test_history.py`` checks that no prediction reads them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from particlepred.scenes.dataset import KEYS, OPTIONAL, SceneSet

ROLES = ("ego", "pred")


def _arr(v, shape, name, finite=True):
    a = np.array(v, dtype=np.float64)  # a copy: the history is not a view of the caller's arrays
    if a.shape != shape:
        raise ValueError(f"PairHistory: {name} must have shape {shape}, got {a.shape}")
    if finite and not np.isfinite(a).all():
        raise ValueError(f"PairHistory: {name} must be finite")
    return a


@dataclass(frozen=True, eq=False)
class PairHistory:
    """The pair's histories on the model's grid ending at ``t`` (oldest first, ``t`` last).

    Parameters
    ----------
    t : float
        The time of the last grid point, s.
    ego_xy, pred_xy : array (H, 2)
        Positions, m.
    ego_v, pred_v : array (H, 2)
        Velocities, m/s.
    ego_psi, pred_psi : array (H,)
        Headings, rad.
    ego_dims, pred_dims : array (2,)
        Length and width, m.
    ego_pos_std, pred_pos_std : float
        The histories' reported position std, m (0: a smoothed or clean track).
    surr_xy, surr_psi, surr_dims : array (K, H, 2), (K, H), (K, 2), optional
        Surrounding vehicles, nearest first, NaN where absent or not yet observed.
    ego_id, pred_id : int or str
    dt : float
        The grid's step, s.

    Examples
    --------
    >>> t = 0.2 * np.arange(6)
    >>> line = lambda y: np.stack([8.0 * t, np.full(6, y)], -1)
    >>> h = PairHistory(t=1.0, ego_xy=line(0.0), pred_xy=line(10.0), ego_v=np.tile([8.0, 0.0], (6, 1)),
    ...                 pred_v=np.tile([8.0, 0.0], (6, 1)), ego_psi=np.zeros(6), pred_psi=np.zeros(6),
    ...                 ego_dims=[4.5, 1.8], pred_dims=[4.5, 1.8])
    >>> sc = h.to_scenes()
    >>> sc.n_windows, sc.n_hist, sc.arrays["pred_xy"][0, -1].tolist()
    (1, 6, [8.0, 10.0])
    """

    t: float
    ego_xy: np.ndarray
    pred_xy: np.ndarray
    ego_v: np.ndarray
    pred_v: np.ndarray
    ego_psi: np.ndarray
    pred_psi: np.ndarray
    ego_dims: np.ndarray
    pred_dims: np.ndarray
    ego_pos_std: float = 0.0
    pred_pos_std: float = 0.0
    surr_xy: np.ndarray = field(default_factory=lambda: np.full((0, 6, 2), np.nan))
    surr_psi: np.ndarray = None
    surr_dims: np.ndarray = None
    ego_id: object = -1
    pred_id: object = -2
    dt: float = 0.2

    def __post_init__(self):
        H = np.shape(self.ego_xy)[0] if np.ndim(self.ego_xy) == 2 else -1
        if H < 2:
            raise ValueError(f"PairHistory: ego_xy must have shape (H >= 2, 2), got {np.shape(self.ego_xy)}")
        if not (np.isfinite(self.t) and np.isfinite(self.dt) and self.dt > 0):
            raise ValueError("PairHistory: t must be finite and dt a finite step > 0")
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen)
        for r in ROLES:
            put(f"{r}_xy", _arr(getattr(self, f"{r}_xy"), (H, 2), f"{r}_xy"))
            put(f"{r}_v", _arr(getattr(self, f"{r}_v"), (H, 2), f"{r}_v"))
            put(f"{r}_psi", _arr(getattr(self, f"{r}_psi"), (H,), f"{r}_psi"))
            dims = _arr(getattr(self, f"{r}_dims"), (2,), f"{r}_dims")
            if not (dims > 0).all():
                raise ValueError(f"PairHistory: {r}_dims must be > 0")
            put(f"{r}_dims", dims)
            std = float(getattr(self, f"{r}_pos_std"))
            if not (np.isfinite(std) and std >= 0):
                raise ValueError(f"PairHistory: {r}_pos_std must be finite and >= 0")
            put(f"{r}_pos_std", std)
        sxy = np.asarray(self.surr_xy, dtype=np.float64)
        K = sxy.shape[0] if sxy.ndim == 3 else -1
        if K < 0 or sxy.shape[1:] != (H, 2):
            raise ValueError(f"PairHistory: surr_xy must have shape (K, {H}, 2), got {sxy.shape}")
        put("surr_xy", sxy.copy())
        put("surr_psi", np.full((K, H), np.nan) if self.surr_psi is None
            else _arr(self.surr_psi, (K, H), "surr_psi", finite=False))
        put("surr_dims", np.full((K, 2), np.nan) if self.surr_dims is None
            else _arr(self.surr_dims, (K, 2), "surr_dims", finite=False))

    @property
    def n_hist(self):
        return self.ego_xy.shape[0]

    def to_scenes(self, n_surr=None, routes=(), scenario="stream", meta=None):
        """The one-window :class:`SceneSet` the models work on, ``n_surr`` surrounding slots
        (default: this history's own), with ``meta`` (default: a stream's, of ``scenario`` and
        ``routes``). The fields only a recorded window has (its future, routes, cross point,
        arrival times) are neutral: nothing a prediction runs reads them."""
        H = self.n_hist
        K = self.surr_xy.shape[0] if n_surr is None else int(n_surr)
        a = {}
        for r in ROLES:
            a[f"{r}_xy"], a[f"{r}_v"], a[f"{r}_psi"] = (getattr(self, f"{r}_{k}")[None] for k in ("xy", "v", "psi"))
            a[f"{r}_dims"] = getattr(self, f"{r}_dims")[None]
            a[f"{r}_pos_std"] = np.array([getattr(self, f"{r}_pos_std")])
        sxy, spsi, sdims = np.full((1, K, H, 2), np.nan), np.full((1, K, H), np.nan), np.full((1, K, 2), np.nan)
        k = min(K, self.surr_xy.shape[0])
        sxy[0, :k], spsi[0, :k], sdims[0, :k] = self.surr_xy[:k], self.surr_psi[:k], self.surr_dims[:k]
        a.update(surr_xy=sxy, surr_psi=spsi, surr_dims=sdims)
        neutral = {"file": 0, "ego_id": _numeric(self.ego_id), "pred_id": _numeric(self.pred_id),
                   "t0": int(round(self.t * 10)), "ego_route": 0, "pred_route": 0, "s0_ego": 0.0, "s0_pred": 0.0,
                   "t_ego": np.nan, "t_pred": np.nan}
        for key, v in neutral.items():
            a[key] = np.array([v])
        a["cross_xy"] = np.full((1, 2), np.nan)
        a["ego_routes"] = a["pred_routes"] = np.zeros((1, max(len(routes), 1)), bool)
        a["ego_sd"] = a["pred_sd"] = np.full((1, H, 2), np.nan)
        assert set(a) == set(KEYS) | set(OPTIONAL)
        if meta is None:
            meta = {"scenario": scenario, "files": ["stream"], "routes": list(routes),
                    "criteria": {"n_hist": H, "n_future": 0, "dt": float(self.dt)}}
        return SceneSet(a, meta)


def _numeric(tid):
    """The id for a scene set's integer id fields (-1 for a non-integer id)."""
    import numbers

    return int(tid) if isinstance(tid, numbers.Integral) else -1
