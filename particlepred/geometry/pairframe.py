"""The Frenet frame of an interacting pair: s = 0 at the cross point of the two paths.

The paper (Sec. II-B) puts the origin of both vehicles' frames at the cross point of their
reference paths. On a single-lane ring the entry path does not cross the ring path, it merges
into it, so the cross point is the first point of the first path that comes within ``tol`` of
the second (where the two really cross, the exact crossing). Each candidate pair of paths
gives its own frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CROSS_TOL_M = 1.0


def cross_point(path_a, path_b, tol=CROSS_TOL_M):
    """First point of ``path_a`` within ``tol`` of ``path_b``.

    Returns
    -------
    (s_a, s_b, xy) or None
        Arc lengths of the point on each path and its position; None if the paths never
        come that close inside both paths' extents.

    Examples
    --------
    >>> from particlepred.geometry.refpath import ReferencePath
    >>> t = np.linspace(-20, 20, 81)
    >>> a = ReferencePath(np.column_stack([t, np.zeros_like(t)]))
    >>> b = ReferencePath(np.column_stack([np.zeros_like(t), t]))
    >>> sa, sb, xy = cross_point(a, b)
    >>> round(sa, 6), round(sb, 6), np.round(xy, 6).tolist()
    (20.0, 20.0, [0.0, 0.0])
    """
    s_b, d_b = path_b.to_frenet(path_a.xy)
    inside = (s_b >= 0.0) & (s_b <= path_b.length)
    near = np.flatnonzero(inside & (np.abs(d_b) < tol))
    if len(near) == 0:
        return None
    i = int(near[0])
    s_a = float(path_a.s[i])
    # A real crossing shows as a sign change of d within a few vertices: interpolate to d = 0.
    for j in range(i, min(i + 4, len(d_b) - 1)):
        if inside[j + 1] and d_b[j] * d_b[j + 1] <= 0.0 and d_b[j] != d_b[j + 1]:
            w = d_b[j] / (d_b[j] - d_b[j + 1])
            s_a = float(path_a.s[j] + w * (path_a.s[j + 1] - path_a.s[j]))
            break
    xy, _ = path_a.to_cartesian(np.array([s_a]))
    sb, _ = path_b.to_frenet(xy)
    return s_a, float(sb[0]), xy[0]


@dataclass(frozen=True, eq=False)
class PairFrame:
    """Frenet frames of an (ego, pred) pair sharing the origin at their cross point.

    ``s`` is measured from the cross point (negative before it) on each vehicle's own path.

    Examples
    --------
    >>> from particlepred.geometry.refpath import ReferencePath
    >>> t = np.linspace(-20, 20, 81)
    >>> frame = PairFrame.from_paths(ReferencePath(np.column_stack([t, 0 * t])),
    ...                              ReferencePath(np.column_stack([0 * t, t])))
    >>> s, d = frame.ego_to_frenet(np.array([[-5.0, 1.0]]))
    >>> float(s[0]), float(d[0])
    (-5.0, 1.0)
    """

    ego_path: object
    pred_path: object
    s0_ego: float
    s0_pred: float
    cross_xy: np.ndarray

    @classmethod
    def from_paths(cls, ego_path, pred_path, tol=CROSS_TOL_M):
        """The frame of two paths, or None when they do not meet."""
        cp = cross_point(ego_path, pred_path, tol)
        if cp is None:
            return None
        return cls(ego_path, pred_path, cp[0], cp[1], cp[2])

    def ego_to_frenet(self, xy):
        s, d = self.ego_path.to_frenet(xy)
        return s - self.s0_ego, d

    def pred_to_frenet(self, xy):
        s, d = self.pred_path.to_frenet(xy)
        return s - self.s0_pred, d

    def ego_to_cartesian(self, s, d=None):
        return self.ego_path.to_cartesian(np.asarray(s) + self.s0_ego, d)

    def pred_to_cartesian(self, s, d=None):
        return self.pred_path.to_cartesian(np.asarray(s) + self.s0_pred, d)
