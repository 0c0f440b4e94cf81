"""Adapters to and from other trackers: the :class:`~particlepred.smc.observation.Observation`
a stream delivers, built from an INTERACTION row or a filterpy KF, and back.
"""

from __future__ import annotations

import math

import numpy as np

from particlepred.smc.observation import Observation  # noqa: F401  (re-exported: the adapters' type)


def from_interaction_row(row):
    """An INTERACTION CSV row (a mapping with the dataset's column names) as an Observation.

    Examples
    --------
    >>> row = {"track_id": "3", "frame_id": "12", "timestamp_ms": "1200", "agent_type": "car", "x": "1000.5",
    ...        "y": "990.0", "vx": "2.0", "vy": "-1.0", "psi_rad": "-0.46", "length": "4.6", "width": "1.8"}
    >>> ob = from_interaction_row(row)
    >>> ob.t, ob.track_id, ob.heading
    (1.2, 3, -0.46)
    """
    return Observation(
        t=float(row["timestamp_ms"]) / 1000.0, track_id=int(row["track_id"]), x=float(row["x"]), y=float(row["y"]),
        vx=float(row["vx"]), vy=float(row["vy"]), heading=float(row["psi_rad"]),
        length=float(row["length"]), width=float(row["width"]),
    )


# State layout of particlepred's constant-acceleration KF (particlepred.kinematics):
# (x, vx, ax, y, vy, ay).
_POS, _VEL = (0, 3), (1, 4)


def from_filterpy_ca(kf, t, track_id, length, width, heading=None):
    """An Observation from a filterpy ``KalmanFilter`` with state (x, vx, ax, y, vy, ay).

    The position covariance comes from ``kf.P``; the heading from the velocity unless given.
    """
    x = np.asarray(kf.x, dtype=np.float64).ravel()
    if x.shape != (6,):
        raise ValueError(f"expected a 6-state constant-acceleration filter, got state of shape {x.shape}")
    vx, vy = x[_VEL[0]], x[_VEL[1]]
    h = math.atan2(vy, vx) if heading is None else heading
    P = np.asarray(kf.P, dtype=np.float64)
    cov = P[np.ix_(_POS, _POS)]
    return Observation(float(t), int(track_id), float(x[0]), float(x[3]), float(vx), float(vy), float(h),
                       float(length), float(width), cov)


def to_filterpy_ca(ob, kf):
    """Write an Observation into a 6-state filterpy KF (position, velocity; acceleration zeroed)."""
    kf.x = np.array([ob.x, ob.vx, 0.0, ob.y, ob.vy, 0.0]).reshape(kf.x.shape)
    if ob.covariance is not None:
        kf.P[np.ix_(_POS, _POS)] = ob.covariance
    return kf
