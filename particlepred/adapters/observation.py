"""The :class:`Observation` a stream delivers, and adapters to and from other trackers.

An observation is one vehicle at one time: position, velocity, heading, size, and optionally a
position covariance. Bad values are not raised mid-stream: :meth:`Observation.problem` names
what is wrong, so a filter can flag the observation and carry on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from particlepred.limits import MAX_COORD_M, MAX_SIZE_M, MAX_SPEED_MPS


@dataclass(frozen=True)
class Observation:
    """One vehicle at one time (SI units, radians).

    Examples
    --------
    >>> ob = Observation(t=0.2, track_id=7, x=1.0, y=2.0, vx=3.0, vy=0.0, heading=0.0, length=4.5, width=1.8)
    >>> ob.speed, ob.problem() is None
    (3.0, True)
    """

    t: float
    track_id: int
    x: float
    y: float
    vx: float
    vy: float
    heading: float
    length: float
    width: float
    covariance: np.ndarray | None = None  # (2, 2) position covariance, m^2

    @property
    def xy(self):
        return np.array([self.x, self.y])

    @property
    def speed(self):
        return math.hypot(self.vx, self.vy)

    def problem(self):
        """None for a usable observation, else a short description of what is wrong."""
        for name in ("t", "x", "y", "vx", "vy", "heading", "length", "width"):
            if not math.isfinite(getattr(self, name)):
                return f"{name} is not finite"
        if self.length <= 0 or self.width <= 0:
            return "non-positive vehicle size"
        if max(abs(self.x), abs(self.y)) > MAX_COORD_M:
            return f"position beyond {MAX_COORD_M:g} m of the map's origin"
        if math.hypot(self.vx, self.vy) > MAX_SPEED_MPS or max(self.length, self.width) > MAX_SIZE_M:
            return f"speed above {MAX_SPEED_MPS:g} m/s or size above {MAX_SIZE_M:g} m"
        if self.covariance is not None:
            c = np.asarray(self.covariance, dtype=np.float64)
            if c.shape != (2, 2) or not np.isfinite(c).all() or np.linalg.eigvalsh(0.5 * (c + c.T)).min() < 0:
                return "covariance is not a finite 2x2 positive semi-definite matrix"
        return None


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
